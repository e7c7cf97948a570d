"""Tank motion given as a time series: read from CSV, checked, and turned into the cubic
spline coefficients that :mod:`sphjax.motion` evaluates inside the step.

A motion file is a CSV with a header row and a column ``t`` [s] (increasing), and any of

- ``x``, ``y`` [m] (sway and heave of the pivot) and ``roll_deg`` [°], displacements; or
- ``ax``, ``ay`` [m/s²] and ``roll_acc_deg`` [°/s²], accelerations, integrated twice here
  (trapezoidal rule, from rest at the first sample: a recorded acceleration with an offset
  drifts, as it would on a shake table).

The samples are resampled onto a uniform grid (their median spacing, by linear
interpolation when they are not uniform already) and interpolated by the natural cubic spline
through them, written in the uniform cubic B-spline basis: q(t) = Σ_j c_j B((t − t0)/Δ − j).
The coefficients c [3, S + 2] are traced ``Params.series``, so a run is differentiable in
them; q, q' and q'' are continuous (C²), so the body force is too. A DOF the file does not
give is zero.
"""

from __future__ import annotations

import csv
import math

import numpy as np

from .config import ConfigError

__all__ = [
    "MotionSeries",
    "read_motion_csv",
    "spline_coefficients",
    "DISPLACEMENTS",
    "ACCELERATIONS",
    "parse_harmonics",
    "harmonic_series",
]

DISPLACEMENTS = ("x", "y", "roll_deg")
ACCELERATIONS = ("ax", "ay", "roll_acc_deg")


class MotionSeries:
    """Uniform samples of (x_p [m], y_p [m], θ [rad]) [3, S] from t0 [s] every dt [s]; which
    DOFs the file gave (``dofs``: a subset of "sway", "heave", "roll")."""

    def __init__(self, t0: float, dt: float, values: np.ndarray, dofs: tuple[str, ...]):
        self.t0, self.dt, self.values, self.dofs = float(t0), float(dt), values, dofs

    @property
    def t_end(self) -> float:
        return self.t0 + self.dt * (self.values.shape[1] - 1)

    def coefficients(self) -> np.ndarray:
        """The spline coefficients [3, S + 2] of the samples (:func:`spline_coefficients`)."""
        return np.stack([spline_coefficients(v) for v in self.values])

    def drive(self, scene, params):
        """(scene, params) moved by this series instead of their harmonic motion: the DOFs it
        gives switched on (the others off), its spline coefficients traced."""
        flags = {d: d in self.dofs for d in ("sway", "heave", "roll")}
        scene = scene.replace(motion_samples=self.values.shape[1], **flags)
        params = params.replace(series=self.coefficients(), series_t0=self.t0, series_dt=self.dt)
        return scene, params


def spline_coefficients(y: np.ndarray) -> np.ndarray:
    """B-spline coefficients c [S + 2] (c_{−1} … c_S) of the natural cubic spline through
    uniform samples y [S]: (c_{k−1} + 4 c_k + c_{k+1}) / 6 = y_k, and q'' = 0 at both ends
    (c_{−1} − 2 c_0 + c_1 = 0, the same at S − 1)."""
    y = np.asarray(y, np.float64)
    s = y.shape[0]
    if s < 2:
        raise ConfigError("a motion series needs at least 2 samples")
    # With the end conditions, q(t_0) = c_0 and q(t_{S−1}) = c_{S−1}; the inner rows are
    # tridiagonal (1, 4, 1) / 6: solved by the Thomas algorithm.
    c = y.copy()
    if s > 2:
        sub = np.ones(s)
        diag = np.full(s, 4.0)
        sup = np.ones(s)
        rhs = 6.0 * y
        diag[0] = diag[-1] = 1.0
        sup[0] = sub[-1] = 0.0
        rhs[0], rhs[-1] = y[0], y[-1]
        for k in range(1, s):
            w = sub[k] / diag[k - 1]
            diag[k] -= w * sup[k - 1]
            rhs[k] -= w * rhs[k - 1]
        c[-1] = rhs[-1] / diag[-1]
        for k in range(s - 2, -1, -1):
            c[k] = (rhs[k] - sup[k] * c[k + 1]) / diag[k]
    return np.concatenate([[2 * c[0] - c[1]], c, [2 * c[-1] - c[-2]]])


def _integrate_twice(t: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Displacement from acceleration by the trapezoidal rule, from rest at t[0]."""
    v = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * np.diff(t))])
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])


def _columns(path: str, option: str) -> dict[str, np.ndarray]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise ConfigError(f"{option} {path}: cannot be read ({e.strerror})") from None
    if len(rows) < 3:
        raise ConfigError(f"{option} {path}: needs a header row and at least 2 samples")
    head = [h.strip() for h in rows[0]]
    data = {}
    for j, name in enumerate(head):
        try:
            data[name] = np.array([float(r[j]) for r in rows[1:] if r], np.float64)
        except (ValueError, IndexError):
            raise ConfigError(
                f"{option} {path}: column {name!r} has a value that is not a number"
            ) from None
    return data


def read_motion_csv(path: str, option: str = "--motion-file") -> MotionSeries:
    """The motion of a CSV file (module docstring), checked: a ``t`` column, increasing;
    displacement or acceleration columns (not both); every value finite. ``option``: the
    command-line option the messages name."""
    data = _columns(path, option)
    disp = [c for c in DISPLACEMENTS if c in data]
    acc = [c for c in ACCELERATIONS if c in data]
    if "t" not in data or not (disp or acc):
        raise ConfigError(
            f"{option} {path}: needs a column t [s] and at least one of "
            f"{', '.join(DISPLACEMENTS)} (or the accelerations {', '.join(ACCELERATIONS)}); "
            f"it has {', '.join(data) or 'none'}"
        )
    if disp and acc:
        raise ConfigError(
            f"{option} {path}: give displacements ({', '.join(disp)}) or accelerations "
            f"({', '.join(acc)}), not both"
        )
    for name, col in data.items():
        bad = ~np.isfinite(col)
        if bad.any():
            raise ConfigError(
                f"{option} {path}: column {name!r} is not finite at row "
                f"{int(np.argmax(bad)) + 2} ({col[bad][0]})"
            )
    t = data["t"]
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise ConfigError(
            f"{option} {path}: t must increase, but t = {t[k]:g} s at row {k + 2} is "
            f"followed by {t[k + 1]:g} s"
        )
    names = acc or disp
    values = []
    for c in ACCELERATIONS if acc else DISPLACEMENTS:
        col = data.get(c, np.zeros_like(t))
        if acc:
            col = _integrate_twice(t, col)
        values.append(np.radians(col) if c.startswith("roll") else col)
    dt = float(np.median(steps))
    n = int(math.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    grid = t[0] + dt * np.arange(n)
    uniform = np.stack([np.interp(grid, t, v) for v in values])
    dof_of = {"x": "sway", "ax": "sway", "y": "heave", "ay": "heave"}
    dofs = tuple(dof_of.get(c, "roll") for c in names)
    return MotionSeries(t[0], dt, uniform, dofs)


HARMONIC_DOFS = {"x": ("sway", 1.0), "y": ("heave", 1.0), "roll_deg": ("roll", math.pi / 180)}


def parse_harmonics(text: str) -> list[tuple[str, float, float, float]]:
    """The terms of ``--harmonics`` ("DOF:AMPLITUDE@RATIO[@PHASE_DEG],…"; DOF x or y [m], or
    roll_deg [°]; RATIO = ω/ω1): (dof, amplitude, ratio, phase [rad]) each, checked."""
    example = "--harmonics x:0.01@1.0,x:0.003@2.1@90"
    terms = []
    for item in text.split(","):
        dof, _, rest = item.strip().partition(":")
        parts = rest.split("@")
        try:
            nums = [float(v) for v in parts]
        except ValueError:
            nums = []
        if dof not in HARMONIC_DOFS or len(nums) not in (2, 3):
            raise ConfigError(
                f"--harmonics {item.strip()!r}: give DOF:AMPLITUDE@RATIO[@PHASE_DEG] with DOF "
                f"one of {', '.join(HARMONIC_DOFS)} (e.g. {example})"
            )
        amp, ratio, phase = (*nums, 0.0)[:3]
        if not (all(math.isfinite(v) for v in nums) and amp >= 0 and ratio > 0):
            raise ConfigError(f"--harmonics {item.strip()!r}: the amplitude must be ≥ 0 and "
                              f"the ratio ω/ω1 > 0 (e.g. {example})")  # fmt: skip
        terms.append((dof, amp, ratio, math.radians(phase)))
    return terms


def harmonic_series(terms, omega1: float, t_end: float) -> MotionSeries:
    """A sum of harmonics, q = Σ Q sin(r ω1 t + φ) per DOF (:func:`parse_harmonics`), sampled
    128 times over its shortest period from 0 to past ``t_end`` [s], for :mod:`sphjax.motion`'s
    spline. Its acceleration, the body force's, then errs by (2π/128)²/12 = 2e-4 of a term's
    Q ω², and in float32 the rounding of the coefficients' second differences adds about
    4 ε / (2π/128)² = 1e-4: denser samples would lower the first and raise the second."""
    dt = 2 * math.pi / (max(r for _, _, r, _ in terms) * omega1) / 128
    t = dt * np.arange(int(math.ceil(t_end / dt)) + 4)
    values = np.zeros((3, len(t)))
    rows = {"sway": 0, "heave": 1, "roll": 2}
    for dof, amp, ratio, phase in terms:
        name, scale = HARMONIC_DOFS[dof]
        values[rows[name]] += scale * amp * np.sin(ratio * omega1 * t + phase)
    dofs = tuple(d for d in ("sway", "heave", "roll") if np.any(values[rows[d]]))
    return MotionSeries(0.0, dt, values, dofs)
