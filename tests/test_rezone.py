"""Rezoning onto the lattice (sphjax.rezone): exact on a lattice at rest, volume kept
exactly, the free surface and the momentum kept to the interpolation's accuracy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.neighbours import _band_counts, allocate
from sphjax.probes import depth_at
from sphjax.rezone import rezone as _rezone

# Jitted (eager dispatch of the rezoning and the probes is slow); scene static.
rezone = jax.jit(_rezone, static_argnums=0)
depth_at = jax.jit(depth_at, static_argnums=0)


@pytest.fixture(scope="module")
def tank():
    return scenes.sloshing_tank(length=0.18, depth=0.03, height=0.1, rows=5, omega_ratio=1.0)


def _key(x, dx):
    return set(map(tuple, np.round(np.asarray(x) / dx - 0.5).astype(int).tolist()))


def test_a_still_lattice_is_a_fixed_point(tank):
    """The initial lattice has C = 1 on its nodes and C < 1 above it, so the n nodes chosen
    are its own; the liquid at rest stays at rest and the hydrostatic δ (images carry the
    head) is interpolated back to itself below the surface layer: Shepard is exact for a
    linear field on a symmetric stencil."""
    scene, params = tank
    s = sj.initial_state(scene, params)
    x, v, d = rezone(scene, params, s.x, s.v, s.delta, s.t)
    assert _key(x, scene.dx) == _key(s.x, scene.dx)
    assert float(jnp.max(jnp.abs(v))) == 0.0
    order = np.lexsort(np.asarray(s.x).T[::-1])
    order_new = np.lexsort(np.asarray(x).T[::-1])
    d0, d1 = np.asarray(s.delta)[order], np.asarray(d)[order_new]
    interior = np.asarray(s.x)[order, 1] < 0.03 - scene.support
    assert interior.sum() > 0
    np.testing.assert_allclose(d1[interior], d0[interior], atol=1e-3 * d0.max())


@pytest.mark.parametrize("wall", ["free-slip", "no-slip"])
def test_a_sloshing_state_keeps_volume_surface_and_momentum(tank, wall):
    """After half a period of resonant sloshing: the particle count (volume n V0) is exact
    by construction and every particle sits on a distinct node; the wave probes move by
    less than one lattice spacing (each column now holds a whole number of nodes); the
    horizontal momentum Σ u changes by less than 4 % of Σ |u| (measured 2.0 % with
    free-slip walls, 2.8 % with the paper's zero no-slip ghosts, whose images remove the
    slip velocity within a support of the walls): the damping a rezoning adds, which is why
    the paper rezones only every 0.1 s."""
    scene, params = tank
    scene = scene.replace(wall_condition=wall)
    # A list with room to spare: the default (tight) one overflows as the wave runs up a
    # wall, and the enlargement would compile the run a second time.
    x0 = sj.initial_state(scene, params).x
    caps = tuple(2 * c + 8 for c in _band_counts(scene, x0))
    nb = allocate(scene, x0, capacity_multiplier=2.0, band_capacity=caps)
    res = sj.run(scene, params, t_end=0.5 * 2 * np.pi / float(params.omega), neighbours=nb)
    assert res.n_retries == 0
    s = res.state
    x, v, d = rezone(scene, params, s.x, s.v, s.delta, s.t)
    assert x.shape == s.x.shape and len(_key(x, scene.dx)) == s.x.shape[0]
    probes = jnp.asarray([0.0, 0.03, 0.09, 0.15, 0.18])
    before = np.asarray(depth_at(scene, s.x, probes))
    after = np.asarray(depth_at(scene, x, probes))
    np.testing.assert_allclose(after, before, atol=scene.dx)
    u0, u1 = np.asarray(s.v[:, 0]), np.asarray(v[:, 0])
    assert abs(u1.sum() - u0.sum()) < 0.04 * np.abs(u0).sum()


def test_a_run_with_rezoning_every_100_steps_stays_sane(tank):
    """Rezoning inside the scan (every 100 steps; step 600 is one): the run ends on
    distinct lattice nodes, finite, with density in a narrow band."""
    scene, params = tank
    scene = scene.replace(rezone_every=100)
    res = sj.run(scene, params, n_steps=600, chunk_steps=300)
    x = np.asarray(res.state.x)
    assert np.all(np.isfinite(x)) and len(_key(x, scene.dx)) == x.shape[0]
    np.testing.assert_allclose((x / scene.dx) % 1.0, 0.5, atol=1e-3)
    assert np.max(np.abs(np.asarray(res.state.delta))) < 0.05
