"""Particle shifting (sphjax.integrate._shift, Lind et al. 2012 / Skillen et al. 2013)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax as sj
from sphjax import Viscosity, Wall
from sphjax.forces import concentration
from sphjax.neighbours import allocate


def _channel(channel, shifting):
    return channel(24, 12, wall_condition="free-slip", shifting=shifting)


def test_concentration_is_one_on_the_lattice_with_ghosts_and_smaller_at_a_surface(channel):
    """Closed form: on the square lattice Σ V0 W = 1 (to the kernel's lattice error, 1e-4
    for the Gaussian at h = 1.33 dx) with ghosts completing the support at walls; at a free
    surface the top row, dx/2 below it, reads the row sums of the Gaussian's 1-D marginal
    exp(−y²/h²)/(h√π) over the rows at and below it: ½ + dx/(2h√π) = 0.71 (Euler-Maclaurin,
    exact to O(dx⁴)), and ∇C points into the liquid."""
    scene = _channel(channel, True)
    params = sj.Params.make(c_s=10.0, gravity=(0.0, 0.0))
    s = sj.initial_state(scene, params)
    conc = jax.jit(concentration, static_argnums=0)  # (eager dispatch is slow)
    c, g = conc(scene, params, s.x, allocate(scene, s.x))
    np.testing.assert_allclose(np.asarray(c), 1.0, atol=2e-4)
    assert float(jnp.max(jnp.abs(g))) * scene.dx < 1e-4
    open_top = scene.replace(walls=frozenset({Wall.BOTTOM}))
    c, g = conc(open_top, params, s.x, allocate(open_top, s.x))
    top = np.asarray(s.x[:, 1]) > open_top.height - open_top.dx
    expect = 0.5 + scene.dx / (2 * scene.h * np.sqrt(np.pi))
    np.testing.assert_allclose(np.asarray(c)[top], expect, atol=5e-3)
    assert np.all(np.asarray(g)[top, 1] < 0)  # ∇C points down, into the liquid


@pytest.mark.parametrize("shifting", [False, True])
def test_shifting_restores_a_disordered_lattice_in_uniform_flow(channel, jittered, shifting):
    """A uniform stream (U = 0.2 m/s, periodic, free-slip walls, no body force) of a
    lattice with random displacements of 0.15 dx: without shifting the disorder (rms of
    h |∇C|) is advected unchanged and sound waves; with shifting (A = 2) it decays to under
    half within 2000 steps, while the mean velocity is kept (shifting moves particles, not
    momentum)."""
    scene = _channel(channel, shifting)
    params = sj.Params.make(c_s=10.0, gravity=(0.0, 0.0), alpha=0.02, dtype="float32")
    scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
    params = params.replace(alpha=0.05)
    s0 = sj.initial_state(scene, params, velocity=(0.2, 0.0))
    x0 = jnp.asarray(jittered(scene, 0.15, 0), s0.x.dtype)
    x0 = x0.at[:, 1].set(jnp.clip(x0[:, 1], 0.1 * scene.dx, scene.height - 0.1 * scene.dx))
    s0 = sj.State(**{**{f: getattr(s0, f) for f in s0.__dataclass_fields__}, "x": x0})

    conc = jax.jit(concentration, static_argnums=0)  # (eager dispatch is slow)

    def disorder(x):
        _, g = conc(scene, params, x, allocate(scene, x))
        return float(jnp.sqrt(jnp.mean(jnp.sum(g * g, axis=-1)))) * scene.h

    res = sj.run(scene, params, state=s0, n_steps=2000)
    d0, d1 = disorder(x0), disorder(res.state.x)
    u = np.asarray(res.state.v)
    assert np.mean(u[:, 0]) == pytest.approx(0.2, rel=0.02)
    if shifting:
        assert d1 < 0.5 * d0
    else:
        assert d1 > 0.7 * d0
