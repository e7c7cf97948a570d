"""A tank of liquid at rest stays at rest: hydrostatic pressure, stillness, no particle through
a wall, mass exact.

Still depth H = 0.06 m (the paper's), 10 rows (dx = 6 mm), a 0.12 m long tank (20 columns,
200 particles; shortened from 0.3 m to keep the test cheap: the side walls then sit 2.5
supports from the middle, so the corner ghosts are part of what is tested), 2 s of simulated
time (~15k steps at the acoustic limit: ~40 acoustic crossings of the depth, enough for the
start-up acoustic transient to be damped by the artificial viscosity).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import sphjax
from sphjax import Kernel, scenes
from sphjax.eos import pressure_over_rho0

DEPTH = 0.06  # [m]
LENGTH = 0.12  # [m]
T_END = 2.0  # [s], at least
RECORD_EVERY = 500  # steps between records (~0.065 s)


def _observe(scene, params, s):
    speed = jnp.sqrt(jnp.sum(s.v * s.v, axis=-1))
    return {
        "vmax": jnp.max(speed),
        "xmin": jnp.min(s.x[:, 0]),
        "xmax": jnp.max(s.x[:, 0]),
        "ymin": jnp.min(s.x[:, 1]),
        "ymax": jnp.max(s.x[:, 1]),
    }


def _run_at_rest(scene, params):
    """Run for at least T_END at the stable step, recording the observables every
    RECORD_EVERY steps, in one chunk (a shorter tail chunk would compile a second scan)."""
    dt = float(sphjax.stable_dt(scene, params))
    n_steps = RECORD_EVERY * math.ceil(T_END / dt / RECORD_EVERY)
    res = sphjax.run(
        scene,
        params,
        n_steps=n_steps,
        dt=dt,
        observe=_observe,
        record_every=RECORD_EVERY,
        chunk_steps=n_steps,
    )
    assert float(res.state.t) >= T_END * (1 - 1e-6)
    return res


def _bottom_pressure_fit(params, state):
    """(P at y = 0, dP/dy) from a least-squares line P(y) through every particle.

    P = ρ0 · p̃(δ) per particle (Tait, eq. 6). Why a fit rather than the lowest particles: the
    lowest row sits at y = dx/2, so its hydrostatic pressure is ρ0 g (H − dx/2), 1/(2 · rows)
    = 5 % below ρ0 g H here, more than the tolerance; extrapolating the line to the wall
    (y = 0) removes that offset and averages the per-particle acoustic noise over all 200
    particles.
    """
    p = np.asarray(params.rho0 * pressure_over_rho0(state.delta, params.c_s), np.float64)
    y = np.asarray(state.x[:, 1], np.float64)
    (p0, slope), *_ = np.linalg.lstsq(np.stack([np.ones_like(y), y], axis=1), p, rcond=None)
    return float(p0), float(slope)


def _assert_at_rest(scene, params, res):
    rho0 = float(params.rho0)
    g = -float(params.gravity[1])
    state, rec = res.state, res.records
    n = scene.n_particles

    # Mass exact: no particle created or lost, none non-finite; n ρ0 dx² equals ρ0 L H (the
    # lattice fills the block exactly), so the total mass is the liquid's.
    assert state.x.shape == (n, 2)
    assert np.all(np.isfinite(np.asarray(state.x))) and np.all(np.isfinite(np.asarray(state.v)))
    assert n * scene.dx**2 == pytest.approx(scene.length * DEPTH, rel=1e-12)

    # No particle through a wall, at any record: strictly inside [0, L] × [0, height]. The
    # drift mirrors a particle that crosses a wall back inside (integrate._wrap), so also ask
    # for more: none came closer to a wall than dx/4 (the lattice starts them at dx/2;
    # measured: 0.49 dx), and the free surface has not risen (top row starts at H − dx/2).
    assert np.min(rec["xmin"]) > 0.0 and np.max(rec["xmax"]) < scene.length
    assert np.min(rec["ymin"]) > 0.0 and np.max(rec["ymax"]) < scene.height
    closest = min(np.min(rec["xmin"]), scene.length - np.max(rec["xmax"]), np.min(rec["ymin"]))
    assert closest >= 0.25 * scene.dx, f"a particle came {closest / scene.dx:.2f} dx from a wall"
    assert np.max(rec["ymax"]) < DEPTH
    # A liquid at rest does not rearrange: every particle within dx/4 of its lattice site
    # (measured: 0.04 dx).
    moved = np.max(np.linalg.norm(np.asarray(state.x) - scene.lattice(), axis=1)) / scene.dx
    assert moved <= 0.25, f"a particle moved {moved:.2f} dx from its lattice site"

    # Stillness: the largest particle speed, at every record (the run starts in hydrostatic
    # equilibrium, so there is no start-up motion to exempt), within 1 % of the long-wave
    # speed √(gH) = 0.77 m/s. Measured: 1e-4 to 9e-4 m/s (≤ 0.12 %, slowly rising over the
    # 2 s), so a growing instability or a spurious wall force (cm/s after 2 s) fails it.
    v_ref = math.sqrt(g * DEPTH)
    vmax = float(np.max(rec["vmax"]))
    assert vmax <= 0.01 * v_ref, f"max speed {vmax:.3g} m/s > 1 % of √(gH) = {v_ref:.3g} m/s"

    # Hydrostatic pressure: at the bottom within 2 % of ρ0 g H (measured: −0.1 %), and its
    # gradient within 3 % of −ρ0 g (measured: −1.2 %: the lattice sum of ∇W at h = 1.33 dx is
    # ~1 % short of the continuum one). A wrong ghost pressure or EOS constant shifts them by
    # far more.
    p0, slope = _bottom_pressure_fit(params, state)
    p_ref = rho0 * g * DEPTH
    assert abs(p0 - p_ref) <= 0.02 * p_ref, f"bottom pressure {p0:.2f} Pa vs ρ0 g H {p_ref:.2f}"
    assert abs(slope + rho0 * g) <= 0.03 * rho0 * g, f"dP/dy {slope:.1f} Pa/m vs {-rho0 * g}"


def test_hydrostatic_tank_at_rest_gaussian():
    scene, params = scenes.hydrostatic(depth=DEPTH, length=LENGTH, rows=10)
    res = _run_at_rest(scene, params)
    assert res.n_retries == 0  # the default lists were large enough
    _assert_at_rest(scene, params, res)


@pytest.mark.slow
def test_hydrostatic_tank_at_rest_wendland():
    """Wendland C2 with h = 1.7 dx (support 3.4 dx) and α = 0.1: at rest within the same
    tolerances (measured: bottom pressure +0.6 %, max speed 1.2e-4 m/s). At h = 1.33 dx and
    α = 0.02 the tank does not stay still (see scenes.hydrostatic)."""
    scene, params = scenes.hydrostatic(
        depth=DEPTH, length=LENGTH, rows=10, kernel=Kernel.WENDLAND_C2, alpha=0.1
    )
    scene = scene.replace(h_factor=1.7)
    _assert_at_rest(scene, params, _run_at_rest(scene, params))


@pytest.mark.slow
def test_hydrostatic_tank_at_rest_wendland_factory_defaults():
    """The factory's Wendland settings (h = 1.5 dx, α = 0.05; see scenes.hydrostatic)."""
    scene, params = scenes.hydrostatic(
        depth=DEPTH, length=LENGTH, rows=10, kernel=Kernel.WENDLAND_C2
    )
    _assert_at_rest(scene, params, _run_at_rest(scene, params))
