"""Gradients of observables through whole runs: checkpointed reverse mode and forward mode.

A run is a function of the traced parameters (α, μ, ω, A, c_s, ...): the initial state
(hydrostatic δ depends on c_s), the priming force evaluation, and the ``lax.scan`` of
:func:`sphjax.simulate`, neighbour-list rebuilds included (the list indices are integers and
carry no derivative; a rebuild changes which pairs are *listed*, not the kernel-weighted sum,
since pairs beyond the support weigh zero).

Memory. Reverse mode keeps what the backward pass needs. :func:`nested_scan` splits a scan
of n iterations into L nested scans of ≈ n^(1/L) iterations whose bodies are rematerialised
(``jax.checkpoint``), so the stored carries grow as L n^(1/L) instead of n; every step is
itself checkpointed (its backward pass recomputes it from its carry, which measured cheaper
than storing a block's intermediates), for L extra forward passes in all (``remat=`` of
:func:`sphjax.simulate`: ``"nested"`` is L = 2; the default, ``"auto"``, keeps every step's
carry instead, one forward pass fewer, when they fit in 1 GiB).

Two rules a gradient run must follow, enforced by :class:`Objective`:

- the step Δt is fixed (chosen once on the host from the starting parameters, with a margin
  ``dt_factor``): the step count of a scan cannot depend on a traced value;
- the neighbour list is allocated on the host; an overflow is data, and the objective re-runs
  with a larger list (a new compilation) instead of returning a wrong gradient.

Limits (measured, benchmarks/fd_check.py and fit_faltinsen.py): over 10³ steps of the tiny
glycerine tank AD matches central differences (Wendland C2: ≤ 2e-6); over 10⁴ steps the
tangent of the particle system grows ~e⁴⁸ (|∂loss/∂μ| ~ 1e21 against a finite-difference
slope of 2e7, and reverse and forward mode no longer agree): pointwise gradients of long runs
are not a useful descent direction. For whole records, differentiate the loss averaged over
an ensemble of perturbed starts instead (:class:`sphjax.ensemble.EnsembleObjective`;
``sphjax.calibrate(estimator="auto")`` switches to it beyond 3000 steps).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_run
from .config import ConfigError, Params, Scene
from .driver import choose_dt, simulate
from .integrate import prime, stable_dt
from .neighbours import allocate, enlarged
from .objective import Evaluation
from .remat import AUTO_STEPS_BYTES, REMAT_POLICIES, nested_scan, remat_levels
from .retry import retry_overflow
from .state import initial_state
from .tank import period_windows

__all__ = [
    "AUTO_STEPS_BYTES",
    "REMAT_POLICIES",
    "remat_levels",
    "nested_scan",
    "soft_max",
    "period_soft_maxima",
    "period_masks",
    "Objective",
    "central_difference",
    "value_and_grad",
    "forward_grad",
]

# ---- smooth observables --------------------------------------------------------------------


def soft_max(x, temperature, axis=0, where=None):
    """T · log Σ exp(x / T) along ``axis``: a smooth upper bound of max(x), within
    T log(n) of it, whose gradient is the softmax weights (finite everywhere)."""
    return temperature * jax.nn.logsumexp(x / temperature, axis=axis, where=where)


def period_masks(t, period: float, n_periods: int | None = None) -> np.ndarray:
    """Boolean masks [k, T] of the record times ``t`` (numpy) in each full period
    (k·period, (k+1)·period]: :func:`sphjax.tank.period_windows`, the windows of
    :func:`sphjax.tank.period_maxima`."""
    return period_windows(t, period, n_periods)


def period_soft_maxima(t, eta, period: float, temperature, n_periods: int | None = None):
    """Smooth per-period maxima: :func:`soft_max` of ``eta`` [T(, P)] over each period window
    of the host times ``t`` [T]. Returns [k(, P)]; → the maxima of
    :func:`sphjax.tank.period_maxima` as ``temperature`` → 0."""
    masks = period_masks(t, period, n_periods)
    eta = jnp.asarray(eta)
    extra = (1,) * (eta.ndim - 1)
    rows = [
        soft_max(eta, temperature, axis=0, where=jnp.asarray(m).reshape((-1,) + extra))
        for m in masks
    ]
    return jnp.stack(rows) if rows else jnp.zeros((0,) + eta.shape[1:], eta.dtype)


# ---- objectives ------------------------------------------------------------------------------

GRADIENT_MODES = ("reverse", "forward")


def auto_mode(n_params: int) -> str:
    """The cheaper mode for ``n_params`` parameters: forward for up to 2 (a jvp each, with no
    trajectory kept), else reverse. Measured by ``benchmarks/bench_grad.py`` with the pair
    kernel's tangent and adjoint (80 and 1350 particles): one jvp costs 2.4-2.7 forward
    runs, two 4.0-4.2, the checkpointed reverse pass 3.4-4.4 for any number."""
    return "forward" if n_params <= 2 else "reverse"


def _check_names(params: Params, names) -> tuple[str, ...]:
    names = tuple(names)
    fields = [f.name for f in dataclasses.fields(params)]
    if not names:
        raise ConfigError("names: give at least one parameter to differentiate")
    for n in names:
        if n not in fields:
            raise ConfigError(f"parameter {n!r} is not a field of Params ({', '.join(fields)})")
        if np.ndim(getattr(params, n)) != 0:
            raise ConfigError(f"parameter {n!r} is not a scalar; only scalars can be fitted")
    if len(set(names)) != len(names):
        raise ConfigError(f"names={names} lists a parameter twice")
    return names


@dataclasses.dataclass
class Objective:
    """A scalar loss of the records of one run, as a function of chosen scalar parameters.

    ``loss(records) -> scalar``, where ``records`` is what :func:`sphjax.simulate` records:
    ``"t"`` and the outputs of ``observe`` stacked over the n_steps // record_every records.
    The duration is ``n_steps`` or ``t_end``; Δt is fixed at ``dt`` or at ``dt_factor`` of
    the stable step of ``params`` (a parameter that lowers the stable step, c_s, μ or α going
    up, must stay within the margin: :meth:`check_stable` says when it does not).

    ``value(v)``, ``value_and_grad(v)`` (reverse mode, checkpointed by ``remat``) and
    ``forward_grad(v)`` (forward mode, one jvp per parameter; cheaper for one or two
    parameters and no stored trajectory) take ``v``: a dict name → value, or a sequence in the
    order of ``names``; missing names keep their value in ``params``. ``evaluate(v)`` (the
    :class:`sphjax.objective.FitObjective` protocol) returns all of one evaluation, the
    gradient by ``mode`` ("reverse" or "forward"), as an :class:`sphjax.objective.
    Evaluation`. ``fn`` is the pure function of a vector of ``len(names)`` values returning
    (loss, (records, overflowed)), for users who compose their own transforms (``jax.vmap``,
    ``jax.hessian``). A run whose list overflows is run again with a larger one
    (:func:`sphjax.retry.retry_overflow`); ``reruns`` counts them so far.
    """

    scene: Scene
    params: Params
    loss: Callable
    names: Sequence[str] = ("alpha",)
    n_steps: int | None = None
    t_end: float | None = None
    dt: float | None = None
    dt_factor: float = 0.9
    observe: Callable | None = None
    record_every: int = 1
    remat: str | int = "auto"
    allow_unstable: bool = False
    mode: str = "reverse"

    def __post_init__(self):
        self.names = _check_names(self.params, self.names)
        if self.mode not in GRADIENT_MODES:
            raise ConfigError(f"mode={self.mode!r} must be 'reverse' or 'forward'")
        remat_levels(self.remat)
        check_run(self.scene, self.params, allow_unstable=self.allow_unstable)
        if self.params.rho0.ndim != 0:
            raise ConfigError("Objective takes one parameter set, not a batch (use jax.vmap)")
        self.n_steps, self.dt = fixed_steps(
            self.scene, self.params, self.t_end, self.n_steps, self.dt, self.dt_factor,
            self.record_every,
        )  # fmt: skip
        n = self.n_steps
        n_rec = n // self.record_every
        self.times = (np.arange(1, n_rec + 1) * self.record_every) * self.dt  # record t [s]

        self.neighbours = allocate(self.scene, initial_state(self.scene, self.params).x)
        self.reruns = 0
        self._compile()

    # -- the pure function ------------------------------------------------------------------
    def _compile(self):
        scene, base, names, nb = self.scene, self.params, self.names, self.neighbours
        dt = jnp.asarray(self.dt, base.dtype)

        def fn(values):
            p = base.replace(**{n: values[i] for i, n in enumerate(names)})
            s = prime(scene, p, initial_state(scene, p), nb)
            _, nb_out, records, _ = simulate(
                scene,
                p,
                s,
                nb,
                n_steps=self.n_steps,
                dt=dt,
                observe=self.observe,
                record_every=self.record_every,
                remat=self.remat,
            )
            return self.loss(records), (records, nb_out.overflowed)

        def fwd(values):
            # One jvp per basis vector, vmapped: the primal does not depend on the tangent,
            # so it is computed once (vmap leaves it unbatched).
            basis = jnp.eye(len(names), dtype=values.dtype)
            primal, (grads, _) = jax.vmap(
                lambda e: jax.jvp(fn, (values,), (e,)), out_axes=(None, 0)
            )(basis)
            val, (records, over) = primal
            return val, grads, over, records

        self.fn = fn
        self._value = jax.jit(fn)
        self._vg = jax.jit(jax.value_and_grad(fn, has_aux=True))
        self._fwd = jax.jit(fwd)

    def vector(self, values=None):
        """Parameter values as the vector ``fn`` takes (dict, sequence or None)."""
        return parameter_vector(self.params, self.names, values)

    def _retry(self, call, values):
        """(``call(v)``, the list enlargements it took): re-run with an enlarged list while
        the run overflows (:func:`sphjax.retry.retry_overflow`)."""
        v = self.vector(values)

        def enlarge(_):
            x0 = initial_state(self.scene, self.params).x
            self.neighbours = enlarged(self.scene, x0, self.neighbours)
            self.reruns += 1
            self._compile()

        return retry_overflow(
            lambda: call(v), lambda out: bool(out[-1]), enlarge, where="in the objective's run"
        )

    def _program(self, how: str):
        """``v -> (loss, gradient vector or None, records, overflowed)`` of an evaluation by
        ``how``: "value" (forward only), "reverse" or "forward" mode."""

        def value(v):
            val, (rec, over) = self._value(v)
            return val, None, rec, over

        def reverse(v):
            (val, (rec, over)), g = self._vg(v)
            return val, g, rec, over

        def forward(v):
            val, g, over, rec = self._fwd(v)
            return val, g, rec, over

        return {"value": value, "reverse": reverse, "forward": forward}[how]

    def _evaluate(self, values, how: str) -> Evaluation:
        (val, g, rec, _), reruns = self._retry(self._program(how), values)
        grad = None if g is None else {n: float(g[i]) for i, n in enumerate(self.names)}
        records = jax.tree.map(lambda a: np.asarray(a)[None], rec)  # one run
        return Evaluation(float(val), records, grad, reruns=reruns)

    def evaluate(self, values=None, gradient: bool = True) -> Evaluation:
        """The loss at ``values`` and, with ``gradient``, its gradient by ``mode``; the
        run's records (a leading axis of one run) and the list enlargements it took."""
        return self._evaluate(values, self.mode if gradient else "value")

    def records(self, values=None) -> dict:
        """The run's records (numpy) at ``values``."""
        return jax.tree.map(lambda a: a[0], self._evaluate(values, "value").records)

    def value(self, values=None) -> float:
        """The loss at ``values`` (forward only)."""
        return self._evaluate(values, "value").value

    def value_and_grad(self, values=None):
        """(loss, {name: ∂loss/∂name}) by reverse mode through the checkpointed scan."""
        ev = self._evaluate(values, "reverse")
        return ev.value, ev.grad

    def forward_grad(self, values=None):
        """(loss, {name: ∂loss/∂name}) by forward mode (a jvp per parameter, vmapped)."""
        ev = self._evaluate(values, "forward")
        return ev.value, ev.grad

    def check_stable(self, values=None) -> float:
        """The ratio Δt / stable step at ``values`` (≤ 1: the fixed Δt is still stable)."""
        return stable_ratio(self.scene, self.params, self.names, self.vector(values), self.dt)


def fixed_steps(scene, params, t_end, n_steps, dt, dt_factor, record_every):
    """(n_steps, dt) of a gradient run: Δt fixed on the host (``dt``, or ``dt_factor`` of the
    stable step of ``params``) for ``t_end`` or ``n_steps``, the count rounded up to whole
    records of ``record_every`` steps."""

    if not (isinstance(record_every, int) and record_every > 0):
        raise ConfigError(f"record_every={record_every!r} must be an int > 0")
    n, dt = choose_dt(scene, params, t_end, n_steps, dt, dt_factor)
    n = int(math.ceil(n / record_every)) * record_every
    if n <= 0:
        raise ConfigError(f"n_steps={n} must be > 0")
    return n, float(np.asarray(dt))


def parameter_vector(params: Params, names, values=None):
    """Values of the parameters ``names`` as a vector: from a dict name → value (missing
    names keep their value in ``params``), a sequence in the order of ``names``, or None."""
    if values is None:
        values = {}
    if isinstance(values, dict):
        unknown = set(values) - set(names)
        if unknown:
            raise ConfigError(f"values for {sorted(unknown)}, not in names={tuple(names)}")
        vals = [values.get(n, getattr(params, n)) for n in names]
    else:
        vals = list(values)
        if len(vals) != len(names):
            raise ConfigError(f"{len(vals)} values for names={tuple(names)}")
    return jnp.asarray(jnp.stack([jnp.asarray(v) for v in vals]), params.dtype)


def stable_ratio(scene: Scene, params: Params, names, vector, dt: float) -> float:
    """Δt / the stable step of ``params`` with ``names`` set to ``vector`` (≤ 1: stable)."""

    p = params.replace(**{n: vector[i] for i, n in enumerate(names)})
    return float(dt / float(stable_dt(scene, p)))


def central_difference(f, x: float, rel_step: float = 1e-3, richardson: bool = True) -> float:
    """df/dx at ``x`` by central differences with step h = rel_step · |x|: the 4-point
    stencil [−f(x+2h) + 8f(x+h) − 8f(x−h) + f(x−2h)] / 12h (Richardson extrapolation of two
    central differences, truncation O(h⁴)) or the plain (f(x+h) − f(x−h)) / 2h (O(h²))."""
    h = rel_step * abs(x) if x != 0 else rel_step
    if not richardson:
        return (f(x + h) - f(x - h)) / (2.0 * h)
    return (-f(x + 2 * h) + 8.0 * f(x + h) - 8.0 * f(x - h) + f(x - 2 * h)) / (12.0 * h)


def value_and_grad(loss, scene: Scene, params: Params, names=("alpha",), **kwargs):
    """(loss, {name: gradient}) of ``loss(records)`` at ``params`` by checkpointed reverse
    mode; keyword arguments as :class:`Objective` (``n_steps`` or ``t_end``, ``observe``,
    ``record_every``, ``remat``, ``dt``, ``dt_factor``)."""
    return Objective(scene, params, loss, names, **kwargs).value_and_grad()


def forward_grad(loss, scene: Scene, params: Params, names=("alpha",), **kwargs):
    """Same as :func:`value_and_grad` by forward mode (jvp), no stored trajectory."""
    return Objective(scene, params, loss, names, **kwargs).forward_grad()
