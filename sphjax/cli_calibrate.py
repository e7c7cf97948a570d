"""``sphjax calibrate``: fit α (or μ, ω, A, c_s) of the tank case to reference wave heights.

    sphjax calibrate --reference ref.csv --alpha 0.1 --fit alpha --iterations 30
    sphjax calibrate --reference a.csv@1.0 --reference b.csv@1.1@2 --fit mu

Several references are fitted jointly (one loss, Σ w_r L_r, their runs one batch): each
``--reference PATH@RATIO[@WEIGHT]`` is a record at ω/ω1 = RATIO of the case's tank, weighted
by WEIGHT (default 1); a case file lists them as ``reference = ["a.csv@1.0", "b.csv@1.1"]``.

The case options are those of ``sphjax run`` but ``--probes`` (the probes are the
reference's) and ``--periods`` (the run lasts as long as the reference, or ``--t-end``),
which are refused. Writes the fit (HDF5, atomic) and a figure (loss history, fitted against
reference series); ``--json`` prints a machine-readable summary on stdout, the iteration
lines staying on stderr unless ``--quiet``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time

import jax

from .calibration import (
    JointReference,
    calibrate,
    dropped_note,
    gradient_note,
    load_reference,
    plot_fit,
    rerun_note,
    write_fit,
)
from .config import ConfigError
from .devices import cpu_devices, device_mesh, split_cpu
from .ensemble import MAX_BLOWN_SHARE, ensemble_mesh, ensemble_runs
from .fit import ESTIMATORS, MODES, FitOptionError, FitOptions
from .fit_io import part_summary
from .joint import ReferenceRefused
from .progress import Progress, format_seconds
from .sloshing import CaseOptions, add_case_arguments, build_case, refuse
from .tank import excitation_period
from .theory import omega1

__all__ = ["register", "cmd_calibrate", "CalibrateOptions"]


def register(subparsers) -> None:
    c = subparsers.add_parser(
        "calibrate", help="fit α, μ, ω, A or c_s to reference wave heights (Adam, gradients)"
    )
    add_case_arguments(c, output="sphjax-out/fit.h5")
    c.add_argument(
        "--reference",
        required=True,
        action="append",
        metavar="PATH[@RATIO[@WEIGHT]]",
        help="CSV (t or period column, then one column per probe) or HDF5 (t, elevation, "
        "probe_x; the layout sphjax run writes) reference wave heights. Repeat it (or give "
        "a comma-separated list) to fit several records jointly, each PATH@RATIO at its own "
        "ω/ω1 = RATIO (the case's --omega-ratio without it) and weight WEIGHT (default 1), "
        "e.g. --reference a.csv@1.0 --reference b.csv@1.1@2",
    )
    c.add_argument(
        "--reference-probes",
        default="",
        help="map CSV columns to probe positions [m], e.g. 'H=0.05,B=1.68'",
    )
    _add_fit_arguments(c)
    _add_estimator_arguments(c)
    c.set_defaults(dt_factor=0.9)  # --dt-factor comes with the case options
    # Not used by a fit (the probes are the reference's, the duration the reference's or
    # --t-end): None unless given, and refused when given.
    c.set_defaults(probes=None, periods=None)
    c.set_defaults(func=cmd_calibrate)


def _add_fit_arguments(c) -> None:
    """The fit's options: what is fitted, by how many Adam iterations, on which records."""
    c.add_argument("--fit", default="alpha", help="parameters to fit, comma-separated")
    c.add_argument("--omega", type=float, default=None, help="sway ω [rad/s] (over --omega-ratio)")
    c.add_argument("--mu", type=float, default=None, help="starting μ [Pa s] (over the liquid's)")
    c.add_argument("--iterations", type=int, default=30, help="Adam iterations")
    c.add_argument("--learning-rate", type=float, default=0.2, help="Adam step in log-parameter")
    c.add_argument("--t-end", type=float, default=None, help="run duration [s] (default: ref)")
    c.add_argument("--fit-from", type=float, default=0.0, help="ignore reference times before")
    c.add_argument("--records-per-period", type=int, default=100)
    c.add_argument(
        "--mode",
        choices=MODES,
        default="auto",
        help="gradient mode (auto: forward for up to 2 parameters)",
    )
    c.add_argument(
        "--remat",
        default="auto",
        help="checkpoint policy of reverse mode: none, steps, nested, levels (int) or auto "
        "(default: steps when every step's carry fits in 1 GiB, else nested)",
    )
    c.add_argument(
        "--statistic",
        choices=["series", "maxima"],
        default="series",
        help="fit a series reference as it is, or its per-period maxima (the paper's "
        "statistic; a maxima reference is fitted as maxima either way)",
    )


def _add_estimator_arguments(c) -> None:
    """The gradient estimator's options, the tail averaging and the checkpoint."""
    c.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="auto",
        help="gradient of one run (exact; for runs up to a few thousand steps) or of the loss "
        "averaged over perturbed starts (perturbation: for whole records; tangent: windowed "
        "tangents, biased); auto: exact up to 3000 steps, else perturbation",
    )
    c.add_argument(
        "--ensemble-loss",
        choices=["members", "mean"],
        default="members",
        help="perturbation estimator: fit the mean of the members' losses (members; it "
        "includes their spread, which favours a viscosity that damps the chaos) or the loss of "
        "the members' mean maxima or series (mean: that spread term M times smaller; 2 runs "
        "per member and fitted parameter)",
    )
    c.add_argument(
        "--average-last",
        type=int,
        default=0,
        metavar="K",
        help="fit the geometric mean of the last K iterates (tail averaging: steadier under "
        "the ensemble's noisy gradient; 0: the last iterate)",
    )
    c.add_argument(
        "--checkpoint",
        default=None,
        help="fit checkpoint, written after every iteration (default: OUTPUT with "
        "-checkpoint.json; removed once the fit is written)",
    )
    c.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted fit from its checkpoint (same options)",
    )
    c.add_argument("--members", type=int, default=4, help="ensemble members (perturbed starts)")
    c.add_argument(
        "--sigma",
        type=float,
        default=0.1,
        help="perturbation estimator: the runs' step in log-parameter, θ·exp(±σ)",
    )
    c.add_argument(
        "--window-periods",
        type=float,
        default=0.05,
        help="tangent estimator: window [excitation periods] after which the tangent is reset",
    )
    c.add_argument("--seed", type=int, default=0, help="ensemble: the starts' seed")
    c.add_argument(
        "--max-blown-share",
        type=float,
        default=MAX_BLOWN_SHARE,
        metavar="S",
        help="ensemble: the share of an iteration's pairs that may blow up and be left out "
        "of its estimate (more, or fewer than 2 pairs left, ends the fit; 0: any blow-up "
        f"does; default {MAX_BLOWN_SHARE})",
    )
    c.add_argument(
        "--devices",
        type=int,
        default=None,
        metavar="N",
        help="ensemble: share its runs over N devices (default: on a CPU host one device per "
        "core, at most one per run; elsewhere all visible devices that divide the runs)",
    )


def _probe_map(text: str) -> dict:
    out = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, sep, x = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(x)
        except ValueError:
            raise ConfigError(
                f"--reference-probes {text!r}: give NAME=X pairs, e.g. 'H=0.05'"
            ) from None
    return out


@dataclasses.dataclass(frozen=True)
class ReferenceOption:
    """One ``--reference PATH[@RATIO[@WEIGHT]]``: the option's ``text``, the file, its
    ω/ω1 (None: the case's) and its weight."""

    text: str
    path: str
    omega_ratio: float | None = None
    weight: float = 1.0


def _reference_option(item: str) -> ReferenceOption:
    """A ``--reference`` item, refused naming it and the forms it takes."""
    if os.path.isfile(item) or "@" not in item:
        return ReferenceOption(item, item)
    path, *numbers = item.split("@")
    fix = "give PATH, PATH@RATIO or PATH@RATIO@WEIGHT (e.g. --reference a.csv@1.0@2)"
    if len(numbers) > 2 or not path:
        raise ConfigError(f"--reference {item}: {fix}")
    values = []
    for what, text in zip(("ω/ω1", "weight"), numbers):
        try:
            v = float(text)
        except ValueError:
            raise ConfigError(f"--reference {item}: {what} {text!r} is not a number; "
                              + fix) from None  # fmt: skip
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--reference {item}: {what} {text} must be finite and > 0; {fix}")
        values.append(v)
    return ReferenceOption(item, path, *values)


def _reference_options(given) -> tuple[ReferenceOption, ...]:
    """The ``--reference`` options (each repeatable, or a comma-separated list)."""
    items = [s.strip() for v in ([given] if isinstance(given, str) else given)
             for s in (v.split(",") if not os.path.isfile(v) else [v]) if s.strip()]  # fmt: skip
    if not items:
        raise ConfigError("--reference: give a reference file (e.g. --reference ref.csv)")
    return tuple(_reference_option(item) for item in items)


@dataclasses.dataclass(frozen=True)
class CalibrateOptions:
    """The options of ``sphjax calibrate``: the case's (``case.omega``/``case.mu`` the
    starting ω and μ where given), the reference (the first of ``references``, the
    ``--reference`` options) and the fit's settings (``fit``, checked by the library and
    refused in the command's words), and the command's own: the devices, the checkpoint and
    whether to resume from it."""

    case: CaseOptions
    reference: str
    reference_probes: dict
    statistic: str
    fit: FitOptions
    devices: int | None = None
    checkpoint: str | None = None
    resume: bool = False
    references: tuple[ReferenceOption, ...] = ()

    @property
    def joint(self) -> bool:
        """Is the fit a joint one (several references, or one at a frequency of its own)?"""
        refs = self.references
        return len(refs) > 1 or any(r.omega_ratio is not None or r.weight != 1 for r in refs)

    @property
    def runs(self) -> int:
        """Systems one gradient estimate advances: 2 per member (perturbation, and auto, which
        is perturbation over a whole record; 2 per member and parameter with --ensemble-loss
        mean), 1 per member (tangent) or 1 (exact); a joint fit's, for each reference."""
        f = self.fit
        return _runs(f.estimator, f.members, f.ensemble_loss, len(f.names)) * max(
            1, len(self.references))  # fmt: skip

    @classmethod
    def from_args(cls, a) -> CalibrateOptions:
        _refuse_case_options(a)
        # The command writes a fit: at least one iteration (the library's iterations=0
        # evaluates the start alone).
        if not a.iterations >= 1:
            raise ConfigError(f"--iterations {a.iterations} must be ≥ 1 (e.g. --iterations 30)")
        if a.devices is not None and a.devices < 1:
            raise ConfigError(f"--devices {a.devices} must be ≥ 1 (e.g. --devices 1)")
        case = CaseOptions.from_args(a)
        refs = _reference_options(a.reference)
        if a.omega is not None and any(r.omega_ratio is not None for r in refs):
            at = next(r.text for r in refs if r.omega_ratio is not None)
            raise ConfigError(f"--omega {a.omega} with --reference {at}: give the frequency "
                              "once (drop --omega, or the reference's @RATIO)")  # fmt: skip
        o = cls(case, refs[0].path, _probe_map(a.reference_probes), a.statistic,
                _fit_options(a, case), a.devices, references=refs)  # fmt: skip
        if a.devices is not None and o.runs % a.devices:
            fits = [d for d in range(1, o.runs + 1) if o.runs % d == 0 and d <= 2 * a.devices]
            raise ConfigError(
                f"--devices {a.devices} does not divide the ensemble's {o.runs} runs: use "
                + " or ".join(f"--devices {d}" for d in fits[-2:])
            )
        ck = case.checkpoint(a.checkpoint, a.resume, "json", "fit checkpoint")
        return dataclasses.replace(o, checkpoint=ck, resume=a.resume)


def _refuse_case_options(a) -> None:
    """Refuse the case options a fit does not take, and starting values that cannot be."""
    if a.probes is not None:
        raise ConfigError(
            f"--probes {a.probes}: sphjax calibrate takes its probes from the reference's "
            "columns; drop --probes (map CSV columns with --reference-probes NAME=X)"
        )
    if a.periods is not None:
        raise ConfigError(
            f"--periods {a.periods}: sphjax calibrate runs as long as the reference; "
            "drop --periods (give the duration as --t-end SECONDS)"
        )
    if a.omega is not None and not (math.isfinite(a.omega) and a.omega > 0):
        raise ConfigError(f"--omega {a.omega} must be finite and > 0 [rad/s] (e.g. --omega 2)")
    if a.mu is not None and not (math.isfinite(a.mu) and a.mu > 0):
        raise ConfigError(f"--mu {a.mu} must be finite and > 0 [Pa s] (e.g. --mu 0.934)")


def _option(field: str, value) -> str:
    """A fit setting as the command names it: ``--option value``."""
    if field == "names":
        return "--fit " + (",".join(value) or "''")
    return f"--{field.replace('_', '-')} {value}"


def _fit_options(a, case: CaseOptions) -> FitOptions:
    """The fit's settings of the options (:class:`sphjax.fit.FitOptions`), a refusal
    worded with the command's options."""
    try:
        return FitOptions(
            names=tuple(s.strip() for s in a.fit.split(",") if s.strip()),
            iterations=a.iterations, learning_rate=a.learning_rate, t_end=a.t_end,
            fit_from=a.fit_from, records_per_period=a.records_per_period,
            remat=int(a.remat) if a.remat.isdigit() else a.remat, dt_factor=case.dt_factor,
            mode=a.mode, allow_unstable=case.allow_unstable, estimator=a.estimator,
            members=a.members, sigma=a.sigma, window_periods=a.window_periods, seed=a.seed,
            average_last=a.average_last, ensemble_loss=a.ensemble_loss,
            max_blown_share=a.max_blown_share,
        )  # fmt: skip
    except FitOptionError as e:
        raise ConfigError(e.spelled(_option)) from None


def iteration_log(names, iterations: int, enabled: bool, stream=None, labels=None):
    """``log(entry)`` for :func:`sphjax.calibration.calibrate`: one line per iteration on
    ``stream`` (default stderr; kept in logs) with its loss, values, rate and ETA, unless
    not ``enabled``; with a joint fit's reference ``labels``, a line for each reference
    after it (:func:`reference_line`)."""
    bar = Progress("calibrate", unit="iterations", enabled=False)  # its rate, on our lines

    def log(entry):
        done = entry["iteration"] + 1
        bar(done, iterations)
        if enabled and done <= iterations:
            vals = " ".join(f"{n}={entry[n]:.6g}" for n in names)
            rate = bar.rate(done)
            eta = format_seconds((iterations - done) / rate) if rate else "?"
            took = format_seconds(time.perf_counter() - bar.t0)
            print(
                f"  iter {entry['iteration']:3d}  loss {entry['loss']:.6g}  {vals}"
                f"{gradient_note(entry, names)}  ({took}, ETA {eta}{rerun_note(entry)}"
                f"{dropped_note(entry)})",
                file=stream or sys.stderr,
                flush=True,
            )
            for r, label in enumerate(labels or ()):
                print(reference_line(entry, r, label), file=stream or sys.stderr, flush=True)

    return log


def reference_line(entry: dict, r: int, label: str) -> str:
    """A joint fit's reference r on its iteration's lines: its loss, its misfit's rms and
    its share of the step (where the entry has a gradient)."""
    share = entry.get(f"ref{r}_share")
    part = "" if share is None else f", {100 * share:.0f} % of the step"
    return (f"      {label}: loss {entry[f'ref{r}_loss']:.6g}, rms "
            f"{entry[f'ref{r}_rms_m'] * 1e3:.3g} mm{part}")  # fmt: skip


def runs_progress(enabled: bool | None, stream=None):
    """``run_progress(done, total)`` for :func:`sphjax.calibration.calibrate`: a bar of the
    steps of each call's ensemble runs (an iteration's gradient, the start's and the final
    runs), drawn on a terminal unless ``enabled`` is False; a call's first chunk starts a new
    bar, with its own rate and ETA."""
    state = {"bar": None, "done": None}

    def progress(done, total):
        if state["bar"] is None or done <= state["done"]:  # a new call's runs
            state["bar"] = Progress("runs", unit="steps", stream=stream, enabled=enabled)
        state["done"] = done
        state["bar"](done, total)

    return progress


def _runs(estimator: str, members: int, ensemble_loss: str = "members", names: int = 1) -> int:
    """The runs of an estimate: 1 for "exact", else the ensemble's ("auto" over a whole
    record is "perturbation")."""
    if estimator == "exact":
        return 1
    est = "perturbation" if estimator == "auto" else estimator
    return ensemble_runs(est, members, ensemble_loss, names)


def _mesh(runs: int, devices: int | None):
    """The ensemble's mesh: all visible devices that divide the runs, or the first
    ``devices`` of them (refused when fewer are visible)."""
    if devices is None:
        return "auto"
    visible = jax.devices()
    if devices > len(visible):
        raise ConfigError(f"--devices {devices}: only {len(visible)} visible")
    if devices == 1:
        return None
    return device_mesh(visible[:devices])


def cmd_calibrate(a) -> int:
    o = CalibrateOptions.from_args(a)
    c = o.case
    if c.probe_smoothing is not None:  # the fit's probes are its reference's, at ℓ = h
        raise ConfigError("--probe-smoothing applies to run and sweep; a fit reads its "
                          "probes as the reference was compared, with ℓ = h")  # fmt: skip
    split_cpu(cpu_devices(o.runs, o.devices))  # before JAX starts (the case's arrays)
    tc = build_case(c)
    scene, params = tc.scene, tc.params
    if c.omega is not None:
        params = params.replace(omega=c.omega)
    if c.mu is not None:
        params = params.replace(mu=c.mu)
    if c.omega is not None or c.mu is not None:
        refuse(scene, params, c)  # the starting ω and μ too
    ref = _fit_references(o, scene, params)
    mesh = ensemble_mesh(o.runs, _mesh(o.runs, o.devices))
    settings = dataclasses.asdict(dataclasses.replace(o.fit, rezone_interval=tc.rezone_interval))
    labels = [r.text for r in o.references] if o.joint else None
    try:
        fit = calibrate(
            scene, params, ref, **settings, mesh=mesh, checkpoint=o.checkpoint, resume=o.resume,
            log=iteration_log(o.fit.names, o.fit.iterations, enabled=c.progress is not False,
                              labels=labels),
            run_progress=runs_progress(enabled=c.progress),
        )  # fmt: skip
    except FitOptionError as e:  # a setting the case refuses (the plan's)
        raise ConfigError(e.spelled(_option)) from None
    except ReferenceRefused as e:  # a joint fit's reference, in the command's words
        raise ConfigError(e.spelled(lambda i: f"--reference {o.references[i].text}")) from None
    ref = fit.reference
    for w in fit.warnings:  # on stderr, with --json too
        print(f"warning: {w}", file=sys.stderr)
    write_fit(c.output, fit, scene, params, case=getattr(a, "case_record", None))
    if os.path.exists(o.checkpoint):  # the fit is written: nothing left to resume
        os.remove(o.checkpoint)
    figure = None
    if not c.no_figures:
        figure = os.path.splitext(c.output)[0] + ".png"
        plot_fit(figure, fit)
    summary = _summary(o, fit, ref, scene, mesh, figure)
    if c.json:
        print(json.dumps(summary, indent=2))
    else:
        vals = ", ".join(f"{n} = {v:.6g}" for n, v in fit.values.items())
        if fit.averaged > 1:
            vals += f" (mean of the last {fit.averaged} iterates)"
        print(
            f"fitted {vals} (loss {summary['loss_initial']:.4g} → {fit.loss:.4g}, rms "
            f"{fit.rms * 1e3:.3g} mm) in {fit.wall_time:.0f} s → {c.output}"
        )
        for p in fit.parts:  # a joint fit's references
            print(f"  {p.label}: loss {p.loss_initial:.4g} → {p.loss:.4g}, rms "
                  f"{p.rms_initial * 1e3:.3g} → {p.rms * 1e3:.3g} mm")  # fmt: skip
    return 0 if math.isfinite(fit.loss) else 1


def _fit_references(o: CalibrateOptions, scene, params):
    """What the command fits: its one reference, read and checked against the case's tank,
    or a joint fit's references, each at its own ω/ω1 (``omega1`` of the case's length and
    depth, as --omega-ratio reads it; the case's ω without one) and weight."""
    c = o.case
    if not o.joint:
        ref = load_reference(o.reference, probes=o.reference_probes, scene=scene)
        if o.statistic == "maxima":
            ref = ref.maxima(float(excitation_period(params)))
        return ref
    out = []
    for r in o.references:
        omega = float(params.omega) if r.omega_ratio is None else r.omega_ratio * omega1(
            c.length, c.depth)  # fmt: skip
        ref = load_reference(r.path, probes=o.reference_probes)  # its tank: the plan's check
        if o.statistic == "maxima":
            ref = ref.maxima(2 * math.pi / omega)
        out.append(JointReference(ref, r.weight, omega=omega, label=r.text))
    return out


def _summary(o: CalibrateOptions, fit, ref, scene, mesh, figure) -> dict:
    """The ``--json`` summary of a finished fit."""
    return {
        "fitted": fit.values,
        "initial": fit.initial,
        "loss_initial": fit.history[0]["loss"],
        "loss": fit.loss,
        "rms_m": fit.rms,
        "iterations": len(fit.history) - 1,
        "warnings": list(fit.warnings),
        "averaged_over": fit.averaged,
        "last_iterate": fit.last,
        "estimator": fit.estimator,
        "ensemble_loss": o.fit.ensemble_loss,
        "members": fit.members,
        "devices": 1 if mesh is None or fit.estimator == "exact" else mesh.size,
        "reference": ref.path,
        "reference_kind": ref.kind,
        "probes": ref.probe_x.tolist(),
        "start": scene.start.value,
        "particles": scene.n_particles,
        "steps": fit.n_steps,
        "dt": fit.dt,
        "wall_time_s": fit.wall_time,
        "output": o.case.output,
        "figure": figure,
    } | ({"references": [part_summary(p) for p in fit.parts]} if fit.parts else {})
