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

from .checkpoint import Checkpoint
from .checkpoint import load as _load_checkpoint
from .checkpoint import save as _save_checkpoint
from .checks import check_run
from .config import ConfigError, Params, Scene, batch_size
from .forensics import diagnose as _diagnose
from .forensics import locate as _locate
from .integrate import stable_dt
from .neighbours import Neighbours, allocate, enlarged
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

MAX_ENLARGEMENTS = 8  # list enlargements (×1.5 each) within one chunk before giving up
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


class SimulationError(RuntimeError):
    """A run that blew up. ``result`` holds what was recorded before."""

    def __init__(self, message, result=None):
        super().__init__(message)
        self.result = result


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
    ``snapshot``).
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
    """
    t0, compiled0 = time.perf_counter(), _COMPILE_SECONDS[0]
    b = batch_size(params)
    check_run(scene, params, allow_unstable=allow_unstable)
    n_steps, dt_np = choose_dt(scene, params, t_end, n_steps, dt, dt_factor, allow_unstable_dt)
    if n_steps <= 0:
        raise ConfigError(f"n_steps={n_steps} must be > 0")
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
    dt_arr = jnp.asarray(dt_np, dtype=params.dtype)
    advance = chunk_runner(b, mesh, member_block)

    if state is None:
        state = (
            jax.vmap(lambda p: initial_state(scene, p))(params)
            if b
            else initial_state(scene, params)
        )

    def broadcast(n):
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), n) if b else n

    nb = neighbours if neighbours is not None else broadcast(allocate(scene, _first(state.x, b)))

    enlargements, reruns, longest = [0], [0], [0]

    def primed(state, nb):
        """Rates at the chunk start, with a list large enough for them (enlarged if not)."""
        while True:
            s, checked = prime_jit(scene, params, state, nb, b is not None)
            if not bool(jnp.any(checked.overflowed)):
                return s, nb
            enlargements[0] += 1
            nb = broadcast(enlarged(scene, _first(state.x, b), checked))

    records, snaps, done, rebuilds = [], [], 0, 0
    if resume is not None:
        ck = _load_checkpoint(resume, scene, params, n_steps, record_every, b)
        state, nb, done, rebuilds = ck.state, ck.nbrs, ck.done, ck.rebuilds
        reruns[0], longest[0] = ck.rerun_steps, ck.longest_chunk
        if ck.records:
            records.append(ck.records)
        if ck.snapshots:
            snaps.append(ck.snapshots)
    else:
        state, nb = primed(state, nb)

    def result():
        return RunResult(
            state=state,
            neighbours=nb,
            records=_concat(records, b),
            dt=np.asarray(dt_np),
            n_steps=done,
            wall_time=time.perf_counter() - t0,
            n_rebuilds=rebuilds,
            n_retries=enlargements[0],
            snapshots=_concat(snaps, None),
            rerun_steps=reruns[0],
            longest_chunk=longest[0],
            compile_time=_COMPILE_SECONDS[0] - compiled0,
        )

    per_chunk = max(record_every, (chunk_steps // record_every) * record_every)
    n_chunks = 0
    while done < n_steps:
        k = min(per_chunk, n_steps - done)
        if snapshot_every is not None:  # a chunk ends at the next snapshot
            k = min(k, snapshot_every - done % snapshot_every)
        if k % record_every:
            k -= k % record_every
        if k == 0:  # a tail shorter than one record interval
            k = n_steps - done
            rec_every = k
        else:
            rec_every = record_every
        tries = 0
        while True:
            out = advance(
                scene,
                params,
                state,
                nb,
                n_steps=k,
                dt=dt_arr,
                observe=observe,
                record_every=rec_every,
                batched=b is not None,
            )
            new_state, new_nb, rec, count = _gathered(out)
            if not bool(jnp.any(new_nb.overflowed)):
                break
            tries += 1
            reruns[0] += k
            if tries > MAX_ENLARGEMENTS:
                raise SimulationError(
                    f"blow-up: neighbour overflow between steps {done} and {done + k} not "
                    f"cured by {MAX_ENLARGEMENTS} enlargements of the lists (particles "
                    f"clustering); the result holds the run up to step {done}",
                    result(),
                )
            enlargements[0] += 1
            # Sized from what the overflowed run needed (its lists' longest and fullest).
            nb = broadcast(enlarged(scene, _first(state.x, b), new_nb))
            state, nb = primed(state, nb)
        problem = _diagnose(scene, new_state, f"between steps {done} and {done + k}", b)
        if problem:
            reruns[0] += k
            problem = _locate(scene, params, state, nb, dt_arr, k, done, b) or problem
            raise SimulationError(
                problem + f"; the result holds the run up to step {done}", result()
            )
        state, nb = new_state, new_nb
        if rec_every == record_every:
            records.append(jax.device_get(rec))
        rebuilds += int(count)
        done += k
        longest[0] = max(longest[0], k)
        at_snapshot = snapshot_every is None or done % snapshot_every == 0 or done == n_steps
        if snapshot is not None and at_snapshot:
            snaps.append(jax.tree.map(lambda a: np.asarray(a)[None], snapshot(state, nb)))
        n_chunks += 1
        due = checkpoint is not None and (n_chunks % checkpoint_every == 0 or done == n_steps)
        if due and jax.process_index() == 0:  # one writer when several processes run
            ck = Checkpoint(
                n_steps=n_steps,
                record_every=record_every,
                batch=b,
                done=done,
                rebuilds=rebuilds,
                state=state,
                nbrs=nb,
                records=_concat(records, b),
                snapshots=_concat(snaps, None),
                rerun_steps=reruns[0],
                longest_chunk=longest[0],
            )
            _save_checkpoint(checkpoint, scene, params, ck)
        if progress is not None:
            progress(done, n_steps)
    return result()


def _gathered(tree):
    """Outputs of a program that spans several processes' devices (``jax.distributed``),
    gathered whole on every process as numpy: the driver's reads (overflow, blow-up, records)
    and the next chunk's inputs are then the same on every process. In one process, or for
    arrays a process holds whole, nothing is copied."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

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
