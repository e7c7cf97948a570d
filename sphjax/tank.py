"""The swaying-tank case's bookkeeping, shared by every command that simulates the tank
(:mod:`sphjax.sloshing`, :mod:`sphjax.sweep`, :mod:`sphjax.calibrate`): the still depth and
the excitation period, the record plans (how many steps, which Δt, a record every how many
steps), the probe observer (the liquid depth at the probes) and the per-period windows of
the paper's statistic (the maximum elevation in each excitation period, §VI-B).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, Params, Scene
from .driver import choose_dt, chunk_bound
from .energy import energy_terms
from .loads import tank_loads, wall_pressure
from .probes import depth_at

__all__ = [
    "still_depth",
    "excitation_period",
    "plan_case",
    "plan_batch",
    "plan_fit",
    "ProbeDepths",
    "TankLoads",
    "WINDOW_TOLERANCE",
    "period_windows",
    "period_maxima",
    "period_stats",
]


def still_depth(scene: Scene | dict) -> float:
    """The still liquid depth H [m]: the top of the highest fluid block on the floor (the
    level the probes' elevation is measured from). ``scene``: a :class:`Scene`, or the
    scene dict a result file holds (:func:`sphjax.io.read_result`)."""
    if isinstance(scene, dict):
        blocks = [(float(b["y0"]), float(b["y1"])) for b in scene["fluid"]]
    else:
        blocks = [(b.y0, b.y1) for b in scene.fluid]
    tops = [y1 for y0, y1 in blocks if y0 == 0.0]
    if not tops:
        raise ConfigError("the scene has no fluid block on the floor (y0 = 0): no still depth")
    return float(max(tops))


def excitation_period(params: Params) -> np.ndarray:
    """2π/ω [s] of each member (float64; a 0-d array for one parameter set)."""
    return 2 * np.pi / np.asarray(jax.device_get(params.omega), dtype=np.float64)


# ---- record plans ----------------------------------------------------------------------------
# Each plan takes the stable step count of :func:`sphjax.driver.choose_dt` for the run's
# duration, picks a record interval and rounds the step count up to whole intervals (Δt only
# shrinks). The three differ in how they round the interval, and each command's runs depend
# on its own rounding (n_steps and so Δt follow from it): they are kept as they are so that
# every command's runs stay the same to the bit.


def _whole(n_steps: int, every: int) -> int:
    """``n_steps`` rounded up to a whole number of ``every``."""
    return int(math.ceil(n_steps / every)) * every


def plan_case(
    scene: Scene,
    params: Params,
    periods: float,
    records_per_period: int = 100,
    dt_factor: float = 1.0,
):
    """(n_steps, dt[(B,)], record_every) for ``periods`` excitation periods of each member:
    all members take the same number of steps, each with its own Δt within ``dt_factor``
    times its stable step, and record ``records_per_period`` times per own period."""
    t_end = periods * excitation_period(params)
    n_steps, _ = choose_dt(scene, params, t_end=t_end, dt_factor=dt_factor)
    record_every = max(1, round(n_steps / (periods * records_per_period)))
    n_steps = _whole(n_steps, record_every)
    return n_steps, t_end / n_steps, record_every


def plan_batch(scene, params, periods, duration, records_per_period, dt_factor, n_chunks):
    """(n_steps, dt [B], record_every, chunk_steps) of a sweep: a common step count, each
    member's Δt within ``dt_factor`` of its stable step, ``records_per_period`` records per
    period of the fastest member, and n_steps a whole number of equal chunks (one compiled
    chunk), at least ``n_chunks`` and each within :func:`sphjax.driver.chunk_bound`.
    ``duration``: "own" (each member ``periods`` of its own periods) or "common" (all
    ``periods`` periods of the slowest member)."""
    period = excitation_period(params)
    if duration == "own":
        t_end = periods * period
    else:
        t_end = np.full_like(period, periods * period.max())
    n_steps, _ = choose_dt(scene, params, t_end=t_end, dt_factor=dt_factor)
    records = math.ceil(float(np.max(t_end / period)) * records_per_period)
    record_every = max(1, n_steps // records)
    n_records = math.ceil(n_steps / record_every)
    per_chunk = math.ceil(n_records / max(1, min(n_chunks, n_records)))
    # no longer than the driver's bound on the work one chunk may repeat (driver.chunk_bound)
    bound = chunk_bound(scene.n_particles, record_every, period.shape[0])
    chunk = min(per_chunk * record_every, bound)
    n_steps = _whole(n_steps, chunk)  # ≥ the stable count: Δt only shrinks
    return n_steps, t_end / n_steps, record_every, chunk


def plan_members(scene, params, periods, duration, records_per_period, dt_factor, n_chunks):
    """(n_steps, dt [B], record_every, chunk_steps, member_steps [B]) of a sweep whose members
    take step counts of their own (:func:`sphjax.run`'s ``member_steps``): each member's Δt
    within ``dt_factor`` of its own stable step, a record every ``record_every`` steps (at
    least ``records_per_period`` per period of every member), each member's count a whole
    number of records, and n_steps, the longest count (the longest members take it), a
    whole number of equal chunks as in :func:`plan_batch`."""
    period = excitation_period(params)
    t_end = periods * (period if duration == "own" else np.full_like(period, period.max()))
    _, target = choose_dt(scene, params, n_steps=1, dt_factor=dt_factor)
    own = np.ceil(t_end / np.asarray(target) - 1e-9).astype(np.int64)
    per_period = own * period / t_end  # each member's steps in one of its periods
    record_every = max(1, int(np.min(per_period) // records_per_period))
    counts = np.array([_whole(int(n), record_every) for n in own], dtype=np.int64)
    n_records = int(counts.max()) // record_every
    per_chunk = math.ceil(n_records / max(1, min(n_chunks, n_records)))
    bound = chunk_bound(scene.n_particles, record_every, period.shape[0])
    chunk = min(per_chunk * record_every, bound)
    n_steps = _whole(int(counts.max()), chunk)
    counts = np.where(counts == counts.max(), n_steps, counts)
    return n_steps, t_end / counts, record_every, chunk, counts


def plan_fit(scene, params, t_end: float, records_per_period: int, dt_factor: float,
             record_every: int | None = None):  # fmt: skip
    """(n_steps, dt, record_every) of a calibration run lasting ``t_end`` [s]: a record every
    1/``records_per_period`` excitation period at the stable step (within ``dt_factor``), or
    every ``record_every`` steps where given (a joint fit's runs share one interval)."""
    if isinstance(records_per_period, bool) or not (
        isinstance(records_per_period, (int, np.integer)) and records_per_period >= 1
    ):
        raise ConfigError(
            f"records_per_period={records_per_period!r} must be an int ≥ 1 (e.g. 100)"
        )
    period = float(excitation_period(params))
    n0, dt0 = choose_dt(scene, params, t_end=t_end, dt_factor=dt_factor)
    if record_every is None:
        record_every = max(1, round(period / records_per_period / float(np.asarray(dt0))))
    n_steps = _whole(n0, record_every)
    return n_steps, t_end / n_steps, record_every


# ---- probes ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ProbeDepths:
    """The observable of the tank runs: ``{"depth": d}``, the liquid depth [m] at ``probes``
    (distances from the left wall [m], :func:`sphjax.probes.depth_at`). A value (hashable,
    equal for equal probes), so that the driver's compiled scan, keyed by its observable,
    serves every run of a scene with these probes. ``smoothing``: the probes' ℓ [m] (None:
    the scene's h)."""

    probes: tuple[float, ...]
    smoothing: float | None = None

    def __call__(self, scene, params, s):
        xp = jnp.asarray(self.probes, s.x.dtype)
        return {"depth": depth_at(scene, s.x, xp, self.smoothing)}


@dataclasses.dataclass(frozen=True)
class TankLoads:
    """The observable of ``sphjax run``: the probes' depths (as :class:`ProbeDepths`), the
    liquid's load on the tank (``force`` [2] [N/m] in the laboratory's axes, ``moment``
    [N m/m] about the pivot: :func:`sphjax.loads.tank_loads`), the energy budget's terms
    (:func:`sphjax.energy.energy_terms`: ``kinetic``, ``elastic``, ``body_power``, the
    dissipation ``D_physical`` or ``D_artificial``, ``tank_power``) and, with ``sensors``
    ((x, y) points of the tank frame [m]), ``pressure`` [S] [Pa] and its normalisation
    ``pressure_norm`` [S] (:func:`sphjax.loads.wall_pressure`)."""

    probes: tuple[float, ...]
    sensors: tuple[tuple[float, float], ...] = ()
    smoothing: float | None = None  # the probes' ℓ [m] (None: the scene's h)
    needs_neighbours = True  # called with the neighbour list (sphjax.scan.Observe)

    def __call__(self, scene, params, s, nb):
        out = ProbeDepths(self.probes, self.smoothing)(scene, params, s)
        loads = tank_loads(scene, params, s.x, s.v, s.delta, s.t, nb)  # one walls-only call
        out.update(loads)
        out.update(energy_terms(scene, params, s.x, s.v, s.delta, s.t, nb, loads))
        if self.sensors:
            xy = jnp.asarray(self.sensors, s.x.dtype)
            out["pressure"], out["pressure_norm"] = wall_pressure(
                scene, params, s.x, s.delta, s.t, xy
            )
        return out


# ---- per-period windows ----------------------------------------------------------------------

# The window of period k is (kT, (k+1)T], its ends moved later by WINDOW_TOLERANCE times the
# record's length, and a record counts the periods it covers to that tolerance. Why this one:
# the record times come from the run's clock, which in float32 is exact to half an ulp
# (6e-8 of t ≤ the length), so a record meant to fall on a period's end lands a hair either
# side of it. With a tolerance below that rounding (the former 1e-12 s at the ends, 1e-9 of
# a period in the count), which window such a record fell into, and whether a run ending
# on its last period's end counted that period, was decided by the clock's rounding; a
# record exactly on an end even fell into both windows. 1e-6 of the length is well above the
# rounding and far below a record interval (while a record holds fewer than 10⁶ records), so
# a record on an end always closes the period it ends and no record is in two windows. The
# sweeps used it already; the runs' summaries and the calibration's windows now do too.
WINDOW_TOLERANCE = 1e-6


def period_windows(t, period: float, n_periods: int | None = None) -> np.ndarray:
    """Boolean masks [k, T] of the record times ``t`` [T] (numpy) in each full period
    (kT, (k+1)T] of length ``period`` [s] (ends to :data:`WINDOW_TOLERANCE` of the record's
    length), the last ``n_periods`` of them (default all); windows holding no record are
    left out."""
    t = np.asarray(t, dtype=np.float64)
    if t.size == 0:
        return np.zeros((0, 0), dtype=bool)
    tol = WINDOW_TOLERANCE * float(t[-1])
    k_all = int(math.floor((float(t[-1]) + tol) / period))
    ks = range(k_all) if n_periods is None else range(max(0, k_all - n_periods), k_all)
    masks = [(t > k * period + tol) & (t <= (k + 1) * period + tol) for k in ks]
    masks = [m for m in masks if m.any()]
    return np.asarray(masks, dtype=bool).reshape(len(masks), len(t))


def period_maxima(t, eta, period: float, n_periods: int | None = None):
    """The paper's statistic (§VI-B): the maximum of ``eta`` in each full period of length
    ``period`` (:func:`period_windows`; the last ``n_periods`` of them, default all), their
    mean and standard deviation. t [T], eta [T] or [T, P] (numpy). Returns (maxima [k(, P)],
    mean, std); mean and std are NaN when the record covers no whole period."""
    eta = np.asarray(eta)
    maxima = np.asarray([np.max(eta[m], axis=0) for m in period_windows(t, period, n_periods)])
    if len(maxima) == 0:
        return maxima, np.nan, np.nan
    return maxima, maxima.mean(axis=0), maxima.std(axis=0)


def period_stats(t, series, period: float) -> dict:
    """A record's summary as the commands print it: the per-period maxima of ``series`` [T]
    (:func:`period_maxima`), their mean and standard deviation (None when the record covers
    no whole period) and the record's largest value (None when it is empty)."""
    maxima, mean, std = period_maxima(t, np.asarray(series), float(period))
    whole = len(maxima) > 0
    return {"per_period_max": [float(m) for m in maxima],
            "mean": float(mean) if whole else None, "std": float(std) if whole else None,
            "max": float(np.max(series)) if len(series) else None}  # fmt: skip
