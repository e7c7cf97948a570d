"""Checks of a scene with its parameters, made on the host before any compute.

Each failure raises :class:`~sphjax.config.ConfigError` naming the field, the value and a fix.
(Checks of one object alone live in its constructor: :class:`Scene`, :class:`Params`.)
"""

from __future__ import annotations

import numpy as np

from .config import ConfigError, Params, Scene, Viscosity, batch_size
from .kernels import Kernel

__all__ = [
    "ALPHA_MIN",
    "KERNEL_ALPHA_MIN",
    "alpha_min",
    "STABILITY_MARGIN",
    "UnstableResolution",
    "RefusedValue",
    "check_run",
    "min_stable_nu",
    "max_stable_dx_for",
    "below_eq7",
]

ALPHA_MIN = 0.01  # smallest stable Monaghan factor (paper §IV-A, its Gaussian kernel)
# The factor per kernel. Wendland C2 is not still at the paper's α: a still tank at α = 0.02
# starts moving for h = 1.33-2 dx, at 0.05 it stays still (scenes.hydrostatic), and a still
# oil tank at dx = 2 mm (ν = α h c_s / 8 with α = 0.0098) grows a velocity noise from 6e-4
# to 0.47 m/s in 0.74 s where the Gaussian's stays below 3e-3 m/s (benchmarks/
# still_noise.py).
KERNEL_ALPHA_MIN = {Kernel.GAUSSIAN: ALPHA_MIN, Kernel.WENDLAND_C2: 0.05}
# Eq. 7 (ν ∼ α h c_s / 8 with α ≥ 0.01) is an order-of-magnitude bound, and the paper ran its
# oil case 2 % beyond it (dx = 2 mm where it gives 1.96 mm), stabilised by rezoning. A run
# is refused only when its viscosity is below the bound by more than this factor: a dx more
# than twice what eq. 7 asks. Within the factor the run is allowed and, where it lies below
# the bound itself, the tank commands rezone it by default (the paper's method).
STABILITY_MARGIN = 2.0


class UnstableResolution(ConfigError):
    """A resolution that eq. 7 says cannot be stable: ``reason`` (the message without its
    advice) and ``dx_max`` [m], the coarsest spacing that would be accepted."""

    def __init__(self, reason: str, dx_max: float):
        super().__init__(
            f"{reason}. Use dx ≤ {dx_max:.3g} m, or artificial viscosity, or pass allow_unstable"
        )
        self.reason = reason
        self.dx_max = dx_max


class RefusedValue(ConfigError):
    """A parameter value :func:`check_run` refuses: ``field`` (the :class:`Params` field:
    "mu", "alpha", "amplitude" or "omega"), ``value`` (its value, an array for a batch) and
    ``reason`` (the message without its advice, which is ``advice``), so that a caller can
    give its own advice (the command line's option names)."""

    def __init__(self, reason: str, field: str, value, advice: str = ""):
        super().__init__(reason + advice)
        self.reason = reason
        self.field = field
        self.value = value


def alpha_min(scene: Scene) -> float:
    """The smallest stable Monaghan factor for the scene's kernel (:data:`KERNEL_ALPHA_MIN`)."""
    return KERNEL_ALPHA_MIN[scene.kernel]


def min_stable_nu(scene: Scene, params: Params):
    """ν below which the run cannot be stable: α_min h c_s / 8 (paper eq. 7)."""
    return alpha_min(scene) * scene.h * np.asarray(params.c_s) / 8.0


def max_stable_dx_for(scene: Scene, params: Params, nu, margin: float = 1.0):
    """The coarsest dx at which kinematic viscosity ν is stable (eq. 7 solved for dx), or
    accepted with ``margin`` (ν ≥ ν_min / margin)."""
    return margin * 8.0 * nu / (alpha_min(scene) * scene.h_factor * np.asarray(params.c_s))


def below_eq7(scene: Scene, params: Params) -> bool:
    """True when the scene's viscosity (physical ν, or α h c_s / 8) is below eq. 7's bound
    for some member: a run the paper would stabilise by rezoning."""
    if scene.viscosity in (Viscosity.CLEARY, Viscosity.MORRIS):
        nu = np.asarray(params.mu) / np.asarray(params.rho0)
        return bool(np.any(nu < min_stable_nu(scene, params)))
    if scene.viscosity is Viscosity.ARTIFICIAL:
        return bool(np.any(np.asarray(params.alpha) < alpha_min(scene)))
    return False


def check_run(scene: Scene, params: Params, *, allow_unstable: bool = False) -> None:
    """Refuse a scene/parameter pair that cannot give a meaningful run: a resolution eq. 7
    says cannot be stable for the viscosity (:class:`UnstableResolution`, with the run's own
    sound speed) unless ``allow_unstable``, and values no run can use
    (:class:`RefusedValue`)."""
    p = {k: np.asarray(getattr(params, k)) for k in ("mu", "rho0", "alpha", "amplitude", "omega")}
    who = " (some batch member)" if batch_size(params) else ""
    if scene.viscosity in (Viscosity.CLEARY, Viscosity.MORRIS):
        if np.any(p["mu"] <= 0):
            raise RefusedValue(
                f"mu={p['mu']}{who}: the scene's {scene.viscosity.value} viscosity needs μ > 0 "
                "[Pa s]",
                "mu",
                p["mu"],
                "; for an inviscid run use viscosity='none'",
            )
        nu = p["mu"] / p["rho0"]
        nu_min = min_stable_nu(scene, params)
        if np.any(nu < nu_min / STABILITY_MARGIN) and not allow_unstable:
            dx_max = float(np.min(max_stable_dx_for(scene, params, nu, STABILITY_MARGIN)))
            raise UnstableResolution(
                f"dx={scene.dx:.4g} m cannot be stable for ν = μ/ρ0 = {np.min(nu):.3g} m²/s"
                f"{who}: eq. 7 (paper §IV-A) asks ν ≥ α h c_s / 8 = {np.max(nu_min):.3g} m²/s "
                f"with α = {alpha_min(scene)} ({scene.kernel.value}), and runs more than "
                f"{STABILITY_MARGIN:g}× below it are refused",
                dx_max,
            )
    if scene.viscosity is Viscosity.ARTIFICIAL and np.any(p["alpha"] <= 0):
        raise RefusedValue(
            f"alpha={p['alpha']}{who}: artificial viscosity needs α > 0", "alpha", p["alpha"]
        )
    if scene.sway and not scene.motion_samples:
        for k in ("amplitude", "omega"):
            if np.any(p[k] <= 0):
                raise RefusedValue(
                    f"{k}={p[k]}{who}: a swaying scene needs {k} > 0",
                    k,
                    p[k],
                    " (set sway=False for a tank at rest)",
                )
    _check_motion(scene, params, who)


def _check_motion(scene: Scene, params: Params, who: str) -> None:
    """Heave and roll a run can take: a heave whose acceleration stays below gravity's (else
    the liquid leaves the floor), a roll whose tilted still surface stays inside the tank."""
    if scene.motion_samples:  # a time series may spin the tank: no still surface to check
        return
    g = np.sqrt(np.sum(np.asarray(params.gravity) ** 2, axis=-1))
    w = np.asarray(params.omega)
    for name, on in (("heave", scene.heave), ("roll", scene.roll)):
        if on and np.any(np.asarray(getattr(params, name)) <= 0):
            v = np.asarray(getattr(params, name))
            raise RefusedValue(f"{name}={v}{who}: a scene with {name} needs {name} > 0", name, v)
    if scene.heave and np.any(np.asarray(params.heave) * w**2 >= g):
        v = np.asarray(params.heave)
        raise RefusedValue(
            f"heave={v}{who}: its acceleration A_y ω² = {np.max(v * w**2):.3g} m/s² reaches "
            f"gravity's {np.min(g):.3g} m/s², and the liquid would leave the floor",
            "heave",
            v,
            f"; give A_y < {np.min(g / np.maximum(w, 1e-30) ** 2):.3g} m",
        )
    if scene.roll:
        _check_tilt(scene, np.asarray(params.roll), who)


def _check_tilt(scene: Scene, v, who: str) -> None:
    """Refuse a roll angle v [rad] whose tilted still surface would rise above the tank."""
    top = max(b.y1 for b in scene.fluid)
    half = 0.5 * max(b.x1 - b.x0 for b in scene.fluid)
    rise = half * np.tan(np.minimum(v, 1.5))
    if np.any(top + rise >= scene.height):
        limit = np.degrees(np.arctan((scene.height - top) / half))
        raise RefusedValue(
            f"roll={np.degrees(v)}° {who}: the still surface tilted by it rises "
            f"{np.max(rise):.3g} m at the walls, above the tank's height {scene.height} m",
            "roll",
            v,
            f"; give a roll below {limit:.3g}° or a taller tank",
        )
