"""Joint fits: one set of parameters fitted to several references at once.

Each reference has its own tank case (:class:`JointReference`: its frequency ω or ω/ω1, its
amplitude, its parameters, its scene and probes) and its own weight w. The joint loss is
Σ w_r L_r, each L_r the single-record loss of :func:`sphjax.fit.loss_function` (normalised
by that reference's mean square), and its gradient Σ w_r ∇L_r. :meth:`JointPlan.make` makes
every reference's :class:`sphjax.fit.FitPlan` with one record interval (the densest any of
them asks), refusing before any compute what one parameter set cannot fit (references of
different liquids when μ is shared, probes the case lacks, two references at one frequency).

The runs are the members (reference × ensemble start): those of one scene are advanced as
one batch, each member with its own parameters, Δt and step count (the sweeps' machinery:
:func:`sphjax.scan.simulate_members` held past its records for the exact gradient,
:func:`sphjax.driver.run` with ``member_steps`` in chunks for the ensemble's forward runs).
Each iteration's history entry holds every reference's loss (``ref<r>_loss``), the rms of
its misfit [m] (``ref<r>_rms_m``), its gradient (``ref<r>_grad_<name>``) and its share of
the step (``ref<r>_share``: w_r ∇L_r · G / |G|², G = Σ w_r ∇L_r in log-parameters; the
shares sum to 1, a negative one pulls against the step).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, Params, Scene
from .driver import chunk_bound, run, stack_params
from .ensemble import dropped_members, ensemble_mesh, perturbed_states, spread
from .fit import (
    EXACT_STEPS,
    FitOptionError,
    FitOptions,
    FitPlan,
    FitResult,
    _Fit,
    forgotten_starts,
    start,
    undetermined,
)
from .grad import parameter_vector, stable_ratio
from .integrate import prime
from .neighbours import allocate, enlarged, list_sizes
from .objective import Evaluation
from .reference import Reference
from .retry import retry_overflow
from .scan import resolve_member_block, simulate_members
from .state import initial_state
from .tank import ProbeDepths, still_depth
from .theory import omega1

__all__ = [
    "JointReference",
    "JointPlan",
    "JointObjective",
    "JointPart",
    "ReferenceRefused",
    "reference_notes",
    "fit_joint",
]


@dataclasses.dataclass(frozen=True)
class JointReference:
    """One reference of a joint fit and its tank case: the fit's ``scene`` and ``params``
    unless given here (``params``: its own parameters, e.g. another liquid's ρ0 and μ;
    ``scene``: its own scene, e.g. other walls), with ω [rad/s] = ``omega`` or
    ``omega_ratio`` × ω1 of its tank (eq. 1) and the sway ``amplitude`` [m] where given.
    ``weight`` w > 0 of its loss; ``probes``: the case's probes [m from the left wall], which
    must hold the reference's (None: the reference's own); ``label``: how reports name it."""

    reference: Reference
    weight: float = 1.0
    omega: float | None = None
    omega_ratio: float | None = None
    amplitude: float | None = None
    params: Params | None = None
    scene: Scene | None = None
    probes: tuple[float, ...] | None = None
    label: str | None = None


def _name(entry: JointReference, r: int) -> str:
    """How the library's refusals name a reference: its index, label and file."""
    return f"references[{r}] ({entry.label or entry.reference.path})"


def _case(entry: JointReference, scene: Scene, params: Params, spelled: str):
    """(scene, params) of one reference's case."""
    sc = entry.scene or scene
    p = entry.params or params
    if entry.omega is not None and entry.omega_ratio is not None:
        raise ConfigError(f"{spelled}: give omega or omega_ratio, not both")
    for field in ("omega", "omega_ratio", "amplitude", "weight"):
        v = getattr(entry, field)
        if v is not None and not (math.isfinite(float(v)) and float(v) > 0):
            raise ConfigError(f"{spelled}: {field} = {v} must be finite and > 0 (e.g. 1.0)")
    if entry.omega_ratio is not None:
        p = p.replace(omega=float(entry.omega_ratio) * omega1(sc.length, still_depth(sc)))
    elif entry.omega is not None:
        p = p.replace(omega=float(entry.omega))
    if entry.amplitude is not None:
        p = p.replace(amplitude=float(entry.amplitude))
    return sc, p


def _same(a, b) -> bool:
    return bool(np.allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6,
                            atol=0))  # fmt: skip


class ReferenceRefused(ConfigError):
    """A joint fit's reference refused before any compute. ``text``: the message, a format
    string whose ``{0}``, ``{1}``, ... are the references ``indices`` (the refused one first)
    as :meth:`spelled` names them, so that a caller words them its own way (the command
    line's ``--reference PATH@RATIO``)."""

    def __init__(self, text: str, spell: Callable[[int], str], *indices: int):
        self.text, self.indices = text, indices
        super().__init__(self.spelled(spell))

    def spelled(self, spell: Callable[[int], str]) -> str:
        """The message with each reference named by ``spell(index)``."""
        return self.text.format(*(spell(i) for i in self.indices))


def _check_references(entries, cases, names, spell) -> None:
    """Refuse, before any compute, references one parameter set cannot fit: a fitted
    parameter started apart, another liquid where μ is shared, probes the case lacks, or two
    references at one frequency."""
    if "omega" in names:
        raise FitOptionError(
            "{0}: a joint fit's references each keep their own frequency; "
            "fit omega against one reference (e.g. {1})",
            "names",
            names,
            ("names", tuple(n for n in names if n != "omega") or ("mu",)),
        )
    s0, p0 = cases[0]
    for r, (entry, (sc, p)) in enumerate(zip(entries, cases)):
        if "mu" in names and not (_same(p.rho0, p0.rho0) and _same(p.mu, p0.mu)
                                  and sc.viscosity == s0.viscosity):  # fmt: skip
            raise ReferenceRefused(
                f"{{0}}: liquid rho0 = {float(p.rho0):g} kg/m³, mu = {float(p.mu):.4g} Pa s "
                f"differs from {{1}}'s rho0 = {float(p0.rho0):g}, mu = {float(p0.mu):.4g}: a "
                "shared mu fits one liquid; fit each liquid's references apart, or give them "
                "one liquid", spell, r, 0,
            )  # fmt: skip
        for n in names:
            if not _same(getattr(p, n), getattr(p0, n)):
                raise ReferenceRefused(f"{{0}}: starts {n} at {float(getattr(p, n)):.6g}, {{1}} "
                                       f"at {float(getattr(p0, n)):.6g}; a joint fit fits one "
                                       f"{n}: start them alike", spell, r, 0)  # fmt: skip
        _check_probes(entry, sc, spell, r)
        for q in range(r):
            if _same(p.omega, cases[q][1].omega):
                raise ReferenceRefused(
                    f"{{0}}: omega = {float(p.omega):.6g} rad/s repeats {{1}}'s; give each "
                    "reference its own frequency (its own ω/ω1), or join the two "
                    "records' probes into one reference", spell, r, q,
                )  # fmt: skip


def _check_probes(entry: JointReference, scene: Scene, spell, r: int) -> None:
    """Refuse a reference whose probes its case lacks (outside its tank, or not among the
    case's ``probes``)."""
    ref = entry.reference
    for name, x in zip(ref.columns, ref.probe_x):
        if not 0.0 <= float(x) <= scene.length:
            raise ReferenceRefused(
                f"{{0}}: probe column {name!r} at x = {float(x):g} m lies outside its tank "
                f"[0, {scene.length:g}] m; give its distance from the left wall in metres "
                "(map a column with --reference-probes NAME=X)", spell, r,
            )  # fmt: skip
        if entry.probes is not None and not any(abs(float(x) - float(q)) <= 1e-9 * max(
                1.0, abs(q)) for q in entry.probes):  # fmt: skip
            have = ", ".join(f"{float(q):g}" for q in entry.probes)
            raise ReferenceRefused(
                f"{{0}}: probe column {name!r} at x = {float(x):g} m is not among its case's "
                f"probes ({have} m); add {float(x):g} to its probes or drop the column",
                spell, r,
            )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class JointPlan:
    """A joint fit's plan: every reference's :class:`sphjax.fit.FitPlan` (``plans``, each
    of its own case, all with one record interval ``record_every`` and one ``estimator``),
    their ``weights`` and ``labels``. It answers the fit loop as a :class:`FitPlan` does,
    the first reference standing for the others where one value is asked."""

    options: FitOptions
    plans: tuple[FitPlan, ...]
    weights: tuple[float, ...]
    labels: tuple[str, ...]
    estimator: str
    record_every: int

    @classmethod
    def make(cls, scene: Scene, params: Params, entries: Sequence[JointReference],
             options: FitOptions, spell: Callable[[int], str] | None = None):  # fmt: skip
        """The plan, refused (:class:`ConfigError`) before any compute where the references
        cannot be fitted together; ``spell(r)`` names reference r in a refusal (default:
        ``references[r] (label)``)."""
        entries = tuple(entries)
        if not entries:
            raise ConfigError("references: give at least one reference")
        spell = spell or (lambda r: _name(entries[r], r))
        cases = [_case(e, scene, params, spell(r)) for r, e in enumerate(entries)]
        _check_references(entries, cases, options.names, spell)
        est = options.estimator
        if est == "tangent" or options.ensemble_loss == "mean":
            field, value = ("estimator", est) if est == "tangent" else ("ensemble_loss", "mean")
            raise FitOptionError("{0}: a joint fit takes the exact or the perturbation "
                                 "estimator with the members' loss (e.g. {1})", field, value,
                                 ("estimator", "perturbation"))  # fmt: skip
        first = [FitPlan.make(sc, p, e.reference, options) for e, (sc, p) in zip(entries, cases)]
        k = min(p.record_every for p in first)  # every reference as densely as it asks
        if est == "auto":
            longest = max(FitPlan.make(sc, p, e.reference, options, k).n_steps
                          for e, (sc, p) in zip(entries, cases))  # fmt: skip
            est = "exact" if longest <= EXACT_STEPS else "perturbation"
        chosen = dataclasses.replace(options, estimator=est)
        plans = tuple(FitPlan.make(sc, p, e.reference, chosen, k)
                      for e, (sc, p) in zip(entries, cases))  # fmt: skip
        labels = tuple(e.label or e.reference.path for e in entries)
        weights = tuple(float(e.weight) for e in entries)
        return cls(options, plans, weights, labels, est, k)

    names = property(lambda self: self.options.names)
    p0 = property(lambda self: self.plans[0].p0, doc="the fitted parameters' starts")
    mode = property(lambda self: self.plans[0].mode)
    n_steps = property(lambda self: max(p.n_steps for p in self.plans), doc="the longest run")
    dt = property(lambda self: min(p.dt for p in self.plans), doc="the smallest Δt [s]")
    period = property(lambda self: self.plans[0].period)
    times = property(lambda self: self.plans[0].times)
    depth = property(lambda self: self.plans[0].depth)
    reference = property(lambda self: self.plans[0].reference)
    scene = property(lambda self: self.plans[0].scene)
    params = property(lambda self: self.plans[0].params)

    @property
    def chaotic(self) -> bool:
        """Is the exact gradient asked of a run too long for it (chaotic)?"""
        return self.estimator == "exact" and self.n_steps > EXACT_STEPS

    def key(self) -> dict:
        """What a resumed joint fit must share with the one that wrote its checkpoint: each
        reference's plan's key and the weights."""
        return dict(references=[p.key() for p in self.plans], weights=list(self.weights))

    def groups(self) -> list[list[int]]:
        """The references by scene: each group's runs are one batch."""
        out: list[list[int]] = []
        for r, p in enumerate(self.plans):
            for g in out:
                if self.plans[g[0]].scene == p.scene:
                    g.append(r)
                    break
            else:
                out.append([r])
        return out


def reference_notes(plan: JointPlan, losses, rms, grads=None, values=None) -> dict:
    """A history entry's part for each reference r: ``ref<r>_loss``, ``ref<r>_rms_m`` and,
    with the gradients ``grads`` [R, d] at ``values`` [d], ``ref<r>_grad_<name>`` and
    ``ref<r>_share``."""
    out = {}
    for r in range(len(plan.plans)):
        out[f"ref{r}_loss"] = float(losses[r])
        out[f"ref{r}_rms_m"] = float(rms[r])
    if grads is None:
        return out
    w = np.asarray(plan.weights)[:, None]
    logs = w * np.asarray(grads, np.float64) * np.asarray(values, np.float64)[None]  # ∂/∂ln p
    total = logs.sum(axis=0)
    norm = float(total @ total)
    for r, n in ((r, n) for r in range(len(plan.plans)) for n in plan.names):
        out[f"ref{r}_grad_{n}"] = float(grads[r][plan.names.index(n)])
    for r in range(len(plan.plans)):
        out[f"ref{r}_share"] = float(logs[r] @ total / norm) if norm > 0 else math.nan
    return out


def _repeat(tree, b: int):
    """``tree`` (one system's) broadcast to a batch of ``b``."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + jnp.shape(a)), tree)


class JointObjective:
    """The joint loss Σ w_r L_r of a :class:`JointPlan` and its gradient (exact, or the
    perturbation estimate over ``members`` starts per reference), as the fit loop's
    :class:`sphjax.objective.FitObjective`. Each scene's runs (reference × start) are one
    batch (:meth:`JointPlan.groups`); ``mesh`` ("auto", None or a mesh) shares an ensemble's
    batch over devices, ``progress(done, total)`` follows its chunks. An evaluation's
    ``records`` hold each reference's elevation [runs, T_r, P_r] [m] as ``ref<r>``; its
    ``spread`` the per-reference notes (:func:`reference_notes`)."""

    def __init__(self, plan: JointPlan, mesh="auto", progress=None):
        self.plan, self.names, self.dt, self.progress = plan, plan.names, plan.dt, progress
        o = plan.options
        self.exact = plan.estimator == "exact"
        self.members = 1 if self.exact else o.members
        self.groups = plan.groups()
        self.parts = [p.loss() for p in plan.plans]  # (loss, misfit, scale) per reference
        self.cols, self.observe, self.nb = {}, {}, {}
        for g, rs in enumerate(self.groups):
            union = sorted({float(x) for r in rs for x in plan.plans[r].reference.probe_x})
            for r in rs:
                self.cols[r] = [union.index(float(x)) for x in plan.plans[r].reference.probe_x]
            self.observe[g] = ProbeDepths(tuple(union))
            p0 = plan.plans[rs[0]]
            x0 = perturbed_states(p0.scene, p0.params, self.members, o.scale, o.seed).x[0]
            self.nb[g] = allocate(p0.scene, initial_state(p0.scene, p0.params).x if self.exact
                                  else x0)  # fmt: skip
        d = len(self.names)
        xi = np.random.default_rng(o.seed).standard_normal((self.members, d))
        self.directions = xi / np.linalg.norm(xi, axis=1, keepdims=True) * math.sqrt(d)
        runs = 2 * self.members * len(plan.plans)
        self.mesh = None if self.exact else ensemble_mesh(runs, mesh)
        self.block = resolve_member_block("auto")
        self.reruns = 0
        self._programs = {}

    def vector(self, values=None):
        return parameter_vector(self.plan.params, self.names, values)

    def _sliced(self, depth, r: int):
        """Reference r's records of its runs' depths [runs, T, P_union]: its own records
        and probes."""
        n_rec = self.plan.plans[r].n_steps // self.plan.record_every
        return {"depth": depth[:, :n_rec][:, :, np.asarray(self.cols[r])]}

    def _exact_program(self, g: int):
        """``values -> (losses [R_g], (losses, depths [R_g, T, P], overflowed))`` of the
        group's references, one run each, as one batch held past each run's records."""
        rs, k = self.groups[g], self.plan.record_every
        plans = [self.plan.plans[r] for r in rs]
        scene, names, nb, obs = plans[0].scene, self.names, self.nb[g], self.observe[g]
        counts = [p.n_steps // k for p in plans]
        active = None if len(set(counts)) == 1 else jnp.asarray(counts, jnp.int32)
        n_max, remat, block = max(p.n_steps for p in plans), self.plan.options.remat, self.block

        def fn(values):
            ps = [p.params.replace(**{n: values[i] for i, n in enumerate(names)}) for p in plans]
            pb = stack_params(ps)
            sb = jax.tree.map(lambda *a: jnp.stack(a), *[initial_state(scene, p) for p in ps])
            nbb = _repeat(nb, len(ps))
            s = jax.vmap(lambda pp, st, nn: prime(scene, pp, st, nn))(pb, sb, nbb)
            dts = jnp.asarray([p.dt for p in plans], pb.dtype)
            _, nb_out, rec, _ = simulate_members(
                scene, pb, s, nbb, n_steps=n_max, dt=dts, observe=obs, record_every=k,
                batched=True, mesh=None, block=block, active_records=active, remat=remat,
            )  # fmt: skip
            depth = rec["depth"]
            losses = jnp.stack([self.parts[r][0]({"depth": self._sliced(depth[j : j + 1], r)[
                "depth"][0]}) for j, r in enumerate(rs)])  # fmt: skip
            return losses, (losses, depth, jnp.any(nb_out.overflowed))

        return {"value": jax.jit(fn), "forward": jax.jit(jax.jacfwd(fn, has_aux=True)),
                "reverse": jax.jit(jax.jacrev(fn, has_aux=True))}  # fmt: skip

    def _exact(self, g: int, v, how: str):
        """(losses [R_g], gradients [R_g, d] or None, depths, list enlargements) of the
        group's exact runs, re-run with a larger list while they overflow."""

        def attempt():
            if g not in self._programs:
                self._programs[g] = self._exact_program(g)
            out = self._programs[g][how](v)
            if how == "value":
                return None, out[1]
            return out[0], out[1]

        def enlarge(out):
            p = self.plan.plans[self.groups[g][0]]
            self.nb[g] = enlarged(p.scene, initial_state(p.scene, p.params).x, self.nb[g])
            self._programs.pop(g, None)
            self.reruns += 1

        (jac, (losses, depth, _)), tries = retry_overflow(
            attempt, lambda out: bool(out[1][2]), enlarge, where="in a joint fit's runs"
        )
        return np.asarray(losses), None if jac is None else np.asarray(jac), depth, tries

    def _forward(self, g: int, rows):
        """(depths [runs, T, P_union], counts, blown) of the group's forward runs: every
        reference of the group at the parameter rows ``rows`` [n, d] (n a multiple of
        ``members``), from its members' starts, as one batch through :func:`sphjax.driver.run`
        in chunks. A run that blows up is held, the others going on (``on_blowup="hold"``;
        with ``max_blown_share`` 0 it raises), and named in ``blown`` ({run: message}; run
        j of the batch is member j mod ``members``)."""
        rs, o, k = self.groups[g], self.plan.options, self.plan.record_every
        plans = [self.plan.plans[r] for r in rs]
        scene, n = plans[0].scene, rows.shape[0]
        pbs = []
        for p in plans:
            pb = _repeat(p.params, n)
            pbs.append(pb.replace(**{m: rows[:, i] for i, m in enumerate(self.names)}))
        pb = jax.tree.map(lambda *a: jnp.concatenate(a), *pbs)
        starts = [perturbed_states(scene, p.params, self.members, o.scale, o.seed) for p in plans]
        states = jax.tree.map(
            lambda *a: jnp.concatenate(a), *[s for s in starts for _ in range(n // self.members)]
        )
        b = n * len(plans)
        counts = np.repeat([p.n_steps for p in plans], n)
        dt = np.repeat([p.dt for p in plans], n)
        shard = self.mesh if self.mesh is not None and b % self.mesh.size == 0 else None
        per = b // (1 if shard is None else shard.size)
        block = self.block if self.block is not None and per % self.block == 0 else None
        res = run(
            scene, pb, n_steps=int(counts.max()), dt=dt, allow_unstable_dt=True,
            observe=self.observe[g], record_every=k, state=states, neighbours=_repeat(
                self.nb[g], b), chunk_steps=chunk_bound(scene.n_particles, k, b), mesh=shard,
            member_block=block, allow_unstable=o.allow_unstable, progress=self.progress,
            member_steps=None if len(set(counts)) == 1 else counts,
            on_blowup="hold" if o.max_blown_share > 0 else "raise",
        )  # fmt: skip
        if res.n_retries:  # later calls start from the enlarged list
            self.reruns += res.n_retries
            one = jax.tree.map(lambda a: a[0], res.neighbours)
            self.nb[g] = allocate(scene, starts[0].x[0], **list_sizes(one))
        return np.asarray(res.records["depth"]), dict(
            reruns=int(res.n_retries), rerun_steps=int(res.rerun_steps),
            rebuilds=int(res.n_rebuilds)), res.blown  # fmt: skip

    def _rms(self, r: int, eta) -> float:
        """The rms [m] of reference r's misfit over its runs' elevations ``eta``."""
        misfit = self.parts[r][1]
        return float(np.sqrt(np.mean([np.mean(np.asarray(misfit(jnp.asarray(e))) ** 2)
                                      for e in eta])))  # fmt: skip

    def _evaluation(self, v, per_ref, ref_grads, etas, counts, extra=(), **kw) -> Evaluation:
        """The joint evaluation of the references' losses ``per_ref`` [R] and gradients
        [R, d] (None: a forward evaluation); ``kw`` the ensemble's runs' fields."""
        w, names = np.asarray(self.plan.weights), self.names
        rms = [self._rms(r, etas[r]) for r in range(len(per_ref))]
        notes = reference_notes(self.plan, per_ref, rms, ref_grads, np.asarray(v, np.float64))
        notes.update(dict(extra))
        grad = None if ref_grads is None else dict(zip(names, (w @ ref_grads).tolist()))
        records = {f"ref{r}": etas[r] for r in range(len(per_ref))}
        return Evaluation(float(w @ per_ref), records, grad, spread=notes, **counts, **kw)

    def _evaluate_exact(self, v, gradient: bool) -> Evaluation:
        how = self.plan.mode if gradient else "value"
        n, d = len(self.plan.plans), len(self.names)
        losses, grads, etas, reruns = np.zeros(n), np.zeros((n, d)), {}, 0
        for g, rs in enumerate(self.groups):
            lo, jac, depth, tries = self._exact(g, v, how)
            reruns += tries
            for j, r in enumerate(rs):
                losses[r] = lo[j]
                if jac is not None:
                    grads[r] = jac[j]
                eta = self._sliced(np.asarray(depth)[j : j + 1], r)["depth"]
                etas[r] = eta - self.plan.plans[r].depth
        return self._evaluation(v, losses, grads if gradient else None, etas,
                                dict(reruns=reruns))  # fmt: skip

    def _evaluate_ensemble(self, v, gradient: bool) -> Evaluation:
        m, d, sigma, xi = self.members, len(self.names), self.plan.options.sigma, self.directions
        vv = np.asarray(v, np.float64)
        steps = np.concatenate([sigma * xi, -sigma * xi])
        rows = vv[None] * np.exp(steps) if gradient else np.broadcast_to(vv, (m, d))
        n_runs, runs, etas, blown, first = rows.shape[0], {}, {}, {}, 0
        counts = dict(reruns=0, rerun_steps=0, rebuilds=0)
        for g, rs in enumerate(self.groups):
            depth, c, out = self._forward(g, jnp.asarray(rows, self.plan.params.dtype))
            counts = {key: counts[key] + c[key] for key in counts}
            blown.update({first + j: why for j, why in out.items()})  # j mod m: its member
            first += depth.shape[0]
            for j, r in enumerate(rs):
                rec = self._sliced(depth[j * n_runs : (j + 1) * n_runs], r)
                loss = jax.vmap(self.parts[r][0])({"depth": jnp.asarray(rec["depth"])})
                runs[r] = np.asarray(loss, np.float64)
                etas[r] = rec["depth"] - self.plan.plans[r].depth
        n, what = len(self.plan.plans), "pairs" if gradient else "members"
        dropped = dropped_members(blown, m, self.plan.options.max_blown_share, what)
        kept = np.asarray([i for i in range(m) if i not in dropped], np.int64)
        left = np.asarray([j for j in range(n_runs) if j % m not in dropped], np.int64)
        runs, etas = {r: runs[r][left] for r in runs}, {r: etas[r][left] for r in etas}
        rows, xi, m = rows[left], xi[kept], len(kept)  # the members left alone
        losses = np.array([runs[r].mean() for r in range(n)])
        w = np.asarray(self.plan.weights)
        joint = sum(w[r] * runs[r] for r in range(n))  # each run's joint loss
        if not gradient:
            return self._evaluation(v, losses, None, etas, counts, losses=joint, rows=rows,
                                    dropped=dropped)  # fmt: skip
        per = np.stack(
            [((runs[r][:m] - runs[r][m:]) / (2 * sigma))[:, None] * xi / vv[None] for r in range(n)]
        )  # fmt: skip  [R, M, d]: each member's estimate
        members = np.tensordot(w, per, axes=1)  # [M, d]: the joint estimate's members
        extra = spread(joint, members, rows, self.names)
        return self._evaluation(
            v,
            losses,
            per.mean(axis=1),
            etas,
            counts,
            extra,
            at_values=False,
            losses=joint,
            rows=rows,
            grads=members,
            dropped=dropped,
        )

    def evaluate(self, values=None, gradient: bool = True) -> Evaluation:
        """The joint loss at ``values`` and, with ``gradient``, its gradient (the exact
        one by the plan's mode, or the ensemble's estimate): the protocol's evaluation."""
        v = self.vector(values)
        return self._evaluate_exact(v, gradient) if self.exact else self._evaluate_ensemble(
            v, gradient)  # fmt: skip

    def check_stable(self, values=None) -> float:
        """The largest ratio Δt / stable step over every reference's runs at ``values``."""
        v = np.asarray(self.vector(values), np.float64)
        sigma = self.plan.options.sigma
        rows = [v] if self.exact else [v * np.exp(s * sigma * x) for x in self.directions
                                       for s in (1, -1)]  # fmt: skip
        return max(stable_ratio(p.scene, p.params, self.names, jnp.asarray(r, p.params.dtype),
                                p.dt) for p in self.plan.plans for r in rows)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class JointPart:
    """One reference of a finished joint fit: its ``label``, ``weight``, ω [rad/s],
    ``reference``; its loss and the rms [m] of its misfit at the start (``loss_initial``,
    ``rms_initial``: the first iteration's runs, which an ensemble takes at θ·e^(±σξ)) and
    at the fitted values; ``t`` [T] and ``fitted``/``first`` [T, P]: its first run's
    elevation [m] at its probes with the fitted and the starting values; its ``period``."""

    label: str
    weight: float
    omega: float
    reference: Reference
    loss_initial: float
    loss: float
    rms_initial: float
    rms: float
    t: np.ndarray
    fitted: np.ndarray
    first: np.ndarray
    period: float


class _JointFit(_Fit):
    """The fit loop of a :class:`JointPlan`: the start's series of every reference, and a
    result that holds each reference's part."""

    def series(self, ev: Evaluation) -> np.ndarray:
        """The first run's elevation of each reference [R, T, P] (NaN-padded)."""
        etas = [np.asarray(ev.records[f"ref{r}"][0]) for r in range(len(self.plan.plans))]
        out = np.full((len(etas), max(e.shape[0] for e in etas), max(e.shape[1] for e in etas)),
                      np.nan)  # fmt: skip
        for r, e in enumerate(etas):
            out[r, : e.shape[0], : e.shape[1]] = e
        return out

    def _parts(self, ev: Evaluation, first) -> tuple[JointPart, ...]:
        plan, h0, out = self.plan, self.kept.history[0], []
        for r, p in enumerate(plan.plans):
            fitted = np.asarray(ev.records[f"ref{r}"][0])
            out.append(JointPart(
                plan.labels[r], plan.weights[r], float(p.params.omega), p.reference,
                h0[f"ref{r}_loss"], ev.spread[f"ref{r}_loss"], h0[f"ref{r}_rms_m"],
                ev.spread[f"ref{r}_rms_m"], p.times[: fitted.shape[0]], fitted,
                first[r, : fitted.shape[0], : fitted.shape[1]], p.period,
            ))  # fmt: skip
        return tuple(out)

    def finish(self, t0: float) -> FitResult:
        """The result at the fitted values (the last iterate, or the mean of the last
        ``average_last``): the joint loss, the rms over the references (their mean squares
        weighted by w), each reference's part, and the final history entry."""
        plan, k, o, names = self.plan, self.kept, self.plan.options, self.plan.names
        last, averaged, values, ev = self.final()
        parts = self._parts(ev, np.asarray(k.first))
        w = np.asarray(plan.weights)
        rms = float(np.sqrt(w @ np.square([q.rms for q in parts]) / w.sum()))
        p0 = parts[0]
        return FitResult(
            names=names, values=dict(zip(names, values.tolist())),
            initial=dict(zip(names, plan.p0.tolist())), history=k.history, loss=ev.value,
            rms=rms, reference=p0.reference, t=p0.t, fitted=p0.fitted, first=p0.first,
            period=p0.period, fit_from=o.fit_from, wall_time=time.perf_counter() - t0,
            dt=plan.dt, n_steps=plan.n_steps, estimator=plan.estimator,
            members=ev.records["ref0"].shape[0], averaged=averaged,
            last=dict(zip(names, last.tolist())), parts=parts,
            warnings=undetermined(k.history, names) + forgotten_starts(k.history, names),
        )  # fmt: skip


def fit_joint(
    scene: Scene,
    params: Params,
    references: Sequence[JointReference],
    options: FitOptions,
    *,
    log: Callable[[dict], None] | None = None,
    run_progress: Callable[[int, int], None] | None = None,
    mesh="auto",
    checkpoint=None,
    resume: bool = False,
    spell: Callable[[int], str] | None = None,
) -> FitResult:
    """Fit ``options.names`` to all ``references`` at once (the joint loss Σ w_r L_r;
    :func:`sphjax.calibration.calibrate` documents the settings and the other arguments):
    the plan (:meth:`JointPlan.make`, refused before any compute; ``spell`` names a
    reference in a refusal), then the fit loop over :class:`JointObjective`."""
    t0 = time.perf_counter()
    plan = JointPlan.make(scene, params, references, options, spell)
    key = plan.key()
    opt, kept = start(options, key, checkpoint, resume)
    objective = JointObjective(plan, mesh, run_progress)
    loop = _JointFit(plan, objective, opt, kept, key=key, misfit=None, log=log,
                     checkpoint=checkpoint)  # fmt: skip
    loop.iterate()
    return loop.finish(t0)
