"""Calibration: fit scalar parameters (α, μ, ω, A, c_s) to reference wave heights with Adam.

A reference is a time series of the elevation η = depth − H at named probes, or the
per-period maxima of η (the paper's statistic, §VI-B), read from CSV or HDF5 by
:func:`load_reference` and checked before any compute (:mod:`sphjax.reference` describes
the formats). :func:`calibrate` runs Adam (optax) on θ = log(p / p0) for each fitted
parameter p (all fittable parameters are positive; the log makes a step a relative change
and puts every parameter on the same scale), with the loss normalised by the reference's
mean square, so that one learning rate suits every case.

The parts: the references (:mod:`sphjax.reference`), the settings, their plan and the loop
(:mod:`sphjax.fit`), the checkpoint and the output (:mod:`sphjax.fit_io`: :func:`write_fit`,
:func:`plot_fit`); this module gathers them under one name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

from .config import Params, Scene
from .ensemble import MAX_BLOWN_SHARE
from .fit import (
    ESTIMATORS,
    EXACT_STEPS,
    FITTABLE,
    UNDETERMINED,
    FitOptionError,
    FitOptions,
    FitPlan,
    FitResult,
    fit,
    forgotten_starts,
    loss_function,
    undetermined,
)
from .fit_io import dropped_note, gradient_note, plot_fit, rerun_note, write_fit
from .joint import JointPart, JointPlan, JointReference, fit_joint
from .reference import Reference, load_reference

__all__ = [
    "Reference",
    "JointReference",
    "JointPart",
    "JointPlan",
    "fit_joint",
    "load_reference",
    "FitResult",
    "calibrate",
    "write_fit",
    "plot_fit",
    "loss_function",
    "FitOptions",
    "FitOptionError",
    "FitPlan",
    "fit",
    "gradient_note",
    "rerun_note",
    "dropped_note",
    "undetermined",
    "forgotten_starts",
    "FITTABLE",
    "EXACT_STEPS",
    "ESTIMATORS",
    "UNDETERMINED",
]


def calibrate(
    scene: Scene,
    params: Params,
    reference: Reference | Sequence[JointReference],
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
    max_blown_share: float = MAX_BLOWN_SHARE,
) -> FitResult:
    """Fit ``names`` (from α, μ, ω, A, c_s) of ``params`` to ``reference`` by Adam.

    ``reference``: one :class:`Reference`, or several at once, each a
    :class:`sphjax.joint.JointReference` with its own tank case (ω or ω/ω1, amplitude,
    parameters, scene, probes) and weight w: a joint fit of the loss Σ w_r L_r, whose runs
    (reference × ensemble start) are advanced as one batch per scene
    (:mod:`sphjax.joint`). Its result's ``parts`` hold each reference's loss, misfit and
    series, and every history entry each reference's ``ref<r>_loss``, ``ref<r>_rms_m``,
    ``ref<r>_grad_<name>`` and share of the step ``ref<r>_share``. References of
    different liquids when μ is fitted, probes their case lacks and two references at
    one frequency are refused before any compute.

    The run lasts ``t_end`` (default: the last reference time, or the last reference
    period); records are taken ``records_per_period`` times per excitation period 2π/ω; only
    reference times ≥ ``fit_from`` [s] enter the loss (to skip a start-up transient).
    ``temperature`` [m] of the soft per-period maxima (default 2 % of the largest reference
    maximum). ``mode``: "reverse" (checkpointed by ``remat``), "forward" (one jvp per
    parameter) or "auto" (:func:`sphjax.grad.auto_mode`: forward for up to 2 parameters,
    where it is cheaper).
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
    again in ``rerun_steps`` (:func:`rerun_note`; the entry's part is its evaluation's
    :meth:`sphjax.objective.Evaluation.notes`); with an ensemble estimator each entry also
    counts the neighbour-list rebuilds of the runs that gave its loss (``rebuilds``, as
    :meth:`EnsembleObjective.evaluate` counts them: runs vmapped together count once), the
    losses of those runs (``run_losses``) and, with two members or more, the standard error
    over the members of each gradient estimate (``grad_<name>_se``, in the units of
    ``grad_<name>``): whether an iteration's step follows the loss or the members' noise.
    With an ensemble, a run that blows up does not end the fit: its member's pair is left
    out of that iteration's estimate (the gradient and its standard error are the mean over
    the pairs left, the loss the mean of their runs; a forward evaluation leaves the member
    out of the loss), and the entry says so in ``dropped`` (how many), ``dropped_members``
    (which) and ``blowups`` (the messages; :func:`dropped_note` on the command's lines).
    More than ``max_blown_share`` of the pairs blown (default 0.5, the ensemble's
    ``MAX_BLOWN_SHARE``), or fewer than 2 left, and the iteration raises
    :class:`sphjax.driver.SimulationError` as any blow-up did before; ``max_blown_share=0``:
    any blow-up does.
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

    The settings are refused before any compute, each naming the field, the value and a fix
    (:class:`sphjax.fit.FitOptionError`, a :class:`ConfigError`); this is
    :func:`sphjax.fit.fit` of :class:`sphjax.fit.FitOptions` of them.
    """
    given = locals()  # the settings, by the names of FitOptions' fields
    options = FitOptions(**{f.name: given[f.name] for f in dataclasses.fields(FitOptions)})
    how = dict(log=log, run_progress=run_progress, mesh=mesh, checkpoint=checkpoint,
               resume=resume)  # fmt: skip
    if isinstance(reference, Reference):
        return fit(scene, params, reference, options, **how)
    return fit_joint(scene, params, reference, options, **how)
