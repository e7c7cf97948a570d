"""Wave probes: liquid depth at fixed x, as a smooth function of particle positions.

The probe at x_p reports the liquid area per unit length under it,

    d(x_p) = Σ_b V0 w(x_b − x_p),   w(s) ∝ exp(−s²/ℓ²) − e⁻⁹ for |s| < 3ℓ (unit area),

with the particles mirrored across a side wall within 3ℓ of the probe, so that a flat layer of
depth H reads exactly H right up to the wall. For a single-valued free surface this is the
depth smoothed over ≈ ℓ; it is differentiable in the positions (no max, no threshold). With
overturning or detached liquid it reports the liquid content of the column, not the highest
point. Elevation above the still level: d − H.

The smoothing length ℓ is h unless given (``smoothing``, ``--probe-smoothing``). A longer one
averages over more particles, so the probe sees less of their discreteness (its noise), at
the cost of smoothing the wave: a Fourier component of wavenumber k is read multiplied by
about exp(−k² ℓ² / 4), 0.999 for the paper's first mode (k = π/L) at ℓ = 2 cm, and a steep
crest is spread over ≈ 2ℓ.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from .config import ConfigError, Scene, Wall

__all__ = ["depth_at", "check_probes"]

# The weight is shifted to vanish at its cut, 3ℓ (a jump there would bias gradients, and the
# lattice sums), and normalised: ∫ (e^(−s²/ℓ²) − e⁻⁹) ds over |s| < 3ℓ = ℓ (√π erf 3 − 6 e⁻⁹).
_E9 = math.exp(-9.0)
_NORM = math.sqrt(math.pi) * math.erf(3.0) - 6.0 * _E9


def check_probes(scene: Scene, xs, smoothing: float | None = None) -> None:
    """Refuse probes outside the tank, and a smoothing length that is not > 0 (before any
    compute)."""
    for x in xs:
        if not (0.0 <= float(x) <= scene.length):
            raise ConfigError(f"probe at x = {x} m lies outside the tank [0, {scene.length}] m")
    if smoothing is not None and not (math.isfinite(smoothing) and smoothing > 0):
        raise ConfigError(
            f"--probe-smoothing {smoothing:g} must be > 0 [m] (e.g. {4 * scene.dx:.3g}: 4 dx)"
        )


def depth_at(scene: Scene, x, probe_x, smoothing: float | None = None):
    """Depth [m] at probe positions ``probe_x`` [P] from particle positions ``x`` [n, 2],
    smoothed over ℓ = ``smoothing`` [m] (default: the scene's h)."""
    ell = scene.h if smoothing is None else smoothing
    px = jnp.asarray(probe_x, x.dtype)[:, None]
    xb = x[None, :, 0]

    def w(s):
        q2 = (s / ell) ** 2
        return jnp.where(q2 < 9.0, jnp.exp(-q2) - _E9, 0.0) * (1.0 / (ell * _NORM))

    total = w(xb - px)
    if Wall.LEFT in scene.walls:
        total = total + w(-xb - px)
    if Wall.RIGHT in scene.walls:
        total = total + w(2.0 * scene.length - xb - px)
    return scene.volume * jnp.sum(total, axis=-1)
