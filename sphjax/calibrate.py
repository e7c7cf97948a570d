"""Calibration: fit scalar parameters (α, μ, ω, A, c_s) to reference wave heights with Adam.

A reference is a time series of the elevation η = depth − H at named probes, or the
per-period maxima of η (the paper's statistic, §VI-B), read from CSV or HDF5 by
:func:`load_reference` and checked before any compute. :func:`calibrate` runs Adam (optax)
on θ = log(p / p0) for each fitted parameter p (all fittable parameters are positive; the
log makes a step a relative change and puts every parameter on the same scale), with the
loss normalised by the reference's mean square, so that one learning rate suits every case.

Reference formats
-----------------
CSV, first row the column names:

- series: ``t`` [s] then one column per probe of η [m]; a probe column is named by its
  distance from the left wall in metres (``0.05``, ``x=0.05``) or mapped to one through
  ``probes={"H": 0.05}`` (CLI ``--reference-probes H=0.05``);
- per-period maxima: ``period`` (k = 0, 1, ...: the window (kT, (k+1)T]) then the probes.

HDF5: ``t`` [T], ``elevation`` [T, P] and ``probe_x`` [P] [m], at the root or in
``records/`` (the layout ``sphjax run`` writes, so a run can be the reference), or
``maxima`` [K, P] and ``probe_x`` for per-period maxima.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import ConfigError, Params, Scene
from .ensemble import (
    AGREEING,
    ENSEMBLE_LOSSES,
    EnsembleObjective,
    ensemble_mesh,
    ensemble_runs,
    perturbed_states,
)
from .figures import fit_figure
from .grad import Objective, period_soft_maxima
from .io import _write_params, atomic_h5, atomic_path, scene_to_dict
from .neighbours import allocate, list_sizes
from .rezone import with_rezoning
from .run import SimulationError
from .tank import (
    ProbeDepths,
    excitation_period,
    period_maxima,
    period_windows,
    plan_fit,
    still_depth,
)

__all__ = ["Reference", "load_reference", "FitResult", "calibrate", "write_fit", "plot_fit"]

FITTABLE = ("alpha", "mu", "omega", "amplitude", "c_s")
# estimator="auto" differentiates one run exactly up to this many steps (the exact gradient
# matches central differences over 10³ steps and is chaotic beyond ~10⁴, sphjax.grad) and
# fits the ensemble-averaged loss with filtered tangents beyond (sphjax.ensemble).
EXACT_STEPS = 3000
ESTIMATORS = ("auto", "exact", "perturbation", "tangent")


@dataclasses.dataclass(frozen=True)
class Reference:
    """Reference wave heights. kind "series": ``t`` [T] s and ``values`` [T, P] elevation [m];
    kind "maxima": ``t`` holds the period indices [K] and ``values`` [K, P] the maxima [m].
    ``probe_x`` [P]: probe distance from the left wall [m]."""

    path: str
    kind: str
    t: np.ndarray
    values: np.ndarray
    probe_x: np.ndarray
    columns: tuple[str, ...]

    def maxima(self, period: float) -> Reference:
        """A series as its per-period maxima over the windows (kT, (k+1)T] (the paper's
        statistic, :func:`sphjax.tank.period_maxima`); maxima are returned as they are."""
        if self.kind == "maxima":
            return self
        m, _, _ = period_maxima(self.t, self.values, period)
        if len(m) == 0:
            raise ConfigError(
                f"{self.path}: the series lasts {self.t[-1]:g} s, less than one period "
                f"({period:g} s); per-period maxima need at least one whole period"
            )
        t = np.arange(len(m), dtype=np.float64)
        return dataclasses.replace(self, kind="maxima", t=t, values=np.asarray(m, np.float64))

    def check_scene(self, scene: Scene) -> None:
        """Refuse probes outside the tank of ``scene``."""
        for name, x in zip(self.columns, self.probe_x):
            if not 0.0 <= float(x) <= scene.length:
                raise ConfigError(
                    f"{self.path}: probe column {name!r} at x = {x:g} m lies outside the tank "
                    f"[0, {scene.length:g}] m; give its distance from the left wall in metres"
                )


def _probe_position(path, name, probes):
    if probes and name in probes:
        return float(probes[name])
    s = name.strip()
    for prefix in ("x=", "x_", "x"):
        if s.lower().startswith(prefix):
            s = s[len(prefix) :]
            break
    try:
        return float(s)
    except ValueError:
        raise ConfigError(
            f"{path}: column {name!r} is neither a probe position in metres (e.g. '0.05') nor "
            f"in the probe map; rename it or map it (probes={{{name!r}: 0.05}}, CLI "
            f"--reference-probes {name}=0.05)"
        ) from None


def _check_values(path, kind, t, values, columns):
    axis = "t" if kind == "series" else "period"
    if len(t) == 0:
        raise ConfigError(f"{path}: no data rows; the file needs a header and ≥ 2 rows")
    if kind == "series" and len(t) < 2:
        raise ConfigError(f"{path}: one data row; a time series needs ≥ 2 rows")
    if values.ndim != 2 or values.shape[1] == 0:
        raise ConfigError(
            f"{path}: no probe column; add one column of elevation [m] per probe beside {axis!r}"
        )
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        raise ConfigError(f"{path}: field {axis!r} row {i + 1} is {t[i]}; give finite values")
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])
        raise ConfigError(
            f"{path}: field {columns[j]!r} row {i + 1} is {values[i, j]}; remove the row or "
            "fill the gap (NaN and inf are refused)"
        )
    if np.any(t < 0):
        i = int(np.argmax(t < 0))
        raise ConfigError(f"{path}: field {axis!r} row {i + 1} = {t[i]} is negative; must be ≥ 0")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        raise ConfigError(
            f"{path}: field {axis!r} is not strictly increasing (row {i + 1}: {t[i]:g} after "
            f"{t[i - 1]:g}); sort the rows and drop duplicates"
        )
    if kind == "maxima" and np.any(t != np.round(t)):
        raise ConfigError(f"{path}: field 'period' must hold whole period indices 0, 1, ...")


def _read_csv(path, probes):
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text CSV file") from None
    if not rows:
        raise ConfigError(f"{path}: the file is empty; it needs a header row and data rows")
    header = [c.strip() for c in rows[0]]
    lower = [c.lower() for c in header]
    if "t" in lower:
        kind, key = "series", lower.index("t")
    elif "period" in lower:
        kind, key = "maxima", lower.index("period")
    else:
        raise ConfigError(
            f"{path}: missing column 't' (a time series) or 'period' (per-period maxima) in "
            f"the header {header}; the first row must name the columns, e.g. 't,0.05'"
        )
    cols = [c for i, c in enumerate(header) if i != key]
    data = []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise ConfigError(
                f"{path}: line {n} has {len(r)} fields, the header {len(header)}; every row "
                "needs a value for every column"
            )
        try:
            data.append([float(c) for c in r])
        except ValueError:
            raise ConfigError(f"{path}: line {n} holds a non-number: {r}") from None
    data = np.asarray(data, dtype=np.float64).reshape(len(data), len(header))
    t = data[:, key]
    values = np.delete(data, key, axis=1)
    _check_values(path, kind, t, values, cols)
    px = np.asarray([_probe_position(path, c, probes) for c in cols])
    return Reference(path, kind, t, values, px, tuple(cols))


def _read_h5(path):
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ConfigError(f"{path}: not a readable HDF5 file ({e})") from None
    with f:
        g = f["records"] if "records" in f else f
        if "probe_x" not in g:
            raise ConfigError(
                f"{path}: missing dataset 'probe_x' (probe positions [m]); the file needs "
                "'probe_x' with 't' and 'elevation', or with 'maxima'"
            )
        px = np.atleast_1d(np.asarray(g["probe_x"][()], dtype=np.float64))
        if "elevation" in g and "t" in g:
            kind, t = "series", np.asarray(g["t"][()], np.float64)
            values = np.asarray(g["elevation"][()], np.float64)
        elif "maxima" in g:
            kind, values = "maxima", np.asarray(g["maxima"][()], np.float64)
            t = np.arange(len(values), dtype=np.float64)
        else:
            have = sorted(g.keys())
            raise ConfigError(
                f"{path}: missing dataset 't' and 'elevation' (or 'maxima'); found {have}"
            )
    if values.ndim == 1:
        values = values[:, None]
    cols = tuple(f"{x:g}" for x in px)
    if values.ndim != 2 or values.shape[0] != len(t) or values.shape[1] != len(px):
        raise ConfigError(
            f"{path}: field 'elevation' has shape {values.shape}, expected ({len(t)}, "
            f"{len(px)}) for {len(t)} times and {len(px)} probes"
        )
    _check_values(path, kind, t, values, cols)
    return Reference(path, kind, t, values, px, cols)


def load_reference(path, *, probes: dict | None = None, scene: Scene | None = None) -> Reference:
    """Read and check a reference (CSV or HDF5, see the module docstring). ``probes`` maps
    CSV column names to probe positions [m]; with ``scene`` the probes must lie in its tank.
    Every problem raises :class:`ConfigError` naming the file, the field and the fix."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: reference file not found")
    if os.path.getsize(path) == 0:
        raise ConfigError(f"{path}: the file is empty; it needs a header row and data rows")
    with open(path, "rb") as f:
        magic = f.read(8)
    ref = _read_h5(path) if magic == b"\x89HDF\r\n\x1a\n" else _read_csv(path, probes)
    if scene is not None:
        ref.check_scene(scene)
    return ref


# ---- the fit ---------------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    """A finished fit. ``values``/``initial``: name → value; ``history``: one dict per Adam
    iteration (``iteration``, ``loss`` and each parameter, before the update); ``t`` [R] and
    ``fitted``/``first`` [R, P]: the simulated elevation [m] at the reference probes with the
    fitted and the starting values; ``rms`` [m]: root-mean-square misfit of the fitted run
    (interpolated at the reference times, or of the soft per-period maxima). ``averaged``: how
    many of the last iterates ``values`` averages (1: ``values`` is the last iterate);
    ``last``: the last iterate itself. ``warnings``: what :func:`undetermined` and
    :func:`forgotten_starts` found."""

    names: tuple[str, ...]
    values: dict
    initial: dict
    history: list
    loss: float
    rms: float
    reference: Reference
    t: np.ndarray
    fitted: np.ndarray
    first: np.ndarray
    period: float
    fit_from: float
    wall_time: float
    dt: float
    n_steps: int
    estimator: str = "exact"
    members: int = 1
    averaged: int = 1
    last: dict | None = None
    warnings: tuple[str, ...] = ()


# A parameter whose doubling would move the loss by less than this fraction of it, by every
# gradient the fit saw, is one the record does not determine.
UNDETERMINED = 0.01


def undetermined(history: Sequence[dict], names: Sequence[str]) -> tuple[str, ...]:
    """Warnings for the parameters the reference does not determine: those for which even the
    largest gradient of the fit, |∂L/∂ln p|, times ln 2 (a doubling of p) is below
    ``UNDETERMINED`` of the largest loss. Adam's steps are normalised, so such a fit still
    moves p by the learning rate each iteration, in whatever direction the tiny gradient
    points, and its "fitted" value is where the iterations ran out, not a minimum. The fix
    is a record that depends on p: a finer resolution (a coarse one's own dissipation can
    outweigh the liquid's viscosity), more periods, or probes where p matters."""
    steps = [e for e in history if all(f"grad_{n}" in e for n in names)]
    if not steps:
        return ()
    top = max(abs(float(e["loss"])) for e in steps)
    out = []
    for n in names:
        g = max(abs(float(e[f"grad_{n}"]) * float(e[n])) for e in steps)  # |∂L/∂ln p|
        if not g * math.log(2) < UNDETERMINED * top:
            continue
        first, last = float(steps[0][n]), float(history[-1][n])
        out.append(
            f"{n} is not determined by the reference: over {len(steps)} iterations the largest "
            f"|dloss/dln {n}| was {g:.3g}, so doubling {n} would change the loss "
            f"({top:.4g}) by at most {100 * g * math.log(2) / top:.2g} %; {n} went "
            f"{first:.4g} → {last:.4g} at Adam's step size, not to a minimum. Fit against a "
            "record that depends on it: a finer resolution (--rows), more periods, or "
            "probes where it matters"
        )
    return tuple(out)


def forgotten_starts(history: Sequence[dict], names: Sequence[str]) -> tuple[str, ...]:
    """A warning when, at some iterations, the members' runs from different starts gave one
    loss (the entries' ``agreeing``, :meth:`sphjax.ensemble.EnsembleObjective.agreeing`):
    the loss did not depend on the start there, so the steps' standard errors were zero from
    those runs and say nothing of the estimate's error."""
    hits = [(e["iteration"], row) for e in history for row in e.get("agreeing", ())]
    if not hits:
        return ()
    shown = "; ".join(
        f"iteration {it}: " + ", ".join(f"{n} = {row[n]:.4g}" for n in names)
        for it, row in hits[:4]
    ) + ("; ..." if len(hits) > 4 else "")
    return (
        f"at {len(hits)} of the fit's parameter values ({shown}) the members, from different "
        f"perturbed starts, gave one loss (to {AGREEING:g} of it): the runs forgot their "
        "starts (a rezoned run does within seconds: benchmarks/start_memory.py) and nothing "
        "later grew them apart, so the loss there does not depend on the start. The members' "
        "standard errors (grad_*_se) are zero from those runs and more members add nothing: "
        "a step there is a central difference of one run's loss over the parameter's e^(±σ), "
        "and how the loss varies between those two values is what no standard error shows",
    )


def _loss_fn(ref: Reference, times, depth, fit_from, period, temperature):
    """The normalised loss of records and the misfit function (both jax)."""
    if ref.kind == "series":
        sel = ref.t >= fit_from
        t_ref = jnp.asarray(ref.t[sel])
        target = ref.values[sel]
        tt = jnp.asarray(times)

        def misfit(eta):
            sim = jnp.stack([jnp.interp(t_ref, tt, eta[:, j]) for j in range(eta.shape[1])], axis=1)
            return sim - jnp.asarray(target, eta.dtype)

    else:
        ks = ref.t.astype(int)
        n_avail = len(period_windows(times, period))
        keep = ks[ks < n_avail]
        target = ref.values[ks < n_avail]

        def misfit(eta):
            m = period_soft_maxima(times, eta, period, temperature)
            return m[keep] - jnp.asarray(target, eta.dtype)

    scale = float(np.mean(target**2)) or 1.0

    def loss(records):
        eta = records["depth"] - depth
        return jnp.mean(misfit(eta) ** 2) / scale

    return loss, misfit, scale


# ---- a fit's checkpoint: what resuming it needs, written after every iteration -----------

CHECKPOINT_VERSION = 1


def _fit_key(scene, params, reference, **settings) -> dict:
    """What a resumed fit must share with the one that wrote the checkpoint: the settings
    as given, and digests of the scene, the parameters and the reference's data."""

    def digest(*parts) -> str:
        h = hashlib.sha256()
        for part in parts:
            h.update(part if isinstance(part, bytes) else json.dumps(part).encode())
        return h.hexdigest()[:16]

    fields = {f.name: np.asarray(getattr(params, f.name)).tolist()
              for f in dataclasses.fields(params)}  # fmt: skip
    ref = (reference.kind, np.asarray(reference.t, np.float64).tobytes(),
           np.asarray(reference.values, np.float64).tobytes(),
           np.asarray(reference.probe_x, np.float64).tobytes())  # fmt: skip
    return dict(settings, scene=digest(scene_to_dict(scene)), params=digest(fields),
                reference=digest(*ref))  # fmt: skip


@dataclasses.dataclass
class _Kept:
    """What a fit's checkpoint holds: θ, the optimiser's state, the history and iterates so
    far, and what spares a resumed fit the start's runs: the first member's series at the
    start (``first``, for the figure; None in a checkpoint written without it) and the sizes
    of an ensemble's neighbour list as its runs left it (``lists``, as :func:`sphjax.
    neighbours.allocate` takes them; None: the start's own), so that the overflows the
    earlier part met are not met again."""

    theta: jax.Array
    state: object
    history: list
    iterates: list
    first: np.ndarray | None = None
    lists: dict | None = None


def _save_fit_checkpoint(path, key, theta, opt_state, history, iterates, first, lists) -> None:
    leaves = [np.asarray(a).tolist() for a in jax.tree.leaves(opt_state)]
    data = dict(version=CHECKPOINT_VERSION, key=key, theta=np.asarray(theta).tolist(),
                opt_state=leaves, history=history,
                iterates=[np.asarray(t).tolist() for t in iterates],
                first=np.round(np.asarray(first, np.float64), 10).tolist(),  # 0.1 nm
                lists=lists)  # fmt: skip
    with atomic_path(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(data, f)


def _load_fit_checkpoint(path, key, theta, opt_state) -> _Kept:
    """What the checkpoint at ``path`` holds (:class:`_Kept`), refused (naming what
    differs) unless it was written by the same fit."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as e:
        raise ConfigError(f"resume: cannot read the fit checkpoint {path}: {e}") from None
    if data.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(
            f"resume: {path} is not a fit checkpoint of version {CHECKPOINT_VERSION}; "
            "delete it to start the fit afresh"
        )
    differ = [k for k in sorted(set(key) | set(data["key"])) if data["key"].get(k) != key.get(k)]
    if differ:
        was = ", ".join(f"{k}: {data['key'].get(k)!r} there, {key.get(k)!r} here" for k in differ)
        raise ConfigError(
            f"resume: the checkpoint {path} is of another fit ({was}); give the options it "
            "was started with, or delete it to start afresh"
        )
    template, treedef = jax.tree.flatten(opt_state)
    leaves = [jnp.asarray(v, dtype=t.dtype) for v, t in zip(data["opt_state"], template)]
    state = jax.tree.unflatten(treedef, leaves)
    th = jnp.asarray(data["theta"], dtype=theta.dtype)
    first = data.get("first")
    return _Kept(th, state, data["history"], [np.asarray(t, np.float64) for t in data["iterates"]],
                 first=None if first is None else np.asarray(first, np.float64),
                 lists=data.get("lists"))  # fmt: skip


def _ensemble_spread(obj, names) -> dict:
    """What an ensemble's history entry adds about its noise: the losses of the runs behind
    the estimate (``run_losses``; with "perturbation" the θ·e^(σξ) runs first) and the
    standard error over the members of each parameter's gradient estimate
    (``grad_<name>_se``; with one member there is none), and the parameters at which the
    members gave one loss (``agreeing``: :meth:`EnsembleObjective.agreeing`)."""
    out = {"run_losses": obj.last_losses.tolist()}  # float64 already (value_and_grad)
    se = obj.standard_error()
    out.update({f"grad_{n}_se": se[n] for n in names if math.isfinite(se[n])})
    agree = obj.agreeing()
    if len(agree):  # members that are one run there (forgotten_starts)
        out["agreeing"] = [dict(zip(names, r.tolist())) for r in agree]
    return out


def gradient_note(entry: dict, names) -> str:
    """ ", dL/dln p = G ± SE" per parameter of a history entry: the step's gradient in the
    log-parameter that the fit steps, with the members' standard error where it has one
    (:func:`calibrate`'s ``grad_<name>_se``), and the values where the members gave one loss
    (``agreeing``: :func:`forgotten_starts`); "" for an entry without a gradient (the final
    one)."""
    parts = []
    for n in names:
        if f"grad_{n}" not in entry:
            continue
        se = entry.get(f"grad_{n}_se")
        pm = f" ± {se * entry[n]:.2g}" if se is not None else ""
        parts.append(f", dL/dln {n} = {entry[f'grad_{n}'] * entry[n]:.3g}{pm}")
    if parts and entry.get("agreeing"):
        at = "; ".join(", ".join(f"{n} = {row[n]:.4g}" for n in names) for row in entry["agreeing"])
        parts.append(f" (the members gave one loss at {at})")
    return "".join(parts)


def rerun_note(entry: dict) -> str:
    """ ", N re-run after a list overflow (K steps)" for a history entry that re-ran, else
    ""."""
    if "reruns" not in entry:
        return ""
    steps = f" ({entry['rerun_steps']} steps)" if "rerun_steps" in entry else ""
    return f", {entry['reruns']} re-run after a list overflow{steps}"


def calibrate(
    scene: Scene,
    params: Params,
    reference: Reference,
    *,
    names: Sequence[str] = ("alpha",),
    iterations: int = 30,
    learning_rate: float = 0.2,
    b1: float = 0.5,
    t_end: float | None = None,
    fit_from: float = 0.0,
    records_per_period: int = 100,
    temperature: float | None = None,
    remat="auto",
    dt_factor: float = 0.9,
    mode: str = "auto",
    tol: float = 0.0,
    log: Callable[[dict], None] | None = None,
    allow_unstable: bool = False,
    rezone_interval: float | None = None,
    estimator: str = "auto",
    members: int = 4,
    sigma: float = 0.1,
    window_periods: float = 0.05,
    tangent_filter: str = "reset",
    scale: float = 1e-3,
    seed: int = 0,
    mesh="auto",
    average_last: int = 0,
    checkpoint=None,
    resume: bool = False,
    ensemble_loss: str = "members",
    run_progress: Callable[[int, int], None] | None = None,
) -> FitResult:
    """Fit ``names`` (from α, μ, ω, A, c_s) of ``params`` to ``reference`` by Adam.

    The run lasts ``t_end`` (default: the last reference time, or the last reference
    period); records are taken ``records_per_period`` times per excitation period 2π/ω; only
    reference times ≥ ``fit_from`` [s] enter the loss (to skip a start-up transient).
    ``temperature`` [m] of the soft per-period maxima (default 2 % of the largest reference
    maximum). ``mode``: "reverse" (checkpointed by ``remat``), "forward" (one jvp per
    parameter) or "auto" (forward for up to 2 parameters, where it is cheaper).
    ``tol``: stop when an iteration changes every log-parameter by less than this.
    ``average_last`` K ≥ 2: the fitted values are the geometric mean of the last K iterates
    (Polyak-Ruppert tail averaging, for the ensemble estimators: their gradient is an
    estimate, so the iterates wander about the minimum by its noise, and the mean of K
    nearly independent ones has up to √K less spread than the last); the final loss and
    ``rms`` are measured there. 0 or 1: the last iterate.
    ``iterations=0`` fits nothing: the result holds the loss and misfit at ``params``, from
    forward runs alone (no gradient is taken).
    ``log(entry)`` is called after every iteration; an entry whose runs overflowed their
    neighbour list, and were run again with a larger one (an ensemble's: the chunk that
    overflowed), says how often in ``reruns`` and, with an ensemble, the steps advanced
    again in ``rerun_steps`` (:func:`rerun_note`); with an ensemble estimator each entry
    also counts the
    neighbour-list rebuilds of the runs that gave its loss (``rebuilds``, as
    ``EnsembleObjective.last_rebuilds`` counts them: runs vmapped together count once), the
    losses of those runs (``run_losses``) and, with two members or more, the standard error
    over the members of each gradient estimate (``grad_<name>_se``, in the units of
    ``grad_<name>``): whether an iteration's step follows the loss or the members' noise.
    ``rezone_interval`` [s]: rezone onto the lattice this often
    (:mod:`sphjax.rezone`).
    ``checkpoint``: a path written (atomically) after every iteration with what resuming
    needs: θ, the optimiser's state, the history, the start's ``first`` series and the sizes
    of an ensemble's neighbour list. ``resume``: continue from it; the fit's settings, scene,
    parameters and reference must be those it was written with (else refused, naming what
    differs, before any run). A resumed fit ends as the uninterrupted one would (the
    ensemble's starts and directions are fixed by ``seed``) without the start's runs, and
    its runs start from the list the earlier part's overflows enlarged (a checkpoint
    without these, of an earlier sphjax, runs the start again). A run of an ensemble's
    gradient that blows up raises :class:`sphjax.SimulationError` naming the iteration, the
    parameters and the blow-up's step, member and particle.

    ``estimator``: "exact" differentiates one run (exact, and useful while the run is short:
    ≲ 10³-10⁴ steps, beyond which the particles' chaos makes the pointwise gradient grow
    without bound); "perturbation" fits the loss averaged over ``members`` starts perturbed
    by ``scale`` · dx (``seed``), each run at θ·e^(±σξ) (``sigma``), whose gradient it
    estimates without differentiating the trajectory (:class:`sphjax.ensemble.
    EnsembleObjective`); "tangent" the same ensemble with windowed forward-mode tangents
    (``window_periods`` excitation periods, filter ``tangent_filter``; biased, for study);
    "auto" (default) is "exact" up to ``EXACT_STEPS`` steps and "perturbation" beyond.
    ``ensemble_loss`` (perturbation): "members" (default) fits ⟨L⟩, the mean of the members'
    losses, which is (mean misfit)² plus the members' spread about their mean: a term that
    favours parameters that damp the chaos (in the twin at H/dx = 3, larger μ); "mean" fits
    the loss of the members' mean misfit (their mean per-period maxima or series against the
    reference), whose spread term is M times smaller, with 2·M runs per parameter. With an
    ensemble the loss, the gradient and ``rms`` are ensemble means, and ``fitted``/``first``
    are the first member's series. ``mesh``: the devices the ensemble's runs are shared
    over (:func:`sphjax.ensemble.ensemble_mesh`; "auto": all visible devices that divide
    them, None: one device). ``run_progress(done, total)``: called after each chunk of an
    ensemble's forward runs (steps of that call's runs, from 0 again in each call; the
    iterations of a whole-record fit are long), e.g. a :class:`sphjax.progress.Progress`.
    Adam (optax) steps θ = log(p/p0) with a
    cosine-decayed ``learning_rate`` and momentum ``b1`` = 0.5 (optax's 0.9 overshoots a
    near-quadratic minimum by tens of percent and needs ≫ 30 iterations to settle).
    """
    t0 = time.perf_counter()
    names = tuple(names)
    for n in names:
        if n not in FITTABLE:
            raise ConfigError(f"cannot fit {n!r}: choose from {', '.join(FITTABLE)}")
    if estimator not in ESTIMATORS:
        raise ConfigError(
            f"estimator={estimator!r} must be one of {', '.join(map(repr, ESTIMATORS))}"
        )
    if mode not in ("auto", "reverse", "forward"):
        raise ConfigError(f"mode={mode!r} must be 'auto', 'reverse' or 'forward'")
    if mode == "auto":  # measured (bench_grad.py, 80 / 1350 particles): 1 jvp costs 2.5 /
        # 2.6 forward runs, 2 jvps 4.0 / 6.1, the checkpointed vjp 5-6.4 for any number
        mode = "forward" if len(names) <= 2 else "reverse"
    if not (isinstance(iterations, int) and iterations >= 0):
        raise ConfigError(f"iterations={iterations!r} must be an int ≥ 0 (0: evaluate only)")
    if not learning_rate > 0:
        raise ConfigError(f"learning_rate={learning_rate} must be > 0")
    if not (isinstance(average_last, int) and 0 <= average_last <= max(iterations, 1)):
        raise ConfigError(
            f"average_last={average_last!r} must be an int from 0 to iterations = {iterations} "
            f"(e.g. average_last={max(1, iterations // 3)})"
        )
    if "alpha" in names and scene.viscosity.value != "artificial":
        raise ConfigError("fitting alpha needs scene.viscosity = Viscosity.ARTIFICIAL (--alpha)")
    if "mu" in names and scene.viscosity.value not in ("cleary", "morris"):
        raise ConfigError("fitting mu needs a physical viscous term (Viscosity.CLEARY)")
    reference.check_scene(scene)
    for n in names:
        if not float(getattr(params, n)) > 0:
            raise ConfigError(f"{n} = {float(getattr(params, n))} must start > 0 (log scale)")
    omega = float(params.omega)
    if not omega > 0:
        raise ConfigError("the fit needs a swaying tank with omega > 0")
    period = float(excitation_period(params))
    if t_end is None:
        t_end = (
            float(reference.t[-1])
            if reference.kind == "series"
            else (float(reference.t[-1]) + 1.0) * period
        )
    if reference.kind == "series" and float(reference.t[-1]) > t_end * (1 + 1e-9):
        raise ConfigError(
            f"{reference.path}: field 't' runs to {reference.t[-1]:g} s, beyond the run's "
            f"t_end = {t_end:g} s; raise t_end or trim the reference"
        )
    if reference.kind == "series" and not np.any(reference.t >= fit_from):
        raise ConfigError(f"fit_from = {fit_from} s is after the last reference time")
    if temperature is None:
        temperature = 0.02 * float(np.max(np.abs(reference.values))) or 1e-4
    n_steps, dt, record_every = plan_fit(scene, params, t_end, records_per_period, dt_factor)
    scene = with_rezoning(scene, rezone_interval, dt)
    depth = still_depth(scene)
    observe = ProbeDepths(tuple(float(x) for x in reference.probe_x))
    times = (np.arange(1, n_steps // record_every + 1) * record_every) * dt
    loss, misfit, loss_scale = _loss_fn(reference, times, depth, fit_from, period, temperature)
    if estimator == "auto":
        estimator = "exact" if n_steps <= EXACT_STEPS else "perturbation"
    if ensemble_loss not in ENSEMBLE_LOSSES or (ensemble_loss == "mean" and estimator == "exact"):
        raise ConfigError(
            f"ensemble_loss={ensemble_loss!r}: one of {ENSEMBLE_LOSSES}, and 'mean' with an "
            "ensemble (estimator='perturbation'; this run would use 'exact')"
        )
    p0 = np.array([float(getattr(params, n)) for n in names])
    theta = jnp.zeros(len(names))
    # Adam with a cosine-decayed step: full steps while far off, small ones to settle
    # (a constant step keeps oscillating about the minimum, the momentum overshooting).
    schedule = optax.cosine_decay_schedule(learning_rate, max(1, iterations), alpha=0.02)
    opt = optax.adam(schedule, b1=b1)
    key = _fit_key(scene, params, reference, names=list(names), p0=p0.tolist(),
                   iterations=iterations, learning_rate=learning_rate, b1=b1,
                   estimator=estimator, members=members, sigma=sigma, seed=seed, scale=scale,
                   window_periods=window_periods, tangent_filter=tangent_filter,
                   n_steps=n_steps, dt=float(dt), record_every=record_every, fit_from=fit_from,
                   temperature=float(temperature), mode=mode, tol=tol,
                   **({"ensemble_loss": ensemble_loss} if ensemble_loss != "members" else {})
                   )  # fmt: skip
    kept = _Kept(theta, opt.init(theta), history=[], iterates=[])  # iterates: θ after updates
    if resume:
        if checkpoint is None or not os.path.exists(checkpoint):
            raise ConfigError(f"resume: no fit checkpoint {checkpoint} (give checkpoint=PATH)")
        kept = _load_fit_checkpoint(checkpoint, key, kept.theta, kept.state)
    theta, state, history, iterates = kept.theta, kept.state, kept.history, kept.iterates
    start = len(history)
    stopped = bool(history) and bool(history[-1].get("stopped"))
    first = kept.first  # the start's series: kept by a resumed fit, else from its runs
    start_value = None  # the objective at the start, from its runs (not kept)
    common = dict(
        names=names,
        n_steps=n_steps,
        dt=dt,
        observe=observe,
        record_every=record_every,
        allow_unstable=allow_unstable,
    )
    if estimator == "exact":
        obj = Objective(scene, params, loss, remat=remat, **common)
        grad_fn = obj.value_and_grad if mode == "reverse" else obj.forward_grad
        member0 = lambda r: r
        if resume and first is None:  # the start's series, as the first iteration gave it
            first = obj.records(p0)["depth"] - depth
    else:
        window = max(1, round(window_periods * period / (record_every * dt))) * record_every
        runs = ensemble_runs(estimator, members, ensemble_loss, len(names))
        nb = None
        if kept.lists is not None:  # the list as the earlier part's runs left it
            x0 = perturbed_states(scene, params, members, scale, seed).x[0]
            nb = allocate(scene, x0, **kept.lists)
        obj = EnsembleObjective(
            scene, params, loss, members=members, estimator=estimator, sigma=sigma,
            window=window, filter=tangent_filter, scale=scale, seed=seed,
            mesh=ensemble_mesh(runs, mesh), ensemble_loss=ensemble_loss, progress=run_progress,
            misfit=lambda rec: misfit(rec["depth"] - depth), misfit_scale=loss_scale,
            neighbours=nb, **common,
        )  # fmt: skip
        grad_fn = obj.value_and_grad
        member0 = lambda r: jax.tree.map(lambda a: a[0], r)
        if first is None:  # the members at the start (a resumed fit has them kept)
            obj.values(p0)
            start_value = obj.last_value
            first = member0(obj.last_records)["depth"] - depth  # the first member's series
    for it in range(start, iterations):
        if stopped:
            break
        values = p0 * np.exp(np.asarray(theta, np.float64))
        ratio = obj.check_stable(values)
        if ratio > 1.0 and not allow_unstable:
            raise ConfigError(
                f"iteration {it}: {dict(zip(names, values))} makes the fixed dt {obj.dt:.3g} s "
                f"{ratio:.2f} × the stable step; lower dt_factor (now {dt_factor})"
            )
        before = obj.reruns
        try:
            val, g = grad_fn(values)
        except SimulationError as e:  # a run of this iteration's estimate blew up
            at = dict(zip(names, values.tolist()))
            raise SimulationError(
                f"iteration {it}: a run of the gradient at {at} blew up: {e}; lower the "
                "learning rate, start nearer or lower sigma"
                + (f" ({checkpoint} keeps the iterations before it)" if checkpoint else ""),
                e.result,
            ) from None
        reruns = obj.reruns - before  # calls re-run with an enlarged list (overflow)
        if not math.isfinite(val) or not all(math.isfinite(v) for v in g.values()):
            hint = (
                f"the exact gradient of a run of {n_steps} steps is chaotic: use the ensemble "
                "estimator (estimator='perturbation', CLI --estimator perturbation)"
                if estimator == "exact" and n_steps > EXACT_STEPS
                else "lower the learning rate or start nearer"
            )
            raise ConfigError(
                f"iteration {it}: non-finite loss or gradient at {dict(zip(names, values))}; "
                + hint
            )
        if first is None:
            first = member0(obj.last_records)["depth"] - depth
        # d loss / d theta = d loss / d p · p
        gth = jnp.asarray([g[n] * v for n, v in zip(names, values)])
        entry = {"iteration": it, "loss": val, **dict(zip(names, values.tolist()))}
        entry.update({f"grad_{n}": g[n] for n in names})
        if reruns:
            entry["reruns"] = reruns
            if estimator != "exact":  # the steps advanced again (the chunks that overflowed)
                entry["rerun_steps"] = obj.last_rerun_steps
        if estimator != "exact":
            entry["rebuilds"] = obj.last_rebuilds  # the gradient's runs' list rebuilds
            entry.update(_ensemble_spread(obj, names))
        history.append(entry)
        updates, state = opt.update(gth, state)
        theta = optax.apply_updates(theta, updates)
        iterates.append(np.asarray(theta, np.float64))
        stopped = tol > 0 and float(jnp.max(jnp.abs(updates))) < tol
        if stopped:
            entry["stopped"] = True  # by tol: a resumed fit ends here too
        if checkpoint is not None:
            lists = None if estimator == "exact" else list_sizes(obj.first_list())
            _save_fit_checkpoint(checkpoint, key, theta, state, history, iterates, first, lists)
        if log is not None:
            log(entry)
    last = p0 * np.exp(np.asarray(theta, np.float64))
    averaged = min(max(average_last, 1), len(iterates)) if iterates else 1
    values = p0 * np.exp(np.mean(iterates[-averaged:], axis=0)) if averaged > 1 else last
    if estimator == "exact":
        rec = obj.records(values)
        final_loss = float(loss(jax.tree.map(jnp.asarray, rec)))
        rms = float(np.sqrt(np.mean(np.asarray(misfit(jnp.asarray(rec["depth"] - depth))) ** 2)))
    else:  # with no iteration, the runs at the start are the final ones
        before = obj.reruns if history else 0
        final_loss = start_value if not history else obj.value(values)
        final_reruns = obj.reruns - before  # calls of the final runs re-run after an overflow
        etas = obj.last_records["depth"] - depth
        rms = float(np.sqrt(np.mean([np.mean(np.asarray(misfit(jnp.asarray(e))) ** 2)
                                     for e in etas])))  # fmt: skip
        rec = member0(obj.last_records)
    eta = rec["depth"] - depth
    if first is None:  # exact, no iteration: the start is the end
        first = eta
    entry = {"iteration": len(history), "loss": final_loss, **dict(zip(names, values.tolist()))}
    if averaged > 1:
        entry["averaged"] = averaged
    if estimator != "exact" and obj.last_rebuilds is not None:
        entry["rebuilds"] = obj.last_rebuilds  # of the runs that measured the final loss
        if final_reruns:
            entry["reruns"] = final_reruns
            entry["rerun_steps"] = obj.last_rerun_steps
    if log is not None:
        log(entry)
    history.append(entry)
    return FitResult(
        names=names,
        values=dict(zip(names, values.tolist())),
        initial=dict(zip(names, p0.tolist())),
        history=history,
        loss=final_loss,
        rms=rms,
        reference=reference,
        t=times,
        fitted=np.asarray(eta),
        first=np.asarray(first),
        period=period,
        fit_from=fit_from,
        wall_time=time.perf_counter() - t0,
        dt=float(dt),
        n_steps=n_steps,
        estimator=estimator,
        members=1 if estimator == "exact" else members,
        averaged=averaged,
        last=dict(zip(names, last.tolist())),
        warnings=undetermined(history, names) + forgotten_starts(history, names),
    )


def write_fit(path, fit: FitResult, scene: Scene, params: Params) -> None:
    """The fit as HDF5 (atomic): fitted values, history, fitted/first/reference series."""
    fitted = params.replace(**fit.values)
    with atomic_h5(path) as f:
        f.attrs["kind"] = "calibration"
        f.attrs["scene"] = json.dumps(scene_to_dict(scene))
        meta = {
            "names": list(fit.names),
            "values": fit.values,
            "initial": fit.initial,
            "loss": fit.loss,
            "rms": fit.rms,
            "reference": fit.reference.path,
            "reference_kind": fit.reference.kind,
            "fit_from": fit.fit_from,
            "period": fit.period,
            "dt": fit.dt,
            "n_steps": fit.n_steps,
            "estimator": fit.estimator,
            "members": fit.members,
            "averaged": fit.averaged,
            "last": fit.last,
            "wall_time_s": fit.wall_time,
        }
        f.attrs["meta"] = json.dumps(meta)
        _write_params(f, fitted)
        h = f.create_group("history")
        for k in fit.history[0]:
            h.create_dataset(k, data=np.asarray([e.get(k, np.nan) for e in fit.history]))
        r = f.create_group("records")
        r.create_dataset("t", data=fit.t)
        r.create_dataset("elevation", data=fit.fitted)
        r.create_dataset("elevation_initial", data=fit.first)
        r.create_dataset("probe_x", data=fit.reference.probe_x)
        g = f.create_group("reference")
        g.create_dataset("t", data=fit.reference.t)
        g.create_dataset("values", data=fit.reference.values)


def plot_fit(path, fit: FitResult) -> None:
    """Figure: loss history (log scale) and fitted, starting and reference series
    (:func:`sphjax.figures.fit_figure` of the fit's data)."""
    ref = fit.reference
    fit_figure(
        path,
        history=fit.history,
        values=fit.values,
        reference_kind=ref.kind,
        reference_t=ref.t,
        reference_values=ref.values,
        probe_x=ref.probe_x,
        t=fit.t,
        first=fit.first,
        fitted=fit.fitted,
        period=fit.period,
        fit_from=fit.fit_from,
    )
