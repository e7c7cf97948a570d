"""Snapshot fields against closed forms: the wall-normal velocity profile and the
displacement thickness of a boundary layer."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import scenes
from sphjax.config import WallCondition
from sphjax.fields import bottom_profile, displacement_thickness, layer_edge


@pytest.fixture(scope="module")
def tank():
    scene, params = scenes.sloshing_tank(length=0.3, depth=0.06, height=0.2, rows=20)
    from sphjax import initial_state

    return scene, initial_state(scene, params).x


def test_profile_of_an_exponential_layer_and_its_displacement_thickness(tank):
    """u = U (1 − e^(−y/δ)) on the lattice (δ = 6 mm = 2 dx = 1.5 h). The interpolant is the
    profile smoothed by the kernel, to second order u + (h²/4) u'' (the Gaussian's variance
    h²/2 per axis): within 0.3 % of U from y = h on, and 5 % below, where the odd extension
    about the wall has a jump in u''. The displacement thickness from 0 to 5δ is
    δ (1 − e⁻⁵) plus the smoothing's share, at most ∫ (h²/4)|u''|/U dy = h²/(4δ)."""
    scene, x = tank
    U, delta = 0.1, 0.006
    v = jnp.stack([U * (1 - jnp.exp(-x[:, 1] / delta)), jnp.zeros_like(x[:, 0])], axis=-1)
    ys = np.linspace(0.25 * delta, 5 * delta, 40)
    u = np.asarray(bottom_profile(scene, x, v, 0.15, ys))
    h = scene.h
    smoothed = U * (1 - np.exp(-ys / delta)) - (h * h / 4) * U / delta**2 * np.exp(-ys / delta)
    far = ys >= h
    np.testing.assert_allclose(u[far], smoothed[far], atol=0.003 * U)
    np.testing.assert_allclose(u, smoothed, atol=0.05 * U)
    d_star = displacement_thickness(ys, u)
    exact = delta * (1 - math.exp(-5))
    assert exact < d_star < exact + h * h / (4 * delta)


def test_flow_with_the_wall_has_no_layer_and_no_outer_flow_is_nan(tank):
    """A uniform stream moving with the wall (U_w = U) is read exactly down to the wall (the
    odd extension about U_w is U itself); with no outer flow relative to the wall the
    thickness is undefined (NaN); above the liquid there is no particle (NaN)."""
    scene, x = tank
    ys = np.linspace(0.002, 0.03, 15)
    v = jnp.stack([jnp.full_like(x[:, 0], 0.2), jnp.zeros_like(x[:, 0])], axis=-1)
    u = np.asarray(bottom_profile(scene, x, v, 0.15, ys, u_wall=0.2))
    np.testing.assert_allclose(u, 0.2, rtol=1e-5)
    assert math.isnan(displacement_thickness(ys, u, u_wall=0.2))
    assert np.isnan(np.asarray(bottom_profile(scene, x, v, 0.15, [0.15]))).all()
    # A stream slipping over a still wall is not a boundary layer of the liquid: the
    # interpolant still goes to 0 at the wall, over the kernel's width only.
    u0 = np.asarray(bottom_profile(scene, x, v, 0.15, ys))
    assert abs(u0[0]) < 0.2 * 0.6 and np.all(np.abs(u0[ys > 3 * scene.h] - 0.2) < 1e-3)


def test_a_free_slip_profile_has_no_layer(tank):
    """Over a free-slip wall the images carry the particles' own velocity (the solver's
    free-slip ghosts): a uniform stream reads uniform down to the wall (the normalised
    interpolant of a constant) and its displacement thickness, with the slip wall value, is
    zero; the odd extension would read a spurious layer one kernel wide."""
    scene, x = tank
    free = scene.replace(wall_condition=WallCondition.FREE_SLIP)
    ys = np.linspace(0.25 * scene.dx, 0.03, 15)
    v = jnp.stack([jnp.full_like(x[:, 0], 0.2), jnp.zeros_like(x[:, 0])], axis=-1)
    u = np.asarray(bottom_profile(free, x, v, 0.15, ys))
    np.testing.assert_allclose(u, 0.2, rtol=1e-5)
    assert abs(displacement_thickness(ys, u, slip=True)) < 1e-9
    odd = np.asarray(bottom_profile(free, x, v, 0.15, ys, extension="odd"))
    assert displacement_thickness(ys, odd) > 0.5 * scene.h
    with pytest.raises(ValueError, match="extension"):
        bottom_profile(free, x, v, 0.15, ys, extension="mirror")


def _fill(inside, dx, length=0.3, height=0.12):
    """Cell-centre lattice points of spacing dx inside a region (a mask function)."""
    xs = (np.arange(round(length / dx)) + 0.5) * dx
    ys = (np.arange(round(height / dx)) + 0.5) * dx
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    return pts[inside(pts[:, 0], pts[:, 1])]


def test_overhangs_find_a_plunging_crest_and_not_a_steep_single_valued_wave():
    """A steep but single-valued wave η = H + a sin(kx) (slope ak = 1.9) has no overhang; the
    same layer with a crest curling over an air pocket (a lip 15 mm long, 8 mm thick, 16 mm
    above the surface, joined to a vertical crest) overhangs along the lip and only there,
    attached to the body; a drop above the surface overhangs, detached."""
    from sphjax.fields import overhangs

    dx, depth = 0.002, 0.04
    k, a = 2 * np.pi / 0.1, 0.03
    wave = _fill(lambda x, y: y < depth + a * np.sin(k * x), dx)
    assert overhangs(wave, dx) == []

    def curl(x, y):
        layer = y < depth
        crest = (np.abs(x - 0.15) < 0.005) & (y < depth + 0.024)
        lip = (x > 0.15) & (x < 0.17) & (y > depth + 0.016) & (y < depth + 0.024)
        return layer | crest | lip

    found = overhangs(_fill(curl, dx), dx)
    assert found, "the curling crest was not found"
    xs = np.array([f[0] for f in found])
    assert np.all((xs > 0.154) & (xs < 0.172)) and len(found) >= 3
    for _, lo, hi, n_above, attached in found:
        assert attached and n_above in (4, 8)  # 1 or 2 lattice columns × 4 rows
        assert abs(lo - (depth - dx / 2)) < 1e-9 and abs(hi - (depth + 0.016 + dx / 2)) < 1e-9

    drop = _fill(lambda x, y: (y < depth) | ((x - 0.05) ** 2 + (y - 0.07) ** 2 < 0.006**2), dx)
    found = overhangs(drop, dx)
    assert found and not any(f[4] for f in found)


def test_the_layer_edge_beneath_a_sheared_outer_flow():
    """u = (a + b y)(1 − e^(−y/δ)): the edge against the outer line is δ ln 100, where the
    99 % of the value at the top that a Blasius δ99 takes would lie far higher (the outer
    flow's own shear)."""
    ys = np.linspace(0.5e-3, 55e-3, 40)
    a, b, delta = 0.3, 5.0, 1.5e-3
    u = (a + b * ys) * (1 - np.exp(-ys / delta))
    edge = layer_edge(ys, u, outer_from=27e-3)
    assert edge == pytest.approx(delta * math.log(100), rel=0.03)
    above = ys[np.flatnonzero(u / u[-1] >= 0.99)[0]]
    assert above > 5 * edge  # what a δ99 against the top would say
    assert layer_edge(ys, a + b * ys, outer_from=27e-3) == ys[0]  # no layer
    assert math.isnan(layer_edge(ys, u - a - 0.1, outer_from=27e-3))  # U changes sign
    assert math.isnan(layer_edge(ys[:5], u[:5], outer_from=27e-3))  # no outer flow
