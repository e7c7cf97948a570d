"""Gradients of losses over whole, chaotic runs: ensembles of perturbed starts.

The pointwise derivative of a long SPH run is no use for a fit: the particles' trajectories
are chaotic, and the exact tangent grows without bound (in the paper's tank at H/dx = 3 with
glycerine, d η/d log μ reaches 10²¹ mm in the second period and overflows in the third).
What a fit needs is the derivative of the *expected* loss, ⟨L⟩(θ): the loss averaged over
runs that differ only in what an experiment does not control, here the particles' start,
perturbed by ``scale`` · dx (:func:`perturbed_states`). :class:`EnsembleObjective` evaluates
⟨L⟩ over M members advanced together (vmapped, one rebuild decision for the batch) and
estimates its gradient in one of two ways. A rezoned scene forgets such a start within
seconds (``benchmarks/studies/start_memory.py``: each rezoning puts the members on the same
nodes, and the viscosity damps their velocities' difference to rounding), so its members
differ by what the flow's chaos grows from rounding, and where it grows nothing they give
one loss (:meth:`EnsembleObjective.agreeing`).

- ``"perturbation"`` (the default; Gaussian smoothing, the estimator evolution strategies use
  on chaotic unrolled systems): each member runs at θ·e^(σξ) and θ·e^(−σξ) from its own start
  (common random numbers), and (1/M) Σ (L⁺ − L⁻) ξ / 2σ estimates d⟨L⟩/dlog θ. It is
  unbiased for the gradient of ⟨L⟩ smoothed over log θ, which differs from the gradient of
  ⟨L⟩ itself by about σ²/6 times its third derivative, and its variance is the members'
  spread of L⁺ − L⁻ (lowered by the common starts). It differentiates nothing: the trajectory
  is never linearised, so its chaos costs variance, not blow-up. For one parameter it is a
  paired central difference on random starts; for d parameters a random direction per
  member (E[ξξᵀ] = I), still 2M runs.
- ``"tangent"``: one run per member, with a forward-mode tangent that is filtered every
  ``window`` steps (:func:`tangent_filter`): ``"reset"`` zeroes it (a truncated, windowed
  sensitivity: only the effect of θ over the last window), ``"smooth"`` replaces each
  particle's tangent by its kernel average over its neighbours (meant to remove the
  particle-scale part where neighbours trading places make the chaos). Measured
  (benchmarks/studies/ensemble_gradient.py; docs/gradient-checks.md): "smooth" does not contain the
  growth (10¹¹ after 2 periods with 0.1-period windows); "reset" stays finite but is biased
  towards zero by about the window over the record's memory (30× too small over one period
  with 0.1-period windows). Kept for short records and for study; "none" is the exact
  tangent, which matches the exact :class:`sphjax.grad.Objective`.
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
from .devices import device_mesh
from .driver import chunk_bound, run, simulate
from .forces import rates
from .grad import _check_names, fixed_steps, parameter_vector, stable_ratio
from .integrate import prime
from .kernels import kernel_w
from .neighbours import Neighbours, allocate, enlarged, list_sizes
from .objective import Evaluation
from .retry import SimulationError, retry_overflow
from .scan import resolve_member_block, simulate_members
from .state import State, initial_state

__all__ = [
    "AGREEING",
    "ENSEMBLE_LOSSES",
    "ensemble_runs",
    "ESTIMATORS",
    "FILTERS",
    "perturbed_states",
    "tangent_filter",
    "ensemble_mesh",
    "EnsembleObjective",
    "agreeing",
    "standard_error",
    "spread",
    "MAX_BLOWN_SHARE",
    "check_blown_share",
    "dropped_members",
]

FILTERS = ("none", "reset", "smooth")

# Members whose losses at one parameter row spread by no more than this fraction are one run
# (EnsembleObjective.agreeing): 10⁻⁴, well above float32 rounding of a loss (measured members
# of a rezoned oil run at H/dx = 12 agreed to 2.5·10⁻⁶) and well below the spread of members
# that sample a chaotic run's noise (2 % and more in the same tank at a lower μ).
AGREEING = 1e-4


def perturbed_states(scene: Scene, params: Params, members: int, scale: float = 1e-3, seed=0):
    """A batch of ``members`` starting states [M, ...]: the scene's start with every particle
    displaced by ``scale`` · dx · N(0, 1) in each direction (independent draws, ``seed``);
    velocity and density as :func:`sphjax.initial_state` gives them."""
    if not (isinstance(members, int) and members >= 1):
        raise ConfigError(f"members={members!r} must be an int ≥ 1")
    if not (math.isfinite(scale) and scale >= 0):
        raise ConfigError(f"scale={scale!r} must be finite and ≥ 0 (a fraction of dx)")
    s0 = initial_state(scene, params)
    noise = jax.random.normal(jax.random.PRNGKey(seed), (members,) + s0.x.shape, s0.x.dtype)
    xs = s0.x[None] + (scale * scene.dx) * noise
    return jax.vmap(lambda x: dataclasses.replace(s0, x=x))(xs)


def ensemble_mesh(runs: int, mesh="auto"):
    """The mesh an ensemble of ``runs`` systems is sharded over. ``"auto"``: a one-axis mesh
    ``("member",)`` over the most visible devices, up to ``runs``, that divide ``runs``
    (None on one device); None: one device; a :class:`jax.sharding.Mesh` as it is."""
    if mesh is None or isinstance(mesh, jax.sharding.Mesh):
        return mesh
    if mesh != "auto":
        raise ConfigError(f"mesh={mesh!r} must be 'auto', None or a jax.sharding.Mesh")
    devices = jax.devices()
    d = max(k for k in range(1, min(len(devices), runs) + 1) if runs % k == 0)
    return None if d == 1 else device_mesh(devices[:d])


def _smooth(scene: Scene, x, idx, fields):
    """Kernel (Shepard) averages over each particle and its fluid neighbours of ``fields``
    (arrays [n] or [n, 2]), with positions ``x`` [n, 2] held fixed: linear in the fields."""
    pad = jnp.concatenate([x, jnp.full((1, 2), 1e4, x.dtype)])
    r = x[:, None, :] - pad[idx]
    w = kernel_w(scene.kernel, jnp.sum(r * r, axis=-1), scene.h)  # [n, K]; pads weigh 0
    w0 = kernel_w(scene.kernel, jnp.zeros((), x.dtype), scene.h)
    norm = w0 + jnp.sum(w, axis=-1)

    def one(f):
        fp = jnp.concatenate([f, jnp.zeros((1,) + f.shape[1:], f.dtype)])
        nb = fp[idx]  # [n, K(, 2)]
        ww = w if f.ndim == 1 else w[..., None]
        nn = norm if f.ndim == 1 else norm[:, None]
        return (w0 * f + jnp.sum(ww * nb, axis=1)) / nn

    return [one(f) for f in fields]


def tangent_filter(scene: Scene, every: int, mode: str = "smooth", passes: int = 1):
    """A function ``(params, state, nb) -> state`` for :func:`sphjax.simulate`'s
    ``between_records``: the identity on values. On derivatives (jvp and its transpose, so
    forward and reverse mode), at steps that are multiples of ``every``: ``"smooth"``
    replaces the tangents of x, v and δ by ``passes`` kernel averages over the fluid
    neighbours, ``"reset"`` zeroes them, ``"none"`` leaves them; the rates' tangents follow
    (the rates are evaluated once more at the filtered state, their values kept bit for
    bit)."""
    if mode not in FILTERS:
        raise ConfigError(f"filter={mode!r} must be one of {', '.join(map(repr, FILTERS))}")
    if not (isinstance(every, int) and every >= 1):
        raise ConfigError(f"window={every!r} must be an int ≥ 1 (steps)")
    if not (isinstance(passes, int) and passes >= 1):
        raise ConfigError(f"passes={passes!r} must be an int ≥ 1")

    @jax.custom_jvp
    def filt(fields, x, idx, step):
        return fields

    @filt.defjvp
    def filt_jvp(primals, tangents):
        fields, x, idx, step = primals
        t = tangents[0]
        if mode == "reset":
            new = jax.tree.map(jnp.zeros_like, t)
        else:
            new = list(t)
            for _ in range(passes):
                new = _smooth(scene, x, idx, new)
        on = step % every == 0
        out = [jnp.where(on, a, b) for a, b in zip(new, t, strict=True)]
        return fields, out

    def between(params: Params, state: State, nb: Neighbours) -> State:
        fields = [state.x, state.v, state.delta]
        x = jax.lax.stop_gradient(state.x)
        xs, v, d = filt(fields, x, nb.idx, state.step)
        # at a window end, the rates' tangents made consistent with the filtered state: their
        # values are kept exactly, their tangents are those of the rates evaluated there (one
        # force evaluation per window, none at the other records)
        sg = jax.lax.stop_gradient

        def refreshed(_):
            a, dd, _ = rates(scene, params, xs, v, d, state.t, nb)
            return sg(state.dvdt) + (a - sg(a)), sg(state.ddelta) + (dd - sg(dd))

        a, dd = jax.lax.cond(
            state.step % every == 0, refreshed, lambda _: (state.dvdt, state.ddelta), None
        )
        return dataclasses.replace(state, x=xs, v=v, delta=d, dvdt=a, ddelta=dd)

    return between


# The largest share of an evaluation's pairs (members, forward) that may blow up and be left
# out of it (EnsembleObjective.max_blown_share): more, or fewer than 2 pairs left, and the
# evaluation raises.
MAX_BLOWN_SHARE = 0.5


def check_blown_share(value) -> float:
    """``value`` as a float, refused (:class:`ConfigError` naming the field, the value and a
    fix) unless in [0, 1): the share of an evaluation's pairs that may blow up."""
    try:
        ok = math.isfinite(float(value)) and 0 <= float(value) < 1
    except (TypeError, ValueError):
        ok = False
    if not ok or isinstance(value, bool):
        raise ConfigError(
            f"max_blown_share={value!r} must be in [0, 1): the share of the pairs that may "
            f"blow up and be left out (e.g. {MAX_BLOWN_SHARE}; 0: any blow-up ends the call)"
        )
    return float(value)


def dropped_members(blown: dict, members: int, share: float, what: str) -> dict[int, str]:
    """{member: message} of the members (pairs) left out of an evaluation of ``members``
    whose runs ``blown`` ({run: message}, from :func:`sphjax.driver.run` with
    ``on_blowup="hold"``; run j is member j mod ``members``) blew up. More than ``share``
    of them, or fewer than 2 left, raise :class:`sphjax.driver.SimulationError` naming ``what``
    blew up (the first blow-up's message with it)."""
    out: dict[int, str] = {}
    for j in sorted(blown):
        out.setdefault(j % members, blown[j])
    left = members - len(out)
    if out and (len(out) > share * members or left < 2):
        first = next(iter(out.values()))
        raise SimulationError(
            f"{len(out)} of the {members} {what} blew up (members {sorted(out)}), more than "
            f"max_blown_share={share:g} of them or fewer than 2 left (raise max_blown_share, "
            f"or give more members, to leave them out): {first}"
        )
    return out


ESTIMATORS = ("perturbation", "tangent")
ENSEMBLE_LOSSES = ("members", "mean")


def ensemble_runs(estimator: str, members: int, ensemble_loss: str = "members", names: int = 1):
    """Systems one gradient estimate advances: 2M (perturbation; 2dM for the loss of the
    members' mean, d the parameters) or M (tangent)."""
    if estimator != "perturbation":
        return members
    return 2 * members * (names if ensemble_loss == "mean" else 1)


@dataclasses.dataclass
class EnsembleObjective:
    """The ensemble-averaged loss ⟨L⟩ over ``members`` perturbed starts and an estimate of
    its gradient, as a function of chosen scalar parameters.

    ``loss(records) -> scalar`` takes the records of one member (as :class:`sphjax.grad.
    Objective`'s loss does); ⟨L⟩ is their mean. Duration ``n_steps`` or ``t_end``; Δt fixed
    at ``dt`` or ``dt_factor`` of the stable step. ``scale`` and ``seed`` set the starts
    (:func:`perturbed_states`).

    ``estimator``:

    - ``"perturbation"`` (default): each member runs twice, at θ·e^(σξ) and θ·e^(−σξ)
      (σ = ``sigma`` in log-parameter; ξ a random direction with E[ξξᵀ] = I, ±1 for one
      parameter), from the same start (common random numbers). The estimate
      (1/M) Σ (L⁺ − L⁻) ξ / 2σ is unbiased for the gradient of ⟨L⟩ smoothed over log θ
      (Gaussian smoothing, as evolution strategies use on chaotic unrolled systems); it
      differs from d⟨L⟩/dlog θ by about σ² times the third derivative / 6, and needs no
      derivative of the trajectory. ⟨L⟩ is reported as the mean of the 2M runs.
    - ``"tangent"``: one run per member, forward-mode tangent with the filter
      ``filter``/``passes`` applied every ``window`` steps (a multiple of ``record_every``;
      :func:`tangent_filter`). Measured in the sloshing tank
      (benchmarks/studies/ensemble_gradient.py): "smooth" does not contain the chaotic
      growth and "reset" is biased towards zero by about the window over the record's
      memory; kept for short records and for study.

    ``evaluate(v)`` (the :class:`sphjax.objective.FitObjective` protocol) returns all of one
    evaluation as an :class:`sphjax.objective.Evaluation`: ⟨L⟩, the estimate of its
    gradient, the runs' records, losses and parameter rows, the members' estimates [M,
    len(names)], and what the call cost (re-runs after a list overflow, their steps, the
    list rebuilds); ``evaluate(v, gradient=False)`` the members at ``v`` itself (forward
    only, M runs). For interactive use, ``value_and_grad(v)`` returns (⟨L⟩, {name: d⟨L⟩/dname
    estimate}), ``values(v)`` the members' losses at ``v`` and ``value(v)`` the objective
    there, each keeping its evaluation in ``last`` (read as ``last_losses``, ``last_rows``,
    ``last_grads``, ``last_records``, ``last_value``); ``agreeing()`` names the rows where
    members from different starts gave one loss.
    The forward runs (``values``, and the gradients of "perturbation") advance in chunks of
    ``chunk_steps`` steps (default: :func:`sphjax.driver.chunk_bound` of all the runs
    together) through :func:`sphjax.driver.run`: a chunk whose lists overflow is re-run alone,
    from its start, with larger lists. A run that blows up is held there
    (``on_blowup="hold"`` of :func:`sphjax.driver.run`: the other runs go on as they would
    without it) and its member left out of the call: with "perturbation" its pair (both of
    its runs, as the estimate pairs them; all 2d of them with ``ensemble_loss="mean"``), so
    that the estimate, its spread and ⟨L⟩ are those of the pairs left; forward, the member
    itself. The evaluation's ``dropped`` names the members left out ({member: the blow-up's
    message, which names the run's index in the call's batch}) and its ``records``,
    ``losses``, ``rows`` and ``grads`` hold the others alone. More than
    ``max_blown_share`` of the members (default 0.5), or fewer than 2 left, raise
    :class:`sphjax.driver.SimulationError` naming them and the first blow-up; with
    ``max_blown_share=0`` any blow-up raises, naming its step, run and particle. (The
    "tangent" estimator's runs are one program, not checked: a blow-up there gives a
    non-finite estimate.)
    ``progress(done, total)`` is called after each chunk (steps of the call's runs, from 0
    again in each call: :class:`sphjax.progress.Progress` draws it). ``reruns``
    counts the list enlargements so far (each re-runs one chunk; with "tangent", whose runs
    and tangents are one program, each re-runs the whole call, up to
    :data:`sphjax.retry.MAX_ENLARGEMENTS` times); an evaluation's ``rebuilds`` are the
    neighbour-list rebuilds of its runs, summed (runs vmapped together rebuild together and
    count once). ``neighbours``: one member's list to start from (e.g. ``first_list()`` of
    an objective whose runs enlarged it), else one allocated for the start; the objective
    keeps the enlarged list for its later calls. ``mesh``: a one-axis :class:`jax.sharding.Mesh`
    whose devices share the runs (each advances its own, with its own rebuild decision; the
    runs, and the members for ``values``, a multiple of its size, else that call runs on one
    device), or None (one device; :func:`ensemble_mesh` picks one). ``member_block``: runs
    vmapped together on a device, the blocks one after another
    (:func:`sphjax.scan.resolve_member_block`; "auto": one at a time on a CPU, all together
    elsewhere). The estimates are the same to rounding whatever the mesh, the blocks and the
    chunks.
    """

    scene: Scene
    params: Params
    loss: Callable
    names: Sequence[str] = ("mu",)
    members: int = 8
    n_steps: int | None = None
    t_end: float | None = None
    dt: float | None = None
    dt_factor: float = 0.9
    observe: Callable | None = None
    record_every: int = 1
    estimator: str = "perturbation"
    sigma: float = 0.1
    window: int | None = None
    filter: str = "smooth"
    passes: int = 1
    scale: float = 1e-3
    seed: int = 0
    allow_unstable: bool = False
    neighbours: Neighbours | None = None
    mesh: jax.sharding.Mesh | None = None
    member_block: int | str | None = "auto"
    ensemble_loss: str = "members"
    misfit: Callable | None = None
    misfit_scale: float = 1.0
    chunk_steps: int | None = None
    progress: Callable[[int, int], None] | None = None
    max_blown_share: float = MAX_BLOWN_SHARE

    def __post_init__(self):
        self.names = _check_names(self.params, self.names)
        self.max_blown_share = check_blown_share(self.max_blown_share)
        if self.mesh is not None and len(self.mesh.axis_names) != 1:
            raise ConfigError(f"mesh must have one axis (the runs), not {self.mesh.axis_names}")
        self._block = resolve_member_block(self.member_block)
        check_run(self.scene, self.params, allow_unstable=self.allow_unstable)
        if self.params.rho0.ndim != 0:
            raise ConfigError("EnsembleObjective takes one parameter set, not a batch")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(
                f"estimator={self.estimator!r} must be one of {', '.join(map(repr, ESTIMATORS))}"
            )
        if self.ensemble_loss not in ENSEMBLE_LOSSES:
            raise ConfigError(
                f"ensemble_loss={self.ensemble_loss!r} must be one of {ENSEMBLE_LOSSES}"
            )
        if self.ensemble_loss == "mean" and (
            self.misfit is None or self.estimator != "perturbation"
        ):
            raise ConfigError(
                "ensemble_loss='mean' needs misfit= (records → the misfit array whose mean "
                "square is the loss) and estimator='perturbation'"
            )
        if not (math.isfinite(self.sigma) and 0 < self.sigma <= 1):
            raise ConfigError(f"sigma={self.sigma!r} must be in (0, 1] (a log-parameter step)")
        self.n_steps, self.dt = fixed_steps(
            self.scene, self.params, self.t_end, self.n_steps, self.dt, self.dt_factor,
            self.record_every,
        )  # fmt: skip
        n = self.n_steps
        if self.window is None:
            self.window = self.record_every
        if self.window % self.record_every:
            raise ConfigError(
                f"window={self.window} steps must be a multiple of record_every={self.record_every}"
            )
        flt = tangent_filter(self.scene, self.window, self.filter, self.passes)
        self._filter = None if self.filter == "none" or self.estimator != "tangent" else flt
        self.times = np.arange(1, n // self.record_every + 1) * self.record_every * self.dt
        self.starts = perturbed_states(self.scene, self.params, self.members, self.scale, self.seed)
        d = len(self.names)
        xi = np.random.default_rng(self.seed).standard_normal((self.members, d))
        # directions of length √d: E[ξξᵀ] = I, and ±1 for one parameter
        self.directions = xi / np.linalg.norm(xi, axis=1, keepdims=True) * math.sqrt(d)
        nb = self.neighbours  # one member's list to start from (a run's enlarged one), or new
        self._nb1 = allocate(self.scene, self.starts.x[0]) if nb is None else nb
        self.reruns = 0
        self.last: Evaluation | None = None  # the last values / value / value_and_grad call's
        self._compile()

    @property
    def pooled(self) -> bool:
        """Is the objective the loss of the members' mean misfit (``ensemble_loss="mean"``)?"""
        return self.ensemble_loss == "mean"

    @property
    def runs(self) -> int:
        """Systems advanced for one gradient estimate: 2M (perturbation; 2dM for the loss of
        the members' mean, d the parameters) or M (tangent)."""
        return ensemble_runs(self.estimator, self.members, self.ensemble_loss, len(self.names))

    def _compile(self):
        scene, base, names, nb1 = self.scene, self.params, self.names, self._nb1
        dt = jnp.asarray(self.dt, base.dtype)
        starts = self.starts

        def runs_at(pvals, states):
            """(records, (lists, rebuilds)) of the runs with parameter rows ``pvals`` [B, d]
            from ``states``: the lists as the runs left them, and the list rebuilds of all the
            runs together."""
            b = pvals.shape[0]
            pb, nb0 = self._batch(pvals, nb1)
            s = jax.vmap(lambda pp, st, nn: prime(scene, pp, st, nn))(pb, states, nb0)
            kw = dict(n_steps=self.n_steps, dt=jnp.broadcast_to(dt, (b,)), observe=self.observe,
                      record_every=self.record_every, batched=True, remat="none",
                      between_records=self._filter)  # fmt: skip
            shard, blk = self._layout(b)
            if shard is None and blk is None:
                _, nb_out, records, count = simulate(scene, pb, s, nb0, **kw)
            else:  # each device its share of the runs, in blocks
                _, nb_out, records, count = simulate_members(scene, pb, s, nb0, mesh=shard,
                                                             block=blk, **kw)  # fmt: skip
            return records, (nb_out, count)  # the lists as the runs left them, their rebuilds

        pooled, misfit, mscale = self.pooled, self.misfit, float(self.misfit_scale)

        def mean_square(mis, axis):  # the loss of a misfit [..., stat...] (stat axes from axis)
            return jnp.mean(mis**2, axis=tuple(range(axis, mis.ndim))) / mscale

        def scored(records):
            """(the members' own losses [B], the objective over them)."""
            if not pooled:
                losses = jax.vmap(self.loss)(records)
                return losses, jnp.mean(losses)
            mis = jax.vmap(misfit)(records)
            return mean_square(mis, 1), mean_square(jnp.mean(mis, axis=0), 0)

        m = self.members

        def at(values):
            records, ran = runs_at(jnp.broadcast_to(values, (m, len(names))), starts)
            losses, value = scored(records)
            return losses, value, records, ran

        def tangent(values):
            basis = jnp.eye(len(names), dtype=values.dtype)
            primal, (grads, *_) = jax.vmap(
                lambda e: jax.jvp(at, (values,), (e,)), out_axes=(None, 0)
            )(basis)
            losses, value, records, ran = primal
            return losses, grads.T, value, records, ran  # grads [M, d]

        self._score = jax.jit(scored)  # of forward runs in chunks (_forward)
        if self.estimator == "tangent":  # one program, the runs' tangents with them
            self._grad = jax.jit(tangent)
        else:  # forward runs in chunks, then the estimate from their records
            rows, estimate = self._perturbations(scored, mean_square)
            self._rows = jax.jit(rows)
            self._estimate = jax.jit(estimate)

    def _perturbations(self, scored, mean_square):
        """(rows, estimate) of the perturbation estimator: ``rows(values)``, the parameter
        rows [runs, d] of a gradient's runs, and ``estimate(values, records, xi)``, (the runs'
        losses, the members' estimates [M', d], the objective) from the records of the runs
        of the M' members whose directions are ``xi`` [M', d] (all M, or those left after a
        blow-up), in the runs' order."""
        names, m, sigma, misfit = self.names, self.members, self.sigma, self.misfit
        dirs = jnp.asarray(self.directions, self.params.dtype)

        def perturbation(values, records, xi):
            m = xi.shape[0]
            losses, value = scored(records)
            lp, lm = losses[:m], losses[m:]
            glog = ((lp - lm) / (2 * sigma))[:, None] * xi  # [M, d]: d⟨L⟩/dlog θ, per pair
            return losses, glog / values[None], value

        def perturbation_of_mean(values, records, xi):
            # Each parameter in turn at θ e^(±σ), all M members there from their own starts:
            # central differences of the loss of the members' mean misfit.
            d, m = len(names), xi.shape[0]
            mis = jax.vmap(misfit)(records)
            mis = mis.reshape((2, d, m) + mis.shape[1:])
            ends = mean_square(jnp.mean(mis, axis=2), 2)  # [2, d]: up, down
            value = jnp.mean(ends)
            glog = (ends[0] - ends[1]) / (2 * sigma)
            # the members' jackknife pseudo-values, shifted to mean glog: their spread gives
            # the estimate's standard error (standard_error)
            loo = (jnp.sum(mis, axis=2, keepdims=True) - mis) / (m - 1)
            gj = (lambda q: (q[0] - q[1]) / (2 * sigma))(mean_square(loo, 3))  # [d, M]
            pseudo = m * glog[:, None] - (m - 1) * gj
            per = (pseudo - jnp.mean(pseudo, axis=1, keepdims=True) + glog[:, None]).T
            losses = mean_square(mis, 3).reshape(-1)  # the runs' own losses [2dM]
            return losses, per / values[None], value

        def rows(values):
            """The parameter rows [runs, d] of a gradient's runs, in their records' order."""
            if not self.pooled:
                return jnp.concatenate([values[None] * jnp.exp(s * sigma * dirs)
                                        for s in (1, -1)])  # fmt: skip
            d = len(names)
            ends = values[None] * jnp.exp(sigma * jnp.concatenate([jnp.eye(d), -jnp.eye(d)]))
            return jnp.repeat(ends, m, axis=0)  # [2dM, d]: each row's M members together

        return rows, perturbation_of_mean if self.pooled else perturbation

    def _tangents(self, v):
        """(losses, the members' estimates, objective, records, counts) of the tangent
        estimator's one program, re-run with an enlarged list while the runs overflow
        (:func:`sphjax.retry.retry_overflow`; each re-runs the whole call)."""

        def overflowed(out):
            nb_out, _ = out[-1]  # the runs' lists as they left them know what overflowed
            return bool(jnp.any(nb_out.overflowed))

        def enlarge(out):
            self._nb1 = enlarged(self.scene, self.starts.x[0], out[-1][0])
            self.reruns += 1
            self._compile()

        out, tries = retry_overflow(
            lambda: self._grad(v), overflowed, enlarge, where="in an ensemble's tangent runs"
        )
        *head, (_, rebuilds) = out
        counts = dict(reruns=tries, rerun_steps=tries * self.n_steps, rebuilds=int(rebuilds))
        return (*head, counts)

    def _batch(self, pvals, nb):
        """(parameters [B], lists [B]) of B runs: the objective's parameters with the rows
        ``pvals`` [B, d] in its names, and the one list ``nb`` for each."""
        b = pvals.shape[0]
        pb = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + jnp.shape(a)), self.params)
        pb = pb.replace(**{n: pvals[:, i] for i, n in enumerate(self.names)})
        return pb, jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), nb)

    def _layout(self, b: int):
        """(mesh, member block) of a call of ``b`` runs: the objective's mesh when ``b`` is a
        multiple of its size, its block when a device's share is a multiple of it, else None
        (one device; all the runs vmapped together)."""
        mesh, block = self.mesh, self._block
        shard = mesh if mesh is not None and b % mesh.size == 0 else None
        d = 1 if shard is None else shard.size
        return shard, block if block is not None and (b // d) % block == 0 else None

    def _forward(self, pvals) -> tuple[dict, dict, dict]:
        """(records, counts, blown) of forward runs with parameter rows ``pvals`` [B, d], B a
        multiple of M, the members' starts repeated: by :func:`sphjax.driver.run` in chunks of
        ``chunk_steps``, so that a chunk whose lists overflow is re-run alone with larger ones
        (counted in ``reruns``, and kept for the later calls). A run that blows up is held
        (``on_blowup="hold"``: the others go on, unaffected) and named in ``blown`` ({run:
        message}); with ``max_blown_share`` 0 it raises :class:`sphjax.driver.SimulationError`
        naming its chunk. ``counts``: the call's ``reruns``, ``rerun_steps`` and
        ``rebuilds``."""
        pvals = jnp.asarray(pvals)
        b = pvals.shape[0]
        pb, nb0 = self._batch(pvals, self._nb1)
        states = jax.tree.map(lambda a: jnp.concatenate([a] * (b // self.members)), self.starts)
        shard, blk = self._layout(b)
        chunk = self.chunk_steps or chunk_bound(self.scene.n_particles, self.record_every, b)
        res = run(
            self.scene, pb, n_steps=self.n_steps, dt=self.dt, allow_unstable_dt=True,
            observe=self.observe, record_every=self.record_every, state=states,
            neighbours=nb0, chunk_steps=chunk, mesh=shard, member_block=blk,
            allow_unstable=self.allow_unstable, progress=self.progress,
            on_blowup="hold" if self.max_blown_share > 0 else "raise",
        )  # fmt: skip
        if res.n_retries:  # later calls start from the enlarged list
            self.reruns += res.n_retries
            one = jax.tree.map(lambda a: a[0], res.neighbours)
            self._nb1 = allocate(self.scene, self.starts.x[0], **list_sizes(one))
        counts = dict(reruns=int(res.n_retries), rerun_steps=int(res.rerun_steps),
                      rebuilds=int(res.n_rebuilds))  # fmt: skip
        return res.records, counts, res.blown

    def _survivors(self, blown: dict, runs: int, what: str):
        """(the runs left [k], the members left [M'], the members left out {member:
        message}) of ``runs`` runs whose ``blown`` ones ({run: message}) leave their member
        out (:func:`dropped_members`, refused beyond ``max_blown_share``)."""
        m = self.members
        dropped = dropped_members(blown, m, self.max_blown_share, what)
        kept = np.asarray([i for i in range(m) if i not in dropped], np.int64)
        left = np.asarray([j for j in range(runs) if j % m not in dropped], np.int64)
        return left, kept, dropped

    def first_list(self) -> Neighbours:
        """One member's list as the objective holds it now (enlarged by any overflow)."""
        return self._nb1

    def vector(self, values=None):
        """Parameter values as a vector (dict, sequence or None), as :class:`Objective`."""
        return parameter_vector(self.params, self.names, values)

    def check_stable(self, values=None) -> float:
        """The largest ratio Δt / stable step over the runs at ``values`` (≤ 1: stable);
        with "perturbation", at the parameters the runs use, θ e^(±σξ)."""
        v = np.asarray(self.vector(values), np.float64)
        rows = [v]
        if self.estimator == "perturbation":
            steps = np.eye(len(v)) if self.pooled else self.directions
            rows = [v * np.exp(s * self.sigma * x) for x in steps for s in (1, -1)]
        ratio = lambda r: stable_ratio(self.scene, self.params, self.names, r, self.dt)
        return max(ratio(jnp.asarray(r, self.params.dtype)) for r in rows)

    def evaluate(self, values=None, gradient: bool = True) -> Evaluation:
        """The objective at ``values`` as an :class:`sphjax.objective.Evaluation`. Forward
        (``gradient`` False): the M members at ``values``, their own losses in ``losses``.
        With ``gradient``: the estimate of its derivative (``grad``, the mean of the members'
        ``grads``) from the runs (2M with "perturbation", the θ·e^(σξ) runs first; with
        ``ensemble_loss="mean"`` 2dM, parameter by parameter, up then down), their records,
        ``rows`` and ``losses``, and the estimate's ``spread`` (:func:`spread`). The members
        whose runs blew up are left out (``dropped``; see the class)."""
        v = self.vector(values)
        d, dropped = len(self.names), {}
        take = lambda tree, idx: jax.tree.map(lambda a: np.asarray(a)[idx], tree)
        if not gradient:
            rows = jnp.broadcast_to(v, (self.members, d))
            rec, counts, blown = self._forward(rows)
            left, _, dropped = self._survivors(blown, self.members, "members")
            rec, rows = take(rec, left), np.asarray(rows)[left]
            losses, value = self._score(rec)
            g = None
        elif self.estimator == "tangent":
            losses, g, value, rec, counts = self._tangents(v)
            rec = jax.tree.map(np.asarray, rec)
            rows = jnp.broadcast_to(v, (self.members, d))
        else:
            rows = self._rows(v)
            rec, counts, blown = self._forward(rows)
            left, kept, dropped = self._survivors(blown, rows.shape[0], "pairs")
            rec, rows = take(rec, left), np.asarray(rows)[left]
            xi = jnp.asarray(self.directions[kept], self.params.dtype)
            losses, g, value = self._estimate(v, rec, xi)
        rows, losses = np.asarray(rows, np.float64), np.asarray(losses, np.float64)
        grads = None if g is None else np.asarray(g, np.float64)
        mean = None if g is None else dict(zip(self.names, grads.mean(axis=0).tolist()))
        return Evaluation(
            float(value), rec, mean, at_values=not gradient or self.estimator == "tangent",
            lists=list_sizes(self._nb1), losses=losses, rows=rows, grads=grads,
            spread={} if g is None else spread(losses, grads, rows, self.names), **counts,
            dropped=dropped,
        )  # fmt: skip

    # -- the last evaluation's outputs, for callers of values / value / value_and_grad -----
    def _keep(self, ev: Evaluation) -> Evaluation:
        self.last = ev
        return ev

    def values(self, values=None) -> np.ndarray:
        """The members' own losses [M] at ``values`` (forward only); the objective over
        them (their mean, or the loss of their mean misfit) in ``last_value``."""
        return self._keep(self.evaluate(values, gradient=False)).losses

    def value(self, values=None) -> float:
        """The objective at ``values``: ⟨L⟩, the mean of the members' losses, or with
        ``ensemble_loss="mean"`` the loss of the members' mean misfit."""
        return self._keep(self.evaluate(values, gradient=False)).value

    def value_and_grad(self, values=None):
        """(the objective, {name: estimate of its derivative by name}): :meth:`evaluate`'s
        ``value`` and ``grad``, the evaluation kept in ``last``."""
        ev = self._keep(self.evaluate(values))
        return ev.value, ev.grad

    last_records = property(lambda self: self._last("records"), doc="the last call's records")
    last_value = property(lambda self: self._last("value"), doc="the last call's objective")
    last_losses = property(lambda self: self._last("losses"), doc="the last call's run losses")
    last_rows = property(lambda self: self._last("rows"), doc="the last call's parameter rows")
    last_grads = property(lambda self: self._last("grads"), doc="the members' last estimates")
    last_rebuilds = property(lambda self: self._last("rebuilds"), doc="the last call's rebuilds")
    last_rerun_steps = property(
        lambda self: self._last("rerun_steps") or 0, doc="steps the last call advanced again"
    )

    def _last(self, name):
        return None if self.last is None else getattr(self.last, name)

    def agreeing(self, rtol: float = AGREEING) -> np.ndarray:
        """:func:`agreeing` of the last gradient's runs (``last_rows``, ``last_losses``)."""
        return agreeing(self.last_rows, self.last_losses, rtol)

    def standard_error(self) -> dict:
        """Standard errors over the members of the last ⟨L⟩ and gradient estimates."""
        return standard_error(self.last_losses, self.last_grads, self.names)


def agreeing(rows, losses, rtol: float = AGREEING) -> np.ndarray:
    """The parameter rows [k, d] among a gradient's runs' ``rows`` at which two or more
    members, from their different starts, gave one loss to ``rtol`` (the spread over their
    largest). There the runs forgot their starts and nothing later grew the rounding they
    differ by (measured in the rezoned oil tank by ``benchmarks/studies/start_memory.py``: each
    rezoning puts the members on the same lattice nodes and the viscosity damps what differs
    in their velocities, to rounding within about 2 s), so the loss does not depend on the
    start: the members' standard error is zero from those runs whatever their number."""
    out = []
    for r in np.unique(rows, axis=0):
        at = losses[np.all(rows == r, axis=1)]
        if len(at) > 1 and np.ptp(at) <= rtol * np.max(np.abs(at)):
            out.append(r)
    return np.asarray(out, np.float64).reshape(-1, rows.shape[1])


def standard_error(losses, grads, names) -> dict:
    """Standard errors over the members of ⟨L⟩ (``"loss"``, from the runs' ``losses``) and
    of each gradient estimate (from the members' ``grads`` [M, d]); NaN with one member."""
    se = lambda a: float(np.std(a, ddof=1) / math.sqrt(len(a))) if len(a) > 1 else math.nan
    out = {"loss": se(losses)}
    out.update({n: se(grads[:, i]) for i, n in enumerate(names)})
    return out


def spread(losses, grads, rows, names) -> dict:
    """What a fit's history entry says of a gradient estimate's noise: the losses of the
    runs behind it (``run_losses``; with "perturbation" the θ·e^(σξ) runs first), the
    standard error over the members of each parameter's estimate (``grad_<name>_se``; with
    one member there is none) and the parameter rows at which the members gave one loss
    (``agreeing``: :func:`agreeing`), where there are any."""
    out = {"run_losses": np.asarray(losses, np.float64).tolist()}
    se = standard_error(losses, grads, names)
    out.update({f"grad_{n}_se": se[n] for n in names if math.isfinite(se[n])})
    agree = agreeing(rows, losses)
    if len(agree):  # members that are one run there (forgotten_starts)
        out["agreeing"] = [dict(zip(names, r.tolist())) for r in agree]
    return out
