"""δ-SPH density diffusion (Molteni & Colagrossi 2009, hydrostatic part removed as in
Fourtakas et al. 2019), see sphjax.equations: its rate against the closed form of the SPH
Laplacian of a density wave, and a tank at rest that stays at rest with it."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.forces import rates
from sphjax.neighbours import allocate


def test_rate_of_a_density_wave_is_the_kernel_laplacian(channel):
    """For δ = ε cos(kx) at rest, without body force, the δ-SPH rate is D L[δ] with
    D = δ_SPH h c_s and the Gaussian's Brookshaw Laplacian of cos(kx),
    L = −(4/h²)(1 − exp(−k²h²/4)) / (1 − 10 e⁻⁹) (its Fourier symbol; the last factor is
    the normalisation of the shifted, truncated kernel). The lattice sum adds aliasing of
    order exp(−π² h²/dx²) ≈ 3e-8, and F jumps at the support 3h: there the integrand
    (1 − cos k s_x) F s of the Laplacian is still 0.8 % of its peak (9 e⁻⁹ · q² weighting),
    and a lattice resolves that cut only to a fraction of a cell: tolerance 3e-3 (measured
    1.8e-3). Dropping the finite-h symbol (1 − e^(−k²h²/4))/(k²h²/4) would be 4.6 % off.
    Ghost rows at the channel walls mirror δ(x), which does not vary in y."""
    scene = channel(40, 12, density_diffusion=True)
    params = sj.Params.make(c_s=10.0, gravity=(0.0, 0.0), diffusion=0.1, dtype="float32")
    s = sj.initial_state(scene, params)
    k = 2 * math.pi / scene.length * 3
    eps = 1e-3
    delta = eps * jnp.cos(k * s.x[:, 0])
    nb = allocate(scene, s.x)
    rates_jit = jax.jit(rates, static_argnums=0)  # (eager dispatch is slow)
    _, dd, overflow = rates_jit(scene, params, s.x, jnp.zeros_like(s.v), delta, s.t, nb)
    assert not bool(overflow)
    h = scene.h
    lap = -(4 / h**2) * (1 - math.exp(-((k * h) ** 2) / 4)) / (1 - 10 * math.exp(-9))
    expect = 0.1 * h * 10.0 * lap * np.asarray(delta)
    np.testing.assert_allclose(np.asarray(dd), expect, atol=3e-3 * np.abs(expect).max())
    # Without the term there is no rate at all (fluid at rest).
    off = dataclasses.replace(scene, density_diffusion=False)
    _, dd0, _ = rates_jit(off, params, s.x, jnp.zeros_like(s.v), delta, s.t, allocate(off, s.x))
    assert float(jnp.max(jnp.abs(dd0))) < 1e-6 * np.abs(expect).max()


@pytest.mark.parametrize("kernel", [sj.Kernel.GAUSSIAN])
def test_hydrostatic_tank_stays_at_rest_with_diffusion(kernel):
    """The hydrostatic correction at work: with δ-SPH on, the still tank of
    test_hydrostatic.py (H = 0.06 m, 10 rows, 0.12 m) keeps its bottom pressure within 1 %
    of ρgH and its particles within 0.5 % of √(gH) over 1 s (the test without diffusion
    holds 2 % and 1 % over 2 s)."""
    scene, params = scenes.hydrostatic(length=0.12, rows=10, kernel=kernel)
    scene = scene.replace(density_diffusion=True)
    res = sj.run(
        scene,
        params,
        t_end=1.0,
        observe=lambda sc, p, st: {"vmax": jnp.max(jnp.linalg.norm(st.v, axis=-1))},
        record_every=500,
    )
    g, depth = 9.81, 0.06
    assert np.max(res.records["vmax"]) < 0.005 * math.sqrt(g * depth)
    x, d = np.asarray(res.state.x), np.asarray(res.state.delta)
    p = float(params.c_s) ** 2 * d  # P/ρ0, linear in δ to 0.3 %
    fit = np.polyfit(x[:, 1], p, 1)
    assert np.polyval(fit, 0.0) == pytest.approx(g * depth, rel=0.01)
