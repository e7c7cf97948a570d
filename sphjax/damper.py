"""The tank on a structure as a case of the command line: the structure's options, their
checks, and the structure's summary (:mod:`sphjax.structure` is the model).

A structure is asked for with ``--mass-ratio`` (μ = m_l / M, the liquid's mass over the
structure's). Its frequency is ``--structure-frequency`` [Hz] or ``--tuning`` (ω1 / ω_s, the
damper's tuning ratio; default 1, tuned to the first sloshing mode), its damping ratio
``--structure-damping``. It is driven by the ground, harmonically (``--amplitude``, the
ground's sway at ω) or by a record (``--ground-motion FILE``: a CSV of t with x or ax, an
accelerogram), and/or by a harmonic force ``--structure-force`` F0/M [m/s²] at ω.
"""

from __future__ import annotations

import math

import numpy as np

from .config import MASS_RATIO_MAX, ConfigError, Params, Scene
from .series import read_motion_csv
from .tank import period_stats, still_depth
from .theory import omega1

__all__ = ["add_structure_arguments", "structure_options", "ground_motion", "structure_summary"]


def add_structure_arguments(p) -> None:
    """The structure's options (module docstring)."""
    g = p.add_argument_group("the tank on a structure (a tuned liquid damper)")
    g.add_argument(
        "--mass-ratio", type=float, default=None, metavar="MU",
        help="put the tank on a 1-DOF structure: the liquid's mass over the structure's "
        f"(0 < μ < {MASS_RATIO_MAX:g}; dampers use 0.01-0.05)",
    )  # fmt: skip
    g.add_argument(
        "--structure-frequency", type=float, default=None, metavar="HZ",
        help="the structure's natural frequency [Hz] (default: ω1, with --tuning 1)",
    )  # fmt: skip
    g.add_argument(
        "--tuning", type=float, default=None,
        help="the tuning ratio ω1/ω_s, the first sloshing frequency over the structure's "
        "(instead of --structure-frequency)",
    )  # fmt: skip
    g.add_argument(
        "--structure-damping", type=float, default=0.01, metavar="ZETA",
        help="the structure's damping ratio ζ_s (default 0.01)",
    )  # fmt: skip
    g.add_argument(
        "--structure-force", type=float, default=0.0, metavar="F0/M",
        help="a harmonic force F0 sin(ωt) on the structure, per its mass [m/s²]",
    )  # fmt: skip
    g.add_argument(
        "--ground-motion", default=None, metavar="CSV",
        help="the ground's motion under the structure: columns t [s] and x [m] (or the "
        "acceleration ax [m/s²], an accelerogram); instead of the harmonic --amplitude",
    )  # fmt: skip


def _given(o) -> list[str]:
    """The structure options given (other than their defaults)."""
    given = [("--structure-frequency", o.structure_frequency), ("--tuning", o.tuning),
             ("--ground-motion", o.ground_motion)]  # fmt: skip
    out = [name for name, v in given if v is not None]
    if o.structure_force:
        out.append("--structure-force")
    return out


def structure_options(o, length: float, depth: float) -> dict:
    """The keywords of :func:`sphjax.scenes.sloshing_tank` for the options ``o`` (a
    :class:`sphjax.sloshing.CaseOptions`): ``{}`` without ``--mass-ratio``; each option
    checked before any compute, naming the option, its value and one that works."""
    if o.mass_ratio is None:
        if _given(o):
            raise ConfigError(
                f"{', '.join(_given(o))} describe the structure under the tank: give its "
                "mass ratio too (e.g. --mass-ratio 0.02)"
            )
        return {}
    mu, zeta, force = o.mass_ratio, o.structure_damping, o.structure_force
    if not (math.isfinite(mu) and 0 < mu < MASS_RATIO_MAX):
        raise ConfigError(
            f"--mass-ratio {mu:g} must be in (0, {MASS_RATIO_MAX:g}): the structure feels the "
            "liquid's load of the step before, stable for a structure heavier than the liquid "
            "(e.g. --mass-ratio 0.02)"
        )
    if not (math.isfinite(zeta) and 0 <= zeta < 1):
        raise ConfigError(f"--structure-damping {zeta:g} must be in [0, 1) (e.g. 0.01)")
    if not math.isfinite(force):
        raise ConfigError(f"--structure-force {force:g} must be finite [m/s²] (e.g. 0.05)")
    w1 = omega1(length, depth)
    if o.structure_frequency is not None and o.tuning is not None:
        raise ConfigError("give --structure-frequency or --tuning, not both")
    if o.structure_frequency is not None:
        f = o.structure_frequency
        if not (math.isfinite(f) and f > 0):
            raise ConfigError(f"--structure-frequency {f:g} must be > 0 [Hz] (e.g. "
                              f"{w1 / (2 * math.pi):.3g}, the first sloshing mode's)")  # fmt: skip
        ws = 2 * math.pi * f
    else:
        tuning = 1.0 if o.tuning is None else o.tuning
        if not (math.isfinite(tuning) and tuning > 0):
            raise ConfigError(f"--tuning {tuning:g} must be > 0 (e.g. --tuning 1: tuned)")
        ws = w1 / tuning
    return dict(structure=True, structure_omega=ws, structure_damping=zeta, mass_ratio=mu,
                structure_force=force)  # fmt: skip


def ground_motion(scene: Scene, params: Params, path: str):
    """The case with the ground swayed by the record ``path`` (:mod:`sphjax.series`; a
    column x or ax only) under the structure."""
    series = read_motion_csv(path, option="--ground-motion")
    if series.dofs != ("sway",):
        raise ConfigError(
            f"--ground-motion {path}: the ground moves the structure horizontally; give the "
            f"column x (or ax) only, not {', '.join(d for d in series.dofs if d != 'sway')}"
        )
    return series.drive(scene, params)


def structure_summary(scene: Scene, params: Params, t, structure, period: float) -> dict:
    """The structure's response: per-period maxima of |X| [m] (relative to the ground) and of
    |x_g'' + X''| [m/s²] (the absolute acceleration a floor feels), with the structure's
    parameters; for a force drive, the peak's dynamic amplification |X| ω_s² / (F0/M)."""
    if not scene.structure or len(t) == 0:
        return {}
    s = np.asarray(structure)
    acc = s[:, 3]
    ws = float(params.structure_omega)
    out = {
        "omega_s": ws,
        "tuning": omega1(scene.length, still_depth(scene)) / ws,
        "damping_ratio": float(params.structure_damping),
        "mass_ratio": float(params.mass_ratio),
        "displacement": period_stats(t, np.abs(s[:, 0]), period),
        "acceleration": period_stats(t, np.abs(acc), period),
    }
    f0 = float(params.structure_force)
    if f0 and out["displacement"]["mean"] is not None:
        out["amplification"] = out["displacement"]["mean"] * ws * ws / abs(f0)
    return out
