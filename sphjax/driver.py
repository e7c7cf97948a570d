"""The run driver: :func:`run` chooses Δt, builds the lists, advances the scan of
:mod:`sphjax.scan` in chunks, checks overflow between chunks (an overflowed chunk is re-run
with larger lists, never continued), checks for blow-up, writes checkpoints and returns numpy
records. :func:`simulate` and :func:`stack_params` are the scan's, re-exported.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from .checkpoint import Checkpoint
from .checkpoint import load as _load_checkpoint
from .checkpoint import save as _save_checkpoint
from .checks import check_run
from .config import ConfigError, Params, Scene, batch_size
from .forensics import diagnose as _diagnose
from .forensics import diagnose_members as _diagnose_members
from .forensics import locate as _locate
from .integrate import stable_dt
from .neighbours import Neighbours, allocate, enlarged
from .retry import MAX_ENLARGEMENTS as MAX_ENLARGEMENTS
from .retry import SimulationError, retry_overflow
from .scan import RECORD_GROUPING as RECORD_GROUPING
from .scan import (
    Observe,
    chunk_runner,
    prime_jit,
    simulate,
    simulate_jit,
    simulate_members,
    stack_params,
)
from .state import State, initial_state

# The scan's programs under the names that tests and benchmarks reach through this module.
_prime, _simulate_jit, _simulate_members = prime_jit, simulate_jit, simulate_members

__all__ = [
    "simulate",
    "run",
    "RunResult",
    "SimulationError",
    "stack_params",
    "batch_size",
    "chunk_bound",
]

# The most particle-steps (particles × members × steps) one chunk of :func:`run` advances:
# about 20-60 s of one core at 0.5-1.5M particle-steps per CPU-second. A chunk is the unit
# that an overflow or a blow-up re-runs and after which a checkpoint is written, so this
# bounds the work a long run can repeat. It is a step count, not a wall time, so that the
# chunks (and the compiled programs, the resumed runs and the re-runs that locate a
# blow-up) are the same on every machine and in every run.
CHUNK_PARTICLE_STEPS = 30_000_000


def chunk_bound(n_particles: int, record_every: int, members: int | None = None) -> int:
    """The longest chunk [steps] within :data:`CHUNK_PARTICLE_STEPS`, a whole number of
    records (one record at least)."""
    k = CHUNK_PARTICLE_STEPS // (n_particles * (members or 1))
    return max(record_every, (k // record_every) * record_every)


_COMPILE_SECONDS = [0.0]  # tracing, lowering and XLA compilation in this process so far


def _on_duration(event: str, duration: float, **_) -> None:
    if event.startswith("/jax/core/compile/"):
        _COMPILE_SECONDS[0] += duration


jax.monitoring.register_event_duration_secs_listener(_on_duration)


@dataclasses.dataclass
class RunResult:
    """What :func:`run` returns. Arrays are numpy; a batch has a leading member axis.

    state: final :class:`State`; neighbours: final lists; records: observables stacked over
    records (``records["t"]`` the record times [s]); dt: step [s]; n_steps: steps taken;
    wall_time: seconds (compile included); n_rebuilds: neighbour rebuilds; n_retries: times the
    lists were enlarged after an overflow (the chunk concerned is re-run); rerun_steps: steps
    advanced again (overflowed chunks re-run, and the re-run that locates a blow-up);
    longest_chunk: the most steps one chunk advanced; compile_time: seconds of wall_time spent
    tracing and compiling (JAX's compile events during the run); snapshots: what
    ``snapshot`` returned every ``snapshot_every`` steps, stacked on axis 0 (empty without
    ``snapshot``); member_steps: the steps each member took when ``run`` was given them or
    held members that blew up (``on_blowup="hold"``; else None: every member took
    ``n_steps``); blown: {member: the blow-up's message} of the members held after a
    blow-up (``on_blowup="hold"``; their ``member_steps`` the step they were held at).
    """

    state: State
    neighbours: Neighbours
    records: dict
    dt: np.ndarray
    n_steps: int
    wall_time: float
    n_rebuilds: int
    n_retries: int
    snapshots: dict = dataclasses.field(default_factory=dict)
    rerun_steps: int = 0
    longest_chunk: int = 0
    compile_time: float = 0.0
    member_steps: np.ndarray | None = None
    blown: dict = dataclasses.field(default_factory=dict)

    @property
    def rerun_share(self) -> float:
        """Steps advanced again as a share of all steps advanced (0 when nothing re-ran)."""
        total = self.n_steps + self.rerun_steps
        return self.rerun_steps / total if total else 0.0


def _concrete(x) -> np.ndarray:
    return np.asarray(jax.device_get(x))


def choose_dt(
    scene: Scene,
    params: Params,
    t_end=None,
    n_steps=None,
    dt=None,
    dt_factor=1.0,
    allow_unstable_dt=False,
):
    """Host-side choice of (n_steps, dt[member]) from an end time or a step count.

    With ``t_end`` each member gets dt = t_end / n_steps with the smallest common n_steps that
    keeps every member within its stable step (:func:`sphjax.integrate.stable_dt`) times
    ``dt_factor``. An explicit ``dt`` beyond the stable step is refused unless
    ``allow_unstable_dt``.
    """
    limit = _concrete(stable_dt(scene, params))
    if not (0 < dt_factor <= 1.0) and not allow_unstable_dt:
        raise ConfigError(f"dt_factor={dt_factor} must be in (0, 1] (1 = the stability limit)")
    if dt is not None:
        dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), limit.shape)
        if np.any(dt <= 0):
            raise ConfigError(f"dt={dt} must be > 0 [s]")
        if np.any(dt > limit * (1 + 1e-6)) and not allow_unstable_dt:
            raise ConfigError(
                f"dt={dt} s exceeds the stable step {limit} s (acoustic, viscous and force "
                "limits, see sphjax.integrate.dt_limits); lower dt or pass allow_unstable_dt"
            )
        if n_steps is None:
            if t_end is None:
                raise ConfigError("give t_end or n_steps")
            n_steps = int(math.ceil(float(np.max(np.asarray(t_end) / dt)) - 1e-9))
        return int(n_steps), dt
    target = limit * dt_factor
    if n_steps is None:
        if t_end is None:
            raise ConfigError("give t_end or n_steps")
        t_end = np.broadcast_to(np.asarray(t_end, dtype=np.float64), limit.shape)
        if np.any(t_end <= 0):
            raise ConfigError(f"t_end={t_end} must be > 0 [s]")
        n_steps = int(math.ceil(float(np.max(t_end / target)) - 1e-9))
        return n_steps, t_end / n_steps
    return int(n_steps), target


def run(
    scene: Scene,
    params: Params,
    *,
    t_end=None,
    n_steps: int | None = None,
    dt=None,
    dt_factor: float = 1.0,
    allow_unstable_dt: bool = False,
    observe: Observe | None = None,
    record_every: int | None = None,
    state: State | None = None,
    neighbours: Neighbours | None = None,
    chunk_steps: int = 2000,
    progress: Callable[[int, int], None] | None = None,
    checkpoint=None,
    checkpoint_every: int = 1,
    resume=None,
    allow_unstable: bool = False,
    snapshot: Callable[[State, Neighbours], dict] | None = None,
    snapshot_every: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    member_block: int | None = None,
    member_steps=None,
    on_blowup: str = "raise",
) -> RunResult:
    """Run ``scene`` with ``params`` (one set, or a batch from :func:`stack_params`).

    Give the duration as ``t_end`` [s] (per member in a batch: each gets its own dt so that
    all finish in the same number of steps) or as ``n_steps``. Every ``record_every`` steps
    (default: once per chunk) ``observe(scene, params, state)`` and ``t`` are recorded. To
    continue a run, pass its final ``state`` and ``neighbours`` (reusing the list avoids a
    recompile).

    ``checkpoint``: a path written (atomically) every ``checkpoint_every`` chunks with all
    that a resume needs. ``resume``: such a path; the run continues from it and, given the same
    scene, parameters, duration and observables, ends bit for bit as the uninterrupted run.
    ``chunk_steps`` bounds the steps of one compiled chunk: overflow and blow-up checks and
    checkpoints come between chunks, and an overflowed chunk is re-run (``RunResult.
    rerun_steps``). ``snapshot(state, neighbours)``: called on the host every
    ``snapshot_every`` steps (a multiple of ``record_every``; default: after every chunk),
    chunks ending there too; its dicts of arrays are stacked into ``RunResult.snapshots``
    and kept in checkpoints.
    A blow-up raises :class:`SimulationError` whose ``result`` holds the records before it.
    Scenes that cannot be stable (:func:`sphjax.checks.check_run`) are refused unless
    ``allow_unstable``.
    ``mesh`` (a batch only): a one-axis :class:`jax.sharding.Mesh`; the members are sharded
    over its devices (the batch size a multiple of ``mesh.size``), each device advancing its
    own with its own rebuild decision. ``member_block``: members vmapped together on a device,
    the blocks one after another in the same program (default: all of a device's members);
    smaller blocks keep a large system's working set in cache.
    ``member_steps`` (a batch only): the steps each member takes, one per member (each a
    multiple of ``record_every`` and at most the run's ``n_steps``); a member that has taken
    its steps is held, and its later records are NaN. In blocks of one a held member costs
    nothing, so members of different durations need not all take the longest one's steps.
    ``on_blowup`` (a batch only): ``"raise"`` (default) raises :class:`SimulationError` at
    the first blow-up of any member; ``"hold"`` holds a member that blew up instead, as a
    member that has taken its ``member_steps`` is held: the chunk where it blew up is re-run
    from its start with that member kept at the chunk's start (its last sane state, its
    records from there NaN; ``RunResult.blown`` names it and the blow-up, ``member_steps``
    the step it was held at), and the other members go on. A held member's state never
    reaches the others: its lists' overflow and sizes are its carry's, and in blocks of one
    (the CPU default of the ensembles) the others' records are bit for bit those of a batch
    without it; in a vmapped block it is still stepped from its held state, its results
    discarded, and shares the block's rebuild decision (the others the same to rounding).
    A blown member that also overflowed its list is held, its list not enlarged (a
    clustering member's list is no size for the others). Not with ``checkpoint`` or
    ``resume``.
    """
    t0, compiled0 = time.perf_counter(), _COMPILE_SECONDS[0]
    b = batch_size(params)
    check_run(scene, params, allow_unstable=allow_unstable)
    plan = RunPlan.make(
        scene,
        params,
        t_end=t_end,
        n_steps=n_steps,
        dt=dt,
        dt_factor=dt_factor,
        allow_unstable_dt=allow_unstable_dt,
        record_every=record_every,
        chunk_steps=chunk_steps,
        snapshot_every=snapshot_every,
        checkpoint_every=checkpoint_every,
        member_steps=member_steps,
        on_blowup=on_blowup,
    )
    if plan.hold and (checkpoint is not None or resume is not None):
        raise ConfigError("on_blowup='hold' writes no checkpoint and resumes none: drop one")
    advance = chunk_runner(b, mesh, member_block)
    driver = _Driver(scene, params, plan, observe, advance, t0=t0, compiled0=compiled0)
    if resume is not None:
        driver.resume(resume)
    else:
        driver.start(state, neighbours)
    while driver.done < plan.n_steps:
        k, rec_every = plan.chunk(driver.done)
        new_state, new_nb, rec, count = driver.advance_chunk(k, rec_every)
        driver.check(new_state, k)
        driver.accept(k, rec_every, new_state, new_nb, rec, count)
        if snapshot is not None and plan.snapshot_due(driver.done):
            taken = snapshot(driver.state, driver.nb)
            driver.snapshots.append(jax.tree.map(lambda a: np.asarray(a)[None], taken))
        driver.n_chunks += 1
        due = checkpoint is not None and plan.checkpoint_due(driver.n_chunks, driver.done)
        if due and jax.process_index() == 0:  # one writer when several processes run
            _save_checkpoint(checkpoint, scene, params, driver.checkpoint())
        if progress is not None:
            progress(driver.done, plan.n_steps)
    return driver.result()


def _check_series_covers(scene: Scene, params: Params, duration: float) -> None:
    """Refuse a run longer than its motion's time series (the motion would stop)."""
    if not scene.motion_samples:
        return
    end = np.asarray(params.series_t0) + np.asarray(params.series_dt) * (scene.motion_samples - 1)
    if np.any(duration > end * (1 + 1e-9)):
        raise ConfigError(
            f"the run lasts {duration:.6g} s but its motion series ends at t = {np.min(end):.6g}"
            " s: give a longer series, or a shorter run"
        )


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """How :func:`run` advances: ``n_steps`` steps of ``dt`` [s] (one per member of a batch
    of ``batch`` members; None: one system), a record every ``record_every`` steps, chunks
    of at most ``chunk_steps`` (a whole number of records) that also end at every
    ``snapshot_every``-th step, and a checkpoint every ``checkpoint_every`` chunks and at the
    end."""

    n_steps: int
    dt: np.ndarray
    record_every: int
    chunk_steps: int
    snapshot_every: int | None
    checkpoint_every: int
    batch: int | None
    member_steps: np.ndarray | None = None
    hold: bool = False

    @classmethod
    def make(
        cls,
        scene: Scene,
        params: Params,
        *,
        t_end,
        n_steps,
        dt,
        dt_factor,
        allow_unstable_dt,
        record_every,
        chunk_steps,
        snapshot_every,
        checkpoint_every,
        member_steps=None,
        on_blowup="raise",
    ) -> RunPlan:
        """The plan of :func:`run`'s arguments (refused as :func:`run` documents)."""
        n_steps, dt = choose_dt(scene, params, t_end, n_steps, dt, dt_factor, allow_unstable_dt)
        if n_steps <= 0:
            raise ConfigError(f"n_steps={n_steps} must be > 0")
        _check_series_covers(scene, params, n_steps * np.max(np.asarray(dt)))
        # Without observables, record only t once per chunk so that the run is still chunked
        # (overflow re-runs, blow-up checks and checkpoints happen between chunks).
        record_every = min(n_steps, chunk_steps) if record_every is None else int(record_every)
        if record_every <= 0:
            raise ConfigError(f"record_every={record_every} must be > 0")
        if snapshot_every is not None and (snapshot_every <= 0 or snapshot_every % record_every):
            raise ConfigError(
                f"snapshot_every={snapshot_every} must be a positive multiple of record_every="
                f"{record_every}"
            )
        b = batch_size(params)
        if member_steps is not None:
            member_steps = _checked_member_steps(member_steps, b, n_steps, record_every)
        _check_on_blowup(on_blowup, b, n_steps, record_every)
        return cls(
            n_steps=n_steps,
            dt=dt,
            record_every=record_every,
            chunk_steps=max(record_every, (chunk_steps // record_every) * record_every),
            snapshot_every=snapshot_every,
            checkpoint_every=checkpoint_every,
            batch=b,
            member_steps=member_steps,
            hold=on_blowup == "hold",
        )

    @property
    def batched(self) -> bool:
        return self.batch is not None

    def chunk(self, done: int) -> tuple[int, int]:
        """(steps, record interval) of the chunk after ``done`` steps: at most
        ``chunk_steps``, ending at the next snapshot, a whole number of records. A tail
        shorter than one record interval is a chunk of its own, recorded once at its end (a
        record of another interval, not kept)."""
        k = min(self.chunk_steps, self.n_steps - done)
        if self.snapshot_every is not None:  # a chunk ends at the next snapshot
            k = min(k, self.snapshot_every - done % self.snapshot_every)
        k -= k % self.record_every
        if k == 0:  # a tail shorter than one record interval
            return self.n_steps - done, self.n_steps - done
        return k, self.record_every

    def snapshot_due(self, done: int) -> bool:
        """Is a snapshot taken after ``done`` steps (a chunk's end)?"""
        return (
            self.snapshot_every is None or done % self.snapshot_every == 0 or done == self.n_steps
        )

    def checkpoint_due(self, n_chunks: int, done: int) -> bool:
        """Is a checkpoint written after the ``n_chunks``-th chunk, ``done`` steps in?"""
        return n_chunks % self.checkpoint_every == 0 or done == self.n_steps


ON_BLOWUP = ("raise", "hold")


def _check_on_blowup(on_blowup, b, n_steps, record_every) -> None:
    """Refuse an ``on_blowup`` that is not one of :data:`ON_BLOWUP`, or ``"hold"`` where a
    member cannot be held: one system, or a tail shorter than one record."""
    if on_blowup not in ON_BLOWUP:
        raise ConfigError(f"on_blowup={on_blowup!r} must be one of {ON_BLOWUP}")
    if on_blowup == "raise":
        return
    if b is None:
        raise ConfigError("on_blowup='hold' applies to a batch (params from stack_params)")
    if n_steps % record_every:
        raise ConfigError(
            f"on_blowup='hold' needs n_steps={n_steps} to be a multiple of record_every="
            f"{record_every}: give n_steps={n_steps + record_every - n_steps % record_every}"
        )


def _checked_member_steps(member_steps, b, n_steps, record_every) -> np.ndarray:
    """``member_steps`` as int64 [b], refused (naming the fix) unless each is a whole number
    of records within the run's ``n_steps``."""
    if b is None:
        raise ConfigError("member_steps applies to a batch (params from stack_params)")
    m = np.asarray(member_steps)
    if m.shape != (b,) or not np.issubdtype(m.dtype, np.integer):
        raise ConfigError(f"member_steps={m!r} must be {b} integers, one per member")
    if n_steps % record_every:
        raise ConfigError(
            f"member_steps needs n_steps={n_steps} to be a multiple of record_every="
            f"{record_every}: give n_steps={n_steps + record_every - n_steps % record_every}"
        )
    bad = (m < 0) | (m > n_steps) | (m % record_every != 0)
    if np.any(bad):
        raise ConfigError(
            f"member_steps={m.tolist()}: each must be a multiple of record_every={record_every} "
            f"between 0 and n_steps={n_steps}"
        )
    return m.astype(np.int64)


class _Driver:
    """One :func:`run` on the host: its plan, the program that advances a chunk, and the
    carry between chunks: state and lists after ``done`` steps, the records and snapshots
    so far (numpy, one entry per chunk) and the tallies that :class:`RunResult` reports."""

    def __init__(self, scene, params, plan: RunPlan, observe, advance, *, t0, compiled0):
        self.scene, self.params, self.plan = scene, params, plan
        self.observe, self.advance = observe, advance  # advance: a chunk_runner program
        self.dt = jnp.asarray(plan.dt, dtype=params.dtype)
        self.t0, self.compiled0 = t0, compiled0  # the run's start: clock, compile seconds
        self.state: State | None = None
        self.nb: Neighbours | None = None
        self.done = self.rebuilds = self.n_chunks = 0
        self.enlargements = self.rerun_steps = self.longest_chunk = 0
        self.records: list = []
        self.snapshots: list = []
        # the steps each member takes: its member_steps, or where it was held after a blow-up
        steps = plan.member_steps
        if plan.hold and steps is None:
            steps = np.full(plan.batch, plan.n_steps, np.int64)
        self.steps = None if steps is None else np.array(steps, np.int64)
        self.blown: dict[int, str] = {}

    def broadcast(self, nb: Neighbours) -> Neighbours:
        """One system's list, as every member's in a batch."""
        b = self.plan.batch
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), nb) if b else nb

    def primed(self, state: State, nb: Neighbours) -> tuple[State, Neighbours]:
        """Rates at the chunk start, with a list large enough for them (enlarged if not, by
        :func:`sphjax.retry.retry_overflow`)."""
        lists = [nb]

        def enlarge(out):
            self.enlargements += 1
            x = _first(state.x, self.plan.batch)
            lists.append(self.broadcast(enlarged(self.scene, x, out[1])))

        (s, _), _ = retry_overflow(
            lambda: prime_jit(self.scene, self.params, state, lists[-1], self.plan.batched),
            lambda out: bool(jnp.any(out[1].overflowed)), enlarge, where=f"at step {self.done}",
        )  # fmt: skip
        return s, lists[-1]

    def start(self, state: State | None, nb: Neighbours | None) -> None:
        """The carry at the run's start: ``state`` (default: the scene's initial state) with
        its rates evaluated, and ``nb`` (default: lists allocated for it)."""
        scene, params, b = self.scene, self.params, self.plan.batch
        if state is None:
            state = (
                jax.vmap(lambda p: initial_state(scene, p))(params)
                if b
                else initial_state(scene, params)
            )
        if nb is None:
            nb = self.broadcast(allocate(scene, _first(state.x, b)))
        self.state, self.nb = self.primed(state, nb)

    def resume(self, path) -> None:
        """Take the carry and the tallies from the checkpoint at ``path``."""
        plan = self.plan
        ck = _load_checkpoint(
            path, self.scene, self.params, plan.n_steps, plan.record_every, plan.batch
        )
        self.state, self.nb = ck.state, ck.nbrs
        self.done, self.rebuilds = ck.done, ck.rebuilds
        self.rerun_steps, self.longest_chunk = ck.rerun_steps, ck.longest_chunk
        if ck.records:
            self.records.append(ck.records)
        if ck.snapshots:
            self.snapshots.append(ck.snapshots)

    def advance_chunk(self, k: int, record_every: int):
        """(state, nb, records, rebuilds) ``k`` steps after the carry, recorded every
        ``record_every``. A chunk whose lists overflow is re-run from its start with lists
        enlarged to what it needed (the carry takes them, its rates re-evaluated), up to
        :data:`MAX_ENLARGEMENTS` times (:func:`sphjax.retry.retry_overflow`); then
        :class:`sphjax.retry.ListOverflow`, a :class:`SimulationError`."""
        # A chunk of the run's record interval, whole or shorter (before a snapshot, at the
        # end), is advanced by the one program of a full chunk with its first k/record_every
        # records active; others (a tail shorter than a record) by a program of their own.
        plan = self.plan
        own = self.steps is not None
        masked = record_every == plan.record_every and (own or self.advance is simulate_jit)
        full = min(plan.chunk_steps, plan.n_steps - plan.n_steps % record_every)

        def active():
            if not masked:
                return {}
            n = np.int32(k // record_every)
            if own:  # each member's records left, at most the chunk's
                left = (self.steps - self.done) // record_every
                n = np.clip(left, 0, n).astype(np.int32)
            return dict(active_records=n)

        def once():
            out = self.advance(
                self.scene,
                self.params,
                self.state,
                self.nb,
                n_steps=full if masked else k,
                dt=self.dt,
                observe=self.observe,
                record_every=record_every,
                batched=self.plan.batched,
                **active(),
            )
            state, nb, rec, count = _gathered(out)
            if masked and k < full:  # the active records only (on the host: no program)
                m = k // record_every
                cut = (slice(None), slice(0, m)) if plan.batched else slice(0, m)
                rec = jax.tree.map(lambda a, cut=cut: np.asarray(a)[cut], rec)
            return state, nb, rec, count

        def attempt():  # re-run, the members that blew up held, until none does
            out = once()
            while plan.hold and self.hold_blown(out[0], k):
                out = once()
            return out

        def overflowed(out):
            over = bool(jnp.any(out[1].overflowed))
            self.rerun_steps += k if over else 0
            return over

        def enlarge(out):
            self.enlargements += 1
            # Sized from what the overflowed run needed (its lists' longest and fullest).
            nb = self.broadcast(enlarged(self.scene, _first(self.state.x, plan.batch), out[1]))
            self.state, self.nb = self.primed(self.state, nb)

        out, _ = retry_overflow(
            attempt, overflowed, enlarge, where=f"between steps {self.done} and {self.done + k}",
            result=self.result, then=f"; the result holds the run up to step {self.done}",
        )  # fmt: skip
        return out

    def hold_blown(self, state: State, k: int) -> bool:
        """Hold the members still running that have blown up in ``state``, ``k`` steps
        after the carry (from the carry on: their steps end at ``done``, their blow-up in
        ``blown``), counting the chunk as re-run. Whether any was."""
        when = f"between steps {self.done} and {self.done + k}"
        new = _diagnose_members(self.scene, state, when, self.steps > self.done)
        for i, message in new.items():
            self.steps[i] = self.done
            self.blown[i] = message
        self.rerun_steps += k if new else 0
        return bool(new)

    def check(self, state: State, k: int) -> None:
        """Raise :class:`SimulationError` if ``state``, ``k`` steps after the carry, has blown
        up, naming the first bad step (the chunk re-run from the carry to find it). Holding
        blown members (``on_blowup="hold"``), none that still runs is: nothing to check (a
        held member may be bad from the start on)."""
        done, b = self.done, self.plan.batch
        if self.plan.hold:
            return
        problem = _diagnose(self.scene, state, f"between steps {done} and {done + k}", b)
        if problem:
            self.rerun_steps += k
            left = None if self.steps is None else self.steps - done
            located = _locate(
                self.scene, self.params, self.state, self.nb, self.dt, k, done, b, left
            )
            raise SimulationError(
                (located or problem) + f"; the result holds the run up to step {done}",
                self.result(),
            )

    def accept(self, k: int, record_every: int, state, nb, rec, count) -> None:
        """Carry on from a chunk of ``k`` steps that ended sane (its records kept when they
        are of the run's interval)."""
        self.state, self.nb = state, nb
        if record_every == self.plan.record_every:
            rec = jax.device_get(rec)
            if self.steps is not None:  # a held member's records: NaN
                rec = _held_as_nan(rec, self.steps, self.done, record_every)
            self.records.append(rec)
        self.rebuilds += int(count)
        self.done += k
        self.longest_chunk = max(self.longest_chunk, k)

    def result(self) -> RunResult:
        return RunResult(
            state=self.state,
            neighbours=self.nb,
            records=_concat(self.records, self.plan.batch),
            dt=np.asarray(self.plan.dt),
            n_steps=self.done,
            wall_time=time.perf_counter() - self.t0,
            n_rebuilds=self.rebuilds,
            n_retries=self.enlargements,
            snapshots=_concat(self.snapshots, None),
            rerun_steps=self.rerun_steps,
            longest_chunk=self.longest_chunk,
            compile_time=_COMPILE_SECONDS[0] - self.compiled0,
            member_steps=None if self.steps is None else self.steps.copy(),
            blown=dict(self.blown),
        )

    def checkpoint(self) -> Checkpoint:
        plan = self.plan
        return Checkpoint(
            n_steps=plan.n_steps,
            record_every=plan.record_every,
            batch=plan.batch,
            done=self.done,
            rebuilds=self.rebuilds,
            state=self.state,
            nbrs=self.nb,
            records=_concat(self.records, plan.batch),
            snapshots=_concat(self.snapshots, None),
            rerun_steps=self.rerun_steps,
            longest_chunk=self.longest_chunk,
        )


def _held_as_nan(rec, member_steps, done, record_every):
    """Records [B, R, ...] of a chunk from step ``done``, with NaN in the floating records
    each member took after its ``member_steps``."""
    first = (done + record_every * (1 + np.arange(_leading(rec)[1]))) > member_steps[:, None]

    def one(a):
        a = np.asarray(a)
        if not np.issubdtype(a.dtype, np.floating):
            return a
        a = a.copy()
        a[first] = np.nan
        return a

    return jax.tree.map(one, rec)


def _leading(tree):
    return np.shape(jax.tree.leaves(tree)[0])


def _gathered(tree):
    """Outputs of a program that spans several processes' devices (``jax.distributed``),
    gathered whole on every process as numpy: the driver's reads (overflow, blow-up, records)
    and the next chunk's inputs are then the same on every process. In one process, or for
    arrays a process holds whole, nothing is copied."""
    if jax.process_count() == 1:
        return tree

    def one(a):
        if not isinstance(a, jax.Array) or a.is_fully_addressable:
            return a
        if a.is_fully_replicated:
            return np.asarray(a.addressable_data(0))
        return np.asarray(multihost_utils.process_allgather(a, tiled=True))

    return jax.tree.map(one, tree)


def _concat(records, b) -> dict:
    """Records of successive chunks joined along the record axis (axis 1 in a batch)."""
    axis = 1 if b else 0
    return jax.tree.map(lambda *r: np.concatenate(r, axis=axis), *records) if records else {}


def _first(tree, b):
    """Member 0 of a batch (all members share one lattice and one list capacity)."""
    return jax.tree.map(lambda a: a[0], tree) if b else tree
