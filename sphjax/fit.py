"""The fit: a frozen plan of validated settings and one small Adam loop over an objective.

:class:`FitOptions` holds a fit's settings, each refused on construction (a
:class:`FitOptionError` naming the field, the value and a fix, which the command line words
in its own option names); :meth:`FitPlan.make` checks them against the case and the
reference and fixes what they imply (the estimator, the step, the record times). :func:`fit`
runs Adam (optax) on θ = log(p / p0) for each fitted parameter p (all fittable parameters are
positive; the log makes a step a relative change and puts every parameter on the same
scale), with the loss normalised by the reference's mean square, so that one learning rate
suits every case. Its objective is one of the :class:`sphjax.objective.FitObjective`
protocol: the exact gradient of one run (:class:`sphjax.grad.Objective`) or an ensemble's
estimate (:class:`sphjax.ensemble.EnsembleObjective`); each evaluation returns what the
loop keeps. The checkpoint and the output are :mod:`sphjax.fit_io`'s.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np
import optax

from .config import ConfigError, Params, Scene
from .ensemble import (
    AGREEING,
    ENSEMBLE_LOSSES,
    FILTERS,
    MAX_BLOWN_SHARE,
    EnsembleObjective,
    ensemble_mesh,
    ensemble_runs,
    perturbed_states,
)
from .fit_io import Kept, fit_key, load_checkpoint, save_checkpoint
from .grad import Objective, auto_mode, period_soft_maxima
from .neighbours import allocate
from .objective import Evaluation, FitObjective
from .reference import Reference
from .retry import SimulationError
from .rezone import with_rezoning
from .tank import ProbeDepths, excitation_period, period_windows, plan_fit, still_depth

__all__ = [
    "FITTABLE",
    "EXACT_STEPS",
    "ESTIMATORS",
    "MODES",
    "FitOptionError",
    "FitOptions",
    "FitPlan",
    "FitResult",
    "loss_function",
    "fit",
    "undetermined",
    "forgotten_starts",
]

FITTABLE = ("alpha", "mu", "omega", "amplitude", "c_s")
# estimator="auto" differentiates one run exactly up to this many steps (the exact gradient
# matches central differences over 10³ steps and is chaotic beyond ~10⁴, sphjax.grad) and
# fits the ensemble-averaged loss with filtered tangents beyond (sphjax.ensemble).
EXACT_STEPS = 3000
ESTIMATORS = ("auto", "exact", "perturbation", "tangent")
MODES = ("auto", "reverse", "forward")


# ---- the settings ----------------------------------------------------------------------------


def keyword(field: str, value) -> str:
    """An option as a call of the library names it: ``field=value``."""
    return f"{field}={value!r}"


class FitOptionError(ConfigError):
    """A fit option refused: ``field`` (the :class:`FitOptions` field), ``value``, and the
    message as ``text``, a format string whose ``{0}``, ``{1}``, ... are ``options``
    (``(field, value)`` pairs, the refused one first, then the others it names: a bound, a
    fix) as :meth:`spelled` names them, so that a caller can word them its own way (the
    command line's ``--option value``)."""

    def __init__(self, text: str, field: str, value, *others: tuple[str, object]):
        self.text, self.field, self.value = text, field, value
        self.options = ((field, value), *others)
        super().__init__(self.spelled(keyword))

    def spelled(self, spell: Callable[[str, object], str]) -> str:
        """The message with each option named by ``spell(field, value)``."""
        return self.text.format(*(spell(f, v) for f, v in self.options))


def _whole(field, value, low: int, example, *high: tuple[str, int]) -> None:
    """Refuse ``value`` unless an int ≥ ``low`` (and ≤ the option ``high``, a pair)."""
    is_int = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if is_int and value >= low and (not high or value <= max(high[0][1], 1)):
        return
    kind = "" if is_int else "an int "
    if high:
        text = f"{{0}} must be {kind}from {low} to {{1}} (e.g. {{2}})"
        raise FitOptionError(text, field, value, high[0], (field, example))
    raise FitOptionError(
        f"{{0}} must be {kind}≥ {low} (e.g. {{1}})", field, value, (field, example)
    )


def _real(field, value, need: str, ok: Callable[[float], bool], example) -> None:
    """Refuse ``value`` unless a finite number for which ``ok`` holds (``need`` says what)."""
    try:
        good = math.isfinite(float(value)) and ok(float(value))
    except (TypeError, ValueError):
        good = False
    if not good:
        raise FitOptionError(f"{{0}} must be {need} (e.g. {{1}})", field, value, (field, example))


def _one_of(field, value, choices: Sequence[str]) -> None:
    if value not in choices:
        text = f"{{0}} must be one of {', '.join(map(repr, choices))} (e.g. {{1}})"
        raise FitOptionError(text, field, value, (field, choices[0]))


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """The settings of a fit, as :func:`sphjax.calibration.calibrate` documents them, each
    refused on construction (:class:`FitOptionError`) unless valid; ``names`` becomes a
    tuple. What they imply for a case is :meth:`FitPlan.make`'s."""

    names: tuple[str, ...] = ("alpha",)
    iterations: int = 30
    learning_rate: float = 0.2
    b1: float = 0.5
    t_end: float | None = None
    fit_from: float = 0.0
    records_per_period: int = 100
    temperature: float | None = None
    remat: str | int = "auto"
    dt_factor: float = 0.9
    mode: str = "auto"
    tol: float = 0.0
    allow_unstable: bool = False
    rezone_interval: float | None = None
    estimator: str = "auto"
    members: int = 4
    sigma: float = 0.1
    window_periods: float = 0.05
    tangent_filter: str = "reset"
    scale: float = 1e-3
    seed: int = 0
    average_last: int = 0
    ensemble_loss: str = "members"
    max_blown_share: float = MAX_BLOWN_SHARE

    def __post_init__(self):
        object.__setattr__(self, "names", tuple(self.names))
        if not self.names:
            raise FitOptionError("{0}: name a parameter to fit (e.g. {1})", "names", (),
                                 ("names", ("alpha",)))  # fmt: skip
        for n in self.names:
            if n not in FITTABLE:
                text = f"{{0}}: cannot fit {n!r}; choose from {', '.join(FITTABLE)}"
                raise FitOptionError(text, "names", self.names)
        if len(set(self.names)) != len(self.names):
            raise FitOptionError("{0} lists a parameter twice", "names", self.names)
        choices = dict(estimator=ESTIMATORS, mode=MODES, ensemble_loss=ENSEMBLE_LOSSES,
                       tangent_filter=FILTERS)  # fmt: skip
        for field, among in choices.items():
            _one_of(field, getattr(self, field), among)
        if self.ensemble_loss == "mean" and self.estimator not in ("perturbation", "auto"):
            raise FitOptionError("{0} needs the perturbation estimator, not {1}: give {2}",
                                 "ensemble_loss", "mean", ("estimator", self.estimator),
                                 ("estimator", "perturbation"))  # fmt: skip
        self._check_numbers()

    def _check_numbers(self) -> None:
        _whole("iterations", self.iterations, 0, 30)
        _whole("average_last", self.average_last, 0, max(1, self.iterations // 3),
               ("iterations", self.iterations))  # fmt: skip
        _whole("records_per_period", self.records_per_period, 1, 100)
        _whole("members", self.members, 1, 4)
        _real("learning_rate", self.learning_rate, "finite and > 0", lambda v: v > 0, 0.2)
        if self.t_end is not None:
            _real("t_end", self.t_end, "finite and > 0 [s]", lambda v: v > 0, 2)
        _real("fit_from", self.fit_from, "finite and ≥ 0 [s]", lambda v: v >= 0, 0)
        _real("window_periods", self.window_periods, "finite and > 0", lambda v: v > 0, 0.05)
        _real("sigma", self.sigma, "in (0, 1] (a log-parameter step)", lambda v: 0 < v <= 1, 0.1)
        if isinstance(self.max_blown_share, bool):  # (a bool is a number to float())
            raise FitOptionError(
                "{0} must be a number in [0, 1) (e.g. {1})",
                "max_blown_share",
                self.max_blown_share,
                ("max_blown_share", MAX_BLOWN_SHARE),
            )
        _real("max_blown_share", self.max_blown_share, "in [0, 1) (the share of an "
              "iteration's pairs that may blow up and be left out; 0: any blow-up ends the fit)",
              lambda v: 0 <= v < 1, MAX_BLOWN_SHARE)  # fmt: skip


# ---- the plan --------------------------------------------------------------------------------


def _check_case(scene: Scene, params: Params, reference: Reference, names) -> None:
    """Refuse what the fitted parameters, their starts and the reference cannot fit."""
    if "alpha" in names and scene.viscosity.value != "artificial":
        raise ConfigError("fitting alpha needs scene.viscosity = Viscosity.ARTIFICIAL (--alpha)")
    if "mu" in names and scene.viscosity.value not in ("cleary", "morris"):
        raise ConfigError("fitting mu needs a physical viscous term (Viscosity.CLEARY)")
    reference.check_scene(scene)
    for n in names:
        if not float(getattr(params, n)) > 0:
            raise ConfigError(f"{n} = {float(getattr(params, n))} must start > 0 (log scale)")
    if not float(params.omega) > 0:
        raise ConfigError("the fit needs a swaying tank with omega > 0")


def _duration(reference: Reference, options: FitOptions, period: float) -> float:
    """The run's duration [s]: ``t_end``, or the reference's last time or last period,
    refused when the reference is empty, or its series outlasts it or ends before
    ``fit_from``."""
    if len(reference.t) == 0:
        raise ConfigError(f"{reference.path}: the reference holds no rows; give one with data")
    t_last = float(reference.t[-1])
    t_end = options.t_end
    if t_end is None:
        t_end = t_last if reference.kind == "series" else (t_last + 1.0) * period
    if reference.kind == "series" and t_last > t_end * (1 + 1e-9):
        raise ConfigError(
            f"{reference.path}: field 't' runs to {t_last:g} s, beyond the run's t_end = "
            f"{t_end:g} s; raise t_end or trim the reference"
        )
    if reference.kind == "series" and not np.any(reference.t >= options.fit_from):
        raise ConfigError(f"fit_from = {options.fit_from} s is after the last reference time")
    return t_end


@dataclasses.dataclass(frozen=True)
class FitPlan:
    """What a fit of ``options`` does to the case: its ``scene`` (rezoned as the options ask)
    and starting ``params``, the ``reference``; the ``estimator`` and gradient ``mode`` that
    "auto" chose; ``period`` 2π/ω [s], the run's ``t_end`` [s], the soft maxima's
    ``temperature`` [m]; ``n_steps`` of the fixed ``dt`` [s], recorded every
    ``record_every``."""

    options: FitOptions
    scene: Scene
    params: Params
    reference: Reference
    estimator: str
    mode: str
    period: float
    t_end: float
    temperature: float
    n_steps: int
    dt: float
    record_every: int

    @classmethod
    def make(cls, scene: Scene, params: Params, reference: Reference, options: FitOptions,
             record_every: int | None = None):  # fmt: skip
        """The plan of ``options`` for the case, refused (:class:`ConfigError`) before any
        compute where the case or the reference cannot be fitted so; ``record_every``: the
        records' interval in steps (default: from ``records_per_period``)."""
        names = options.names
        _check_case(scene, params, reference, names)
        period = float(excitation_period(params))
        t_end = _duration(reference, options, period)
        temperature = options.temperature
        if temperature is None:
            temperature = 0.02 * float(np.max(np.abs(reference.values))) or 1e-4
        n_steps, dt, record_every = plan_fit(
            scene, params, t_end, options.records_per_period, options.dt_factor, record_every
        )
        estimator = options.estimator
        if estimator == "auto":
            estimator = "exact" if n_steps <= EXACT_STEPS else "perturbation"
        if options.ensemble_loss == "mean" and estimator == "exact":
            raise FitOptionError(
                "{0} needs an ensemble, not {1} (what {2} takes for a run of "
                f"{n_steps} ≤ {EXACT_STEPS} steps): give {{3}}",
                "ensemble_loss", "mean", ("estimator", "exact"), ("estimator", "auto"),
                ("estimator", "perturbation"),
            )  # fmt: skip
        mode = options.mode
        if mode == "auto":
            mode = auto_mode(len(names))
        scene = with_rezoning(scene, options.rezone_interval, dt)
        return cls(options, scene, params, reference, estimator, mode, period, float(t_end),
                   float(temperature), n_steps, float(dt), record_every)  # fmt: skip

    @property
    def names(self) -> tuple[str, ...]:
        return self.options.names

    @property
    def p0(self) -> np.ndarray:
        """The starting values of ``names``."""
        return np.array([float(getattr(self.params, n)) for n in self.names])

    @property
    def times(self) -> np.ndarray:
        """The record times [s]."""
        k = self.record_every
        return (np.arange(1, self.n_steps // k + 1) * k) * self.dt

    @property
    def depth(self) -> float:
        """The still depth [m] the elevation is measured from."""
        return still_depth(self.scene)

    @property
    def chaotic(self) -> bool:
        """Is the exact gradient asked of a run too long for it (chaotic)?"""
        return self.estimator == "exact" and self.n_steps > EXACT_STEPS

    def loss(self):
        """(loss, misfit, scale) of the plan's records: :func:`loss_function`."""
        return loss_function(self.reference, self.times, self.depth, self.options.fit_from,
                             self.period, self.temperature)  # fmt: skip

    def key(self) -> dict:
        """What a resumed fit must share with the one that wrote its checkpoint
        (:func:`sphjax.fit_io.fit_key`)."""
        o = self.options
        settings = dict(names=list(self.names), p0=self.p0.tolist(), iterations=o.iterations,
                        learning_rate=o.learning_rate, b1=o.b1, estimator=self.estimator,
                        members=o.members, sigma=o.sigma, seed=o.seed, scale=o.scale,
                        window_periods=o.window_periods, tangent_filter=o.tangent_filter,
                        n_steps=self.n_steps, dt=self.dt, record_every=self.record_every,
                        fit_from=o.fit_from, temperature=self.temperature, mode=self.mode,
                        tol=o.tol)  # fmt: skip
        if o.ensemble_loss != "members":  # (a key without it: the fits before the option)
            settings["ensemble_loss"] = o.ensemble_loss
        return fit_key(self.scene, self.params, self.reference, **settings)

    def objective(self, loss, misfit, scale, lists=None, mesh="auto", progress=None):
        """The plan's :class:`sphjax.objective.FitObjective` of ``loss`` (with an ensemble,
        its ``misfit`` of the elevation and that misfit's ``scale``); an ensemble's runs
        start from a list of the sizes ``lists`` where given (a resumed fit's)."""
        o = self.options
        common = dict(names=self.names, n_steps=self.n_steps, dt=self.dt,
                      observe=ProbeDepths(tuple(float(x) for x in self.reference.probe_x)),
                      record_every=self.record_every, allow_unstable=o.allow_unstable)  # fmt: skip
        if self.estimator == "exact":
            return Objective(self.scene, self.params, loss, remat=o.remat, mode=self.mode,
                             **common)  # fmt: skip
        runs = ensemble_runs(self.estimator, o.members, o.ensemble_loss, len(self.names))
        nb = None
        if lists is not None:  # the list as the earlier part's runs left it
            x0 = perturbed_states(self.scene, self.params, o.members, o.scale, o.seed).x[0]
            nb = allocate(self.scene, x0, **lists)
        window = max(1, round(o.window_periods * self.period / (self.record_every * self.dt)))
        depth = self.depth
        return EnsembleObjective(
            self.scene, self.params, loss, members=o.members, estimator=self.estimator,
            sigma=o.sigma, window=window * self.record_every, filter=o.tangent_filter,
            scale=o.scale, seed=o.seed, mesh=ensemble_mesh(runs, mesh),
            ensemble_loss=o.ensemble_loss, progress=progress, neighbours=nb,
            max_blown_share=o.max_blown_share,
            misfit=lambda rec: misfit(rec["depth"] - depth), misfit_scale=scale, **common,
        )  # fmt: skip


def loss_function(ref: Reference, times, depth, fit_from, period, temperature):
    """(loss, misfit, scale) of a fit against ``ref`` of records at ``times`` [s]: the
    normalised ``loss(records)`` (jax; the mean square of the misfit over ``scale``, the
    reference's mean square), ``misfit(eta)`` of an elevation [T, P] (the simulated series
    interpolated at the reference times ≥ ``fit_from``, or its soft per-period maxima of
    ``temperature`` [m], minus the reference), with ``depth`` [m] the still depth."""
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


# ---- the result ------------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    """A finished fit. ``values``/``initial``: name → value; ``history``: one dict per Adam
    iteration (``iteration``, ``loss`` and each parameter, before the update); ``t`` [R] and
    ``fitted``/``first`` [R, P]: the simulated elevation [m] at the reference probes with the
    fitted and the starting values; ``rms`` [m]: root-mean-square misfit of the fitted run
    (interpolated at the reference times, or of the soft per-period maxima). ``averaged``: how
    many of the last iterates ``values`` averages (1: ``values`` is the last iterate);
    ``last``: the last iterate itself. ``warnings``: what :func:`undetermined` and
    :func:`forgotten_starts` found. ``parts``: a joint fit's references, one
    :class:`sphjax.joint.JointPart` each (the first stands in ``reference``, ``t``,
    ``fitted`` and ``first``; ``loss`` and ``rms`` are over all of them); empty otherwise."""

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
    parts: tuple = ()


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
    loss (the entries' ``agreeing``, :func:`sphjax.ensemble.agreeing`): the loss did not
    depend on the start there, so the steps' standard errors were zero from those runs and
    say nothing of the estimate's error."""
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
        "starts (a rezoned run does within seconds: benchmarks/studies/start_memory.py) and "
        "nothing later grew them apart, so the loss there does not depend on the start. The "
        "members' standard errors (grad_*_se) are zero from those runs and more members add "
        "nothing: a step there is a central difference of one run's loss over the parameter's "
        "e^(±σ), and how the loss varies between those two values is what no standard error "
        "shows",
    )


# ---- the loop --------------------------------------------------------------------------------


def _adam(options: FitOptions):
    """Adam with a cosine-decayed step: full steps while far off, small ones to settle (a
    constant step keeps oscillating about the minimum, the momentum overshooting)."""
    schedule = optax.cosine_decay_schedule(
        options.learning_rate, max(1, options.iterations), alpha=0.02
    )
    return optax.adam(schedule, b1=options.b1)


class _Fit:
    """One fit on the host: its plan, its objective and optimiser, and what it keeps (θ,
    the optimiser's state, the history, the iterates, the start's series, the ensemble's
    list sizes: a :class:`sphjax.fit_io.Kept`, the checkpoint's content)."""

    def __init__(self, plan: FitPlan, objective: FitObjective, opt, kept: Kept, *, key,
                 misfit, log, checkpoint):  # fmt: skip
        self.plan, self.objective, self.opt, self.kept = plan, objective, opt, kept
        self.key, self.misfit, self.log, self.checkpoint = key, misfit, log, checkpoint

    def at(self, theta) -> np.ndarray:
        """The parameters at θ = log(p / p0)."""
        return self.plan.p0 * np.exp(np.asarray(theta, np.float64))

    def evaluate(self, values, gradient: bool) -> Evaluation:
        ev = self.objective.evaluate(values, gradient=gradient)
        if ev.lists is not None:
            self.kept.lists = ev.lists  # a resumed fit's runs start from them
        return ev

    def series(self, ev: Evaluation) -> np.ndarray:
        """The elevation [T, P] of an evaluation's first run."""
        return np.asarray(ev.records["depth"][0]) - self.plan.depth

    def start_series(self) -> np.ndarray:
        """The elevation of the first run at the start, from the start's forward runs."""
        return self.series(self.evaluate(self.plan.p0, gradient=False))

    def iterate(self) -> None:
        """The iterations not yet kept, until ``iterations`` or an update within ``tol``."""
        history = self.kept.history
        stopped = bool(history) and bool(history[-1].get("stopped"))
        for it in range(len(history), self.plan.options.iterations):
            if stopped:
                break
            stopped = self.step(it)

    def gradient(self, it: int, values) -> Evaluation:
        """The objective and its gradient at iteration ``it``'s ``values``, refused (naming
        the iteration and what to change) when it is unstable, blows up or is not finite.
        An ensemble leaves the pairs whose runs blew up out of its estimate itself (the
        evaluation's ``dropped``, in the entry's notes); what blows up here is more than
        ``max_blown_share`` of them, or any run of an exact gradient."""
        plan, names, o = self.plan, self.plan.names, self.plan.options
        at = dict(zip(names, values.tolist()))
        ratio = self.objective.check_stable(values)
        if ratio > 1.0 and not o.allow_unstable:
            raise ConfigError(
                f"iteration {it}: {at} makes the fixed dt {self.objective.dt:.3g} s "
                f"{ratio:.2f} × the stable step; lower dt_factor (now {o.dt_factor})"
            )
        try:
            ev = self.evaluate(values, gradient=True)
        except SimulationError as e:  # a run of this iteration's estimate blew up
            kept = f" ({self.checkpoint} keeps the iterations before it)" if self.checkpoint else ""
            raise SimulationError(
                f"iteration {it}: a run of the gradient at {at} blew up: {e}; lower the "
                "learning rate, start nearer or lower sigma" + kept,
                e.result,
            ) from None
        if not math.isfinite(ev.value) or not all(math.isfinite(g) for g in ev.grad.values()):
            hint = (
                f"the exact gradient of a run of {plan.n_steps} steps is chaotic: use the "
                "ensemble estimator (estimator='perturbation', CLI --estimator perturbation)"
                if plan.chaotic
                else "lower the learning rate or start nearer"
            )
            raise ConfigError(f"iteration {it}: non-finite loss or gradient at {at}; " + hint)
        return ev

    def step(self, it: int) -> bool:
        """Iteration ``it``: the gradient at θ, Adam's update, the checkpoint and the log.
        Whether the update stopped the fit (by ``tol``)."""
        k, names = self.kept, self.plan.names
        values = self.at(k.theta)
        ev = self.gradient(it, values)
        if k.first is None:  # the start's series: the first gradient's own runs, if at θ
            k.first = self.series(ev) if ev.at_values and it == 0 else self.start_series()
        entry = {"iteration": it, "loss": ev.value, **dict(zip(names, values.tolist()))}
        entry.update({f"grad_{n}": ev.grad[n] for n in names})
        entry.update(ev.notes())
        k.history.append(entry)
        # d loss / d theta = d loss / d p · p
        gth = jnp.asarray([ev.grad[n] * v for n, v in zip(names, values)])
        updates, k.state = self.opt.update(gth, k.state)
        k.theta = optax.apply_updates(k.theta, updates)
        k.iterates.append(np.asarray(k.theta, np.float64))
        tol = self.plan.options.tol
        stopped = tol > 0 and float(jnp.max(jnp.abs(updates))) < tol
        if stopped:
            entry["stopped"] = True  # by tol: a resumed fit ends here too
        if self.checkpoint is not None:
            save_checkpoint(self.checkpoint, self.key, k)
        if self.log is not None:
            self.log(entry)
        return stopped

    def final(self) -> tuple[np.ndarray, int, np.ndarray, Evaluation]:
        """(the last iterate, the number K of iterates averaged, the fitted values: the last
        iterate or the mean of the last ``average_last``, their evaluation), with the final
        history entry logged and kept (and the start's series, when no iteration ran)."""
        k, o, names = self.kept, self.plan.options, self.plan.names
        last = self.at(k.theta)
        averaged = min(max(o.average_last, 1), len(k.iterates)) if k.iterates else 1
        values = self.at(np.mean(k.iterates[-averaged:], axis=0)) if averaged > 1 else last
        ev = self.evaluate(values, gradient=False)
        if k.first is None:  # with no iteration the start is the end
            k.first = self.series(ev) if not k.iterates else self.start_series()
        entry = {"iteration": len(k.history), "loss": ev.value, **dict(zip(names, values.tolist()))}
        if averaged > 1:
            entry["averaged"] = averaged
        entry.update(ev.notes())
        if self.log is not None:
            self.log(entry)
        k.history.append(entry)
        return last, averaged, values, ev

    def finish(self, t0: float) -> FitResult:
        """The result: the runs at the fitted values (:meth:`final`), their loss and
        misfit, and the final history entry."""
        plan, k, o, names = self.plan, self.kept, self.plan.options, self.plan.names
        last, averaged, values, ev = self.final()
        etas = np.asarray(ev.records["depth"]) - plan.depth  # [runs, T, P]
        rms = float(np.sqrt(np.mean([np.mean(np.asarray(self.misfit(jnp.asarray(e))) ** 2)
                                     for e in etas])))  # fmt: skip
        return FitResult(
            names=names, values=dict(zip(names, values.tolist())),
            initial=dict(zip(names, plan.p0.tolist())), history=k.history, loss=ev.value,
            rms=rms, reference=plan.reference, t=plan.times, fitted=etas[0],
            first=np.asarray(k.first), period=plan.period, fit_from=o.fit_from,
            wall_time=time.perf_counter() - t0, dt=plan.dt, n_steps=plan.n_steps,
            estimator=plan.estimator, members=len(etas), averaged=averaged,
            last=dict(zip(names, last.tolist())),
            warnings=undetermined(k.history, names) + forgotten_starts(k.history, names),
        )  # fmt: skip


def start(options: FitOptions, key: dict, checkpoint, resume: bool):
    """(the optimiser, what the fit keeps at its start): θ = 0 and the optimiser's first
    state, or, with ``resume``, what the checkpoint of the fit of ``key`` holds."""
    opt = _adam(options)
    theta = jnp.zeros(len(options.names))
    kept = Kept(theta, opt.init(theta), history=[], iterates=[])  # iterates: θ after updates
    if resume:
        if checkpoint is None or not os.path.exists(checkpoint):
            raise ConfigError(f"resume: no fit checkpoint {checkpoint} (give checkpoint=PATH)")
        kept = load_checkpoint(checkpoint, key, kept)
    return opt, kept


def fit(
    scene: Scene,
    params: Params,
    reference: Reference,
    options: FitOptions,
    *,
    log: Callable[[dict], None] | None = None,
    run_progress: Callable[[int, int], None] | None = None,
    mesh="auto",
    checkpoint=None,
    resume: bool = False,
) -> FitResult:
    """Fit ``options.names`` of ``params`` to ``reference`` (:func:`sphjax.calibrate.
    calibrate` documents the settings and these arguments): the plan, then the loop."""
    t0 = time.perf_counter()
    plan = FitPlan.make(scene, params, reference, options)
    loss, misfit, scale = plan.loss()
    key = plan.key()
    opt, kept = start(options, key, checkpoint, resume)
    objective = plan.objective(loss, misfit, scale, kept.lists, mesh, run_progress)
    loop = _Fit(plan, objective, opt, kept, key=key, misfit=misfit, log=log,
                checkpoint=checkpoint)  # fmt: skip
    loop.iterate()
    return loop.finish(t0)
