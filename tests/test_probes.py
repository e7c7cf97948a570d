"""The wave probe against closed forms.

The probe reads d(x_p) = Σ_b V0 w(x_b − x_p) with w a unit Gaussian of width ℓ = h (module
doc of sphjax.probes). For particle columns one dx apart, each holding n_i particles, this is
the Gaussian smoothing of the column depths n_i dx, sampled at spacing dx. Two exact results:

- a linear depth profile is reproduced exactly away from walls: the lattice sums
  Σ dx w(x_i − x_p) = 1 and Σ dx (x_i − x_p) w = 0 hold to 2 exp(−π² ℓ²/dx²) ≈ 5e-8 at
  ℓ = 1.33 dx (Poisson summation), but for the cut at 3ℓ: the weight is shifted to vanish
  there and renormalised, and its kink (slope jump 6 e⁻⁹/ℓ relative) makes the lattice sum
  err by ~ (dx/ℓ)² e⁻⁹: TRUNC = 5e-5 relative;
- at a wall the particles are mirrored, so the probe smooths the even extension of the
  profile: for d = H + s x near x = 0 it reads H + s E|ξ| = H + s ℓ/√π at the wall itself.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import scenes
from sphjax.probes import depth_at

TRUNC = 5e-5  # the weight's kink at its cut: ≈ (dx/ℓ)² e⁻⁹ ≈ 7e-5 at most, measured 2.8e-5


@pytest.fixture(scope="module")
def scene():
    return scenes.sloshing_tank(length=0.6, depth=0.06, height=0.3, rows=10)[0]


def _columns(scene, counts):
    """Particles in columns at x_i = (i + ½) dx with counts[i] particles each."""
    dx = scene.dx
    xs = [((i + 0.5) * dx, (j + 0.5) * dx) for i, n in enumerate(counts) for j in range(n)]
    return jnp.asarray(np.array(xs), dtype=jnp.float32)


def test_linear_depth_is_read_exactly_between_the_walls(scene):
    dx = scene.dx
    n_cols = round(scene.length / dx)
    counts = [10 + i // 2 for i in range(n_cols)]  # slope ½: a staircase of 2-column steps
    x = _columns(scene, counts)
    probes = np.linspace(10 * dx, scene.length - 10 * dx, 13)
    # The staircase is the linear profile (9.75 + i/2) dx plus an alternating ±dx/4 at the
    # lattice's Nyquist wavenumber π/dx, which the sampled Gaussian passes with the gain
    # 2 exp(−π² ℓ²/(4 dx²)) (its two aliases add).
    phase = np.cos(math.pi * (probes / dx - 0.5))
    gain = 2 * math.exp(-((math.pi * scene.h_factor) ** 2) / 4)
    exact = (9.75 + (probes / dx - 0.5) / 2) * dx + 0.25 * dx * gain * phase
    got = np.asarray(depth_at(scene, x, jnp.asarray(probes)))
    np.testing.assert_allclose(got, exact, rtol=TRUNC)
    # Slope 1, no sawtooth: exact to float32 round-off.
    counts = [10 + i for i in range(40)]
    x = _columns(scene, counts)
    probes = np.linspace(10 * dx, 30 * dx, 9)
    got = np.asarray(depth_at(scene, x, jnp.asarray(probes)))
    np.testing.assert_allclose(got, (10 + probes / dx - 0.5) * dx, rtol=TRUNC)


def test_at_a_wall_the_probe_reads_the_even_extension(scene):
    dx = scene.dx
    counts = [10 + i for i in range(40)]  # d = (10 + x/dx − ½) dx: slope s = 1
    x = _columns(scene, counts)
    d0 = (10 - 0.5) * dx
    got = float(depth_at(scene, x, jnp.asarray([0.0]))[0])
    # The smoothed even extension H + s|x| at 0: H + s ℓ/√π; sampling the kink at
    # half-cell offsets adds s dx² w(0)/12 at leading order (midpoint rule, w(0) = 1/(ℓ√π)):
    # allow twice that.
    w0 = 1 / (scene.h * math.sqrt(math.pi))
    assert abs(got - (d0 + scene.h / math.sqrt(math.pi))) < 2 * dx * dx * w0 / 12
    # Without the mirror the wall probe would read about half the depth:
    assert got > 0.9 * d0
    # and a flat layer reads its depth right up to the wall
    x = _columns(scene, [10] * 40)
    got = np.asarray(depth_at(scene, x, jnp.asarray([0.0, 0.5 * dx, 2 * dx])))
    np.testing.assert_allclose(got, 10 * dx, rtol=TRUNC)


def test_a_longer_smoothing_reads_the_wall_law_and_filters_the_lattice(scene):
    """ℓ = 4h: the slope-1 profile at the wall reads H + s ℓ/√π with the longer ℓ (not h),
    and the staircase's Nyquist ripple, passed with gain 2 exp(−π² ℓ²/(4 dx²)) (2e-3 at
    ℓ = h), vanishes below float32 round-off."""
    dx, ell = scene.dx, 4 * scene.h
    x = _columns(scene, [10 + i for i in range(60)])
    got = float(depth_at(scene, x, jnp.asarray([0.0]), smoothing=ell)[0])
    want = (10 - 0.5) * dx + ell / math.sqrt(math.pi)
    assert abs(got - want) < 2 * dx * dx / (ell * math.sqrt(math.pi) * 12), (got, want)
    n_cols = round(scene.length / dx)
    x = _columns(scene, [10 + i // 2 for i in range(n_cols)])
    probes = np.linspace(30 * dx, scene.length - 30 * dx, 9)
    got = np.asarray(depth_at(scene, x, jnp.asarray(probes), smoothing=ell))
    np.testing.assert_allclose(got, (9.75 + (probes / dx - 0.5) / 2) * dx, rtol=TRUNC)
