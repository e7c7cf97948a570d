"""The pure scan: :func:`simulate` advances a system, or a batch of them, a given number of
steps in one ``lax.scan`` and records what is asked; no host checks, so it is jittable,
differentiable and usable under ``jax.vmap``.

With ``batched=True`` it advances a batch (leading axis on params, state, neighbours and dt)
with :func:`sphjax.integrate.step`'s batched step, which takes the neighbour-rebuild decision
once for the batch, outside the vmap. :func:`simulate_members` splits a batch over the devices
of a mesh and into blocks of members; :func:`chunk_runner` picks the program the driver
(:func:`sphjax.run`) advances its chunks with.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from .config import ConfigError, Params, Scene
from .integrate import prime_checked, step
from .motion import ground_acceleration
from .neighbours import Neighbours
from .remat import nested_scan, remat_levels
from .state import State
from .structure import bind

__all__ = [
    "Observe",
    "RECORD_GROUPING",
    "simulate",
    "simulate_jit",
    "simulate_members",
    "chunk_runner",
    "prime_jit",
    "stack_params",
]

Observe = Callable[[Scene, Params, State], Any]
# An observable with a true ``needs_neighbours`` attribute is called as
# ``observe(scene, params, state, neighbours)`` (the loads on the tank: sphjax.loads).


def stack_params(params_list) -> Params:
    """Stack parameter sets into one batched :class:`Params` (leading axis)."""
    return jax.tree.map(lambda *a: jnp.stack(a), *params_list)


# A record of up to this many balanced blocks (n_steps^(1/L) steps) is kept whole in the
# innermost block of reverse mode (its steps' carries stored) rather than nested within
# itself, which costs one forward pass more of the ≈ 6 a nested gradient takes.
RECORD_GROUPING = 8


def _step_fn(scene: Scene, params: Params, dt, batched: bool):
    """The scan body of one step, of one system or of a batch (:func:`sphjax.integrate.step`):
    (state, nb, rebuilds so far) → the same after the step."""

    def one_step(carry, _):
        s, n, count = carry
        s, n, need = step(scene, params, s, n, dt, batched=batched)
        return (s, n, count + need.astype(jnp.int32)), None

    return one_step


def simulate(
    scene: Scene,
    params: Params,
    state: State,
    nb: Neighbours,
    *,
    n_steps: int,
    dt,
    observe: Observe | None = None,
    record_every: int = 1,
    batched: bool = False,
    remat: str | int = "auto",
    between_records: Callable[[Params, State, Neighbours], State] | None = None,
    active_records=None,
):
    """Advance ``n_steps`` steps of size ``dt``; record ``observe`` every ``record_every``.

    Returns (state, nb, records, n_rebuilds). ``records`` is the pytree returned by
    ``observe(scene, params, state)`` plus ``"t"`` (and, for a tank on a structure,
    ``"structure"``: X, X', X'' relative to the ground and the tank's absolute acceleration
    x_g'' + X'' [4]), stacked over the n_steps // record_every
    records (axis 0; axis 1 when batched). ``state`` must have its rates evaluated
    (:func:`sphjax.integrate.prime`). Overflow is data: ``nb.overflowed``.
    ``between_records(params, state, nb) -> state``, of one system (vmapped over a batch), is
    applied
    to the carry after each record is taken (the tangent filters of :mod:`sphjax.ensemble`:
    the identity on values, acting on derivatives only).

    ``active_records`` (a traced int, or None for all): only the first ``active_records``
    records are advanced; the rest leave the carry as it is and record zeros. One program
    of ``n_steps`` then serves every chunk of up to ``n_steps`` steps (the run driver's
    shorter chunks, between snapshots or at the end, compile nothing new). Forward only
    (with ``remat="none"`` or ``"auto"``: the records are not nested).

    ``remat`` is the checkpoint policy of reverse-mode differentiation (it changes nothing
    else: the forward computation is the same for every policy):

    - ``"none"``: every step's intermediates are kept (memory ∝ n_steps × a step's residuals);
    - ``"steps"``: only the carry of each step is kept, a step is recomputed in the backward
      pass (memory ∝ n_steps × the carry; one extra forward pass);
    - ``"auto"`` (default): ``"steps"`` when the carries of all steps fit in
      ``sphjax.grad.AUTO_STEPS_BYTES`` (1 GiB), else ``"nested"``;
    - ``"nested"`` (= 2) or an int L ≥ 2: the run is split into L nested,
      rematerialised scans of ≈ n_steps^(1/L) steps (:func:`sphjax.remat.nested_scan`),
      the innermost block keeping the carry of each of its steps as ``"steps"`` does: memory
      ∝ L n_steps^(1/L) carries, for L extra forward passes. Records are grouped into the
      blocks; a record longer than ``RECORD_GROUPING`` blocks is itself nested (memory
      then ∝ n_records + L record_every^(1/L), for L + 1 extra passes).
    """
    if n_steps % record_every:
        raise ValueError(f"n_steps={n_steps} is not a multiple of record_every={record_every}")
    carry_bytes = sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves((state, nb)))
    levels = remat_levels(remat, n_steps, carry_bytes)

    with_nb = getattr(observe, "needs_neighbours", False)

    def observe_one(p, s, nb):
        out = {"t": s.t}
        if scene.structure:  # the tank's sway follows the structure's state
            p = bind(scene, p, s.structure)
            a_p = s.structure[2] + ground_acceleration(scene, p, s.t)  # the tank's, absolute
            out["structure"] = jnp.concatenate([s.structure, a_p[None]])
        if observe is not None:
            out.update(observe(scene, p, s, nb) if with_nb else observe(scene, p, s))
        return out

    one_step = _step_fn(scene, params, dt, batched)

    def record(s, nb):
        return jax.vmap(observe_one)(params, s, nb) if batched else observe_one(params, s, nb)

    if levels >= 1:  # keep a step's carry, not its intermediates: recompute the step
        one_step = jax.checkpoint(one_step, prevent_cse=False)
    n_records = n_steps // record_every
    # Records up to RECORD_GROUPING × the balanced block length n^(1/L) are grouped into the
    # blocks (the innermost block, one record at least, stores the carry of each of its
    # steps); longer ones are nested within themselves, for one more forward pass.
    long_records = levels >= 2 and record_every > RECORD_GROUPING * n_steps ** (1.0 / levels)
    inner = levels if long_records else 1

    def one_record(carry, _):
        carry, _ = nested_scan(one_step, carry, record_every, inner)
        out = record(carry[0], carry[1])
        if between_records is not None:
            s, n, count = carry
            s = (
                jax.vmap(between_records)(params, s, n)
                if batched
                else between_records(params, s, n)
            )
            carry = (s, n, count)
        return carry, out

    carry = (state, nb, jnp.zeros((), jnp.int32))
    if active_records is not None:
        outer = _masked_records(one_record, carry, n_records, active_records)
    elif inner > 1:  # keep each record's carry (fewer than n^(1 − 1/L) / RECORD_GROUPING)
        outer = jax.lax.scan(jax.checkpoint(one_record, prevent_cse=False), carry, None, n_records)
    else:
        outer = nested_scan(one_record, carry, n_records, levels, unit=record_every)
    (state, nb, count), records = outer
    if batched:  # records stacked as [n_records, B, ...]: put the batch first
        records = jax.tree.map(lambda r: jnp.swapaxes(r, 0, 1), records)
    return state, nb, records, count


def _masked_records(one_record, carry, n_records, active):
    """``lax.scan`` of ``one_record`` over ``n_records`` records, of which only the first
    ``active`` advance the carry (a ``lax.cond``: a skipped record costs nothing); the others
    record zeros. ``active`` may hold one count per member of a batched carry [B]: a member
    past its count keeps its carry and records zeros, selected per member after the record
    is computed for all (no saving: members of a vmapped batch advance together)."""
    shape = jax.eval_shape(lambda c: one_record(c, None)[1], carry)
    zeros = lambda: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shape)
    if jnp.ndim(active) == 1:

        def per_member(c, r):
            (s, n, count), out = one_record(c, None)
            on = r < active  # [B]
            pick = lambda new, old: jnp.where(on.reshape(on.shape + (1,) * (new.ndim - 1)),
                                              new, old)  # fmt: skip
            s, n = jax.tree.map(pick, (s, n), (c[0], c[1]))
            out = jax.tree.map(lambda o: pick(o, jnp.zeros_like(o)), out)
            return (s, n, count), out

        return jax.lax.scan(per_member, carry, jnp.arange(n_records, dtype=jnp.int32))

    def body(c, r):
        skip = lambda c: (c, zeros())
        return jax.lax.cond(r < active, lambda c: one_record(c, None), skip, c)

    return jax.lax.scan(body, carry, jnp.arange(n_records, dtype=jnp.int32))


# simulate compiled, one program per scene, chunk length, observable, record interval and
# batching (the driver's chunks, and the re-runs that locate a blow-up).
simulate_jit = jax.jit(
    simulate, static_argnames=("scene", "n_steps", "observe", "record_every", "batched")
)


@functools.partial(
    jax.jit,
    static_argnames=("scene", "n_steps", "observe", "record_every", "batched", "mesh", "block",
                     "remat", "between_records"),
)  # fmt: skip
def simulate_members(
    scene,
    params,
    state,
    nb,
    *,
    n_steps,
    dt,
    observe,
    record_every,
    batched,
    mesh,
    block,
    active_records=None,
    **extra,
):
    """:func:`simulate` of a batch split over the devices of ``mesh`` (``shard_map`` over its
    one axis: each device advances its own members, with its own rebuild decision and no
    communication) and, on each device, into blocks of ``block`` members that are vmapped
    together, the blocks one after another (``lax.map``) in the same program. Returns what
    ``simulate(batched=True)`` returns, the rebuild count summed over devices and blocks.
    Blocks of one run the unbatched step (no vmap at all: its gathers are the single-system
    ones, and each member rebuilds only when it needs to). ``active_records`` [B] (or None:
    all): the records each member advances in this call, the rest held (a member in a block
    of one skips them at no cost: members can run step counts of their own). ``extra`` goes
    to :func:`simulate` (``remat``, ``between_records``)."""
    assert batched

    def local(params, state, nb, dt, active):
        b = dt.shape[0]
        m = block or b

        def one(args):
            p, s, n, d, a = args
            kw = dict(n_steps=n_steps, observe=observe, record_every=record_every, **extra)
            return simulate(scene, p, s, n, dt=d, batched=m > 1, active_records=a, **kw)

        args = (params, state, nb, dt, active)
        if m == 1:
            s, n, rec, count = jax.lax.map(one, args)
            return s, n, rec, jnp.sum(count)[None]
        if m == b:
            s, n, rec, count = one(args)
            return s, n, rec, count[None]
        split = lambda t: jax.tree.map(lambda a: a.reshape((b // m, m) + a.shape[1:]), t)
        join = lambda t: jax.tree.map(lambda a: a.reshape((b,) + a.shape[2:]), t)
        s, n, rec, count = jax.lax.map(one, split(args))
        return join(s), join(n), join(rec), jnp.sum(count)[None]

    if mesh is not None:
        spec = jax.sharding.PartitionSpec(mesh.axis_names[0])
        local = jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    s, n, rec, count = local(params, state, nb, dt, active_records)
    return s, n, rec, jnp.sum(count)


def resolve_member_block(member_block):
    """Members vmapped together on a device (:func:`simulate_members`' ``block``): ``"auto"``
    → 1 on a CPU backend, where a vmapped step costs more per member than the members one
    after another (docs/sweeps.md: vmapped 0.61-0.85× of sequential, blocks of one
    0.93-1.05×), None (the whole batch vmapped) on others; checks numbers."""
    if member_block == "auto":
        return 1 if jax.default_backend() == "cpu" else None
    if member_block is not None and (
        isinstance(member_block, bool) or not isinstance(member_block, int) or member_block < 1
    ):
        raise ConfigError(f"member_block={member_block!r} must be an integer ≥ 1, None or 'auto'")
    return member_block


def chunk_runner(b: int | None, mesh=None, member_block: int | None = None):
    """The program that advances a chunk of a batch of ``b`` members (None: one system):
    :data:`simulate_jit`, or :func:`simulate_members` split over the devices of ``mesh`` and
    into blocks of ``member_block`` members. Both take :func:`simulate_jit`'s arguments."""
    if mesh is None and member_block is None:
        return simulate_jit
    if b is None:
        raise ConfigError("mesh and member_block apply to a batch (params from stack_params)")
    d = 1 if mesh is None else mesh.size
    if mesh is not None and len(mesh.axis_names) != 1:
        raise ConfigError(f"mesh must have one axis (the members), not {mesh.axis_names}")
    m = member_block or b // d
    if m <= 0 or b % (d * m):
        raise ConfigError(
            f"a batch of {b} members does not split into {d} device(s) × blocks of {m}: pad "
            "the batch (sphjax.sweep pads with copies of its last member)"
        )
    return functools.partial(simulate_members, mesh=mesh, block=member_block)


@functools.partial(jax.jit, static_argnames=("scene", "batched"))
def prime_jit(scene, params, state, nb, batched):
    """:func:`sphjax.integrate.prime_checked` of one system or of a batch, compiled."""
    if batched:
        return jax.vmap(lambda p, s, n: prime_checked(scene, p, s, n))(params, state, nb)
    return prime_checked(scene, params, state, nb)
