"""Neighbour lists: a jax-md Dense list over the fluid, and the ghost bands' capacities.

Layout and policy (measured, see ``benchmarks/`` and ``shared/notes``):

- jax-md ``Dense`` format, [n, K] neighbour indices, padded with n. The force pass gathers
  each particle field as its own [n, K] array, 3× faster than gathering [n, K, 2] vectors.
- The list is built with radius support + skin. We decide on rebuilding ourselves: a rebuild
  is due when some particle has moved more than skin/2 since the last one. jax-md's own
  ``update`` wraps that check in a ``lax.cond`` that under ``jax.vmap`` becomes a select
  running the rebuild for every member at every step; our batched driver takes the decision
  once for the whole batch, outside the vmap, and the jax-md functions we build always rebuild
  when called (``dr_threshold = 0``).
- Overflow (list or cell capacity, or a ghost band) is data: ``Neighbours.overflowed``. The run
  driver checks it between chunks and re-runs an overflowed chunk with larger capacities.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition, space

from .config import Scene
from .walls import band_mask, images

__all__ = ["Neighbours", "allocate", "needs_rebuild", "rebuild", "brute_force_pairs"]


class Neighbours(eqx.Module):
    """The fluid neighbour list and the capacities of the ghost bands.

    nbrs: jax-md ``NeighborList`` ([n, K] indices, reference positions, overflow bits).
    band_capacity: static capacity of each ghost family of ``walls.images(scene)``.
    band_overflow: bool scalar, set once any band had more members than its capacity.
    """

    nbrs: partition.NeighborList
    band_capacity: tuple[int, ...] = eqx.field(static=True)
    band_overflow: jax.Array

    @property
    def idx(self):
        return self.nbrs.idx

    @property
    def overflowed(self):
        """True when the list, its cell list or a ghost band ran out of room."""
        return self.nbrs.did_buffer_overflow | self.band_overflow


CAPACITY_MULTIPLIER = 1.25  # list slots: 1.25 × the largest neighbour count at allocation


def _margin(scene: Scene) -> float:
    return 2.0 * scene.cutoff


def _fns(scene: Scene, capacity_multiplier: float):
    """jax-md functions for a scene, cached per precision mode (jax-md keeps the box as an
    array of the mode it was built in)."""
    return _fns_cached(scene, capacity_multiplier, bool(jax.config.jax_enable_x64))


# jax-md's allocate builds new cell-list closures on every call, and a NeighborList keeps them
# as static fields: two lists of one scene would never share a treedef and every jit taking a
# fresh list would recompile. The closures depend only on the box and the cell size, so the
# first one built for a scene serves all its lists.
_CELL_LIST_FNS: dict = {}


def _canonical(scene: Scene, nbrs):
    key = (scene, bool(jax.config.jax_enable_x64))
    if nbrs.cell_list_fn is None:
        return nbrs
    fn = _CELL_LIST_FNS.setdefault(key, nbrs.cell_list_fn)
    return dataclasses.replace(nbrs, cell_list_fn=fn)


@functools.lru_cache(maxsize=64)
def _fns_cached(scene: Scene, capacity_multiplier: float, x64: bool):
    m = _margin(scene)
    if scene.periodic_x:
        box = np.array([scene.length, scene.height + 2 * m])
        displacement, _ = space.periodic(box)
    else:
        box = np.array([scene.length + 2 * m, scene.height + 2 * m])
        displacement, _ = space.free()
    return partition.neighbor_list(
        displacement,
        box,
        r_cutoff=scene.cutoff,
        dr_threshold=0.0,  # always rebuild when asked: the skin check is ours
        capacity_multiplier=capacity_multiplier,
        format=partition.NeighborListFormat.Dense,
    )


def _shift(scene: Scene, x):
    m = _margin(scene)
    if scene.periodic_x:
        return x + jnp.asarray([0.0, m], x.dtype)
    return x + m


def _band_counts(scene: Scene, x) -> list[int]:
    return [int(jnp.sum(band_mask(scene, im, x[:, 0], x[:, 1]))) for im in images(scene)]


def allocate(
    scene: Scene,
    x,
    *,
    capacity_multiplier: float = CAPACITY_MULTIPLIER,
    band_capacity: tuple[int, ...] | None = None,
) -> Neighbours:
    """Build a list for positions ``x`` [n, 2] on the host (not jittable: sizes are chosen).

    Every slot costs a pair evaluation whether it holds a neighbour or padding, and an
    overflow is never silent (the driver re-runs the chunk with room to spare,
    :func:`enlarged`, at the cost of a recompile): the list holds ``capacity_multiplier`` ×
    the largest neighbour count now (with 1.1, most sloshing test runs overflowed once and
    recompiled); each ghost band 1.1× its population now plus the particles of eight support
    widths of one row (room for a wave running up a wall; a band that is empty now, such as
    the lid's, gets only that).
    """
    fns = _fns(scene, float(capacity_multiplier))
    nbrs = _canonical(scene, fns.allocate(_shift(scene, jnp.asarray(x))))
    if band_capacity is None:
        room = int(np.ceil(scene.support / scene.dx)) * 8
        band_capacity = tuple(int(1.1 * c) + room for c in _band_counts(scene, x))
    return Neighbours(nbrs=nbrs, band_capacity=tuple(band_capacity), band_overflow=jnp.array(False))


def enlarged(scene: Scene, x, old: Neighbours, factor: float = 1.5) -> Neighbours:
    """A fresh list for ``x`` with more room than ``old`` (after an overflow)."""
    need = _band_counts(scene, x)
    caps = tuple(max(int(factor * c), int(factor * n) + 8) for c, n in zip(old.band_capacity, need))
    fns = _fns(scene, CAPACITY_MULTIPLIER)
    extra = int((factor - 1.0) * old.nbrs.max_occupancy) + 4
    nbrs = _canonical(scene, fns.allocate(_shift(scene, jnp.asarray(x)), extra_capacity=extra))
    return Neighbours(nbrs=nbrs, band_capacity=caps, band_overflow=jnp.array(False))


def _wrap_dx(scene: Scene, d):
    if scene.periodic_x:
        dxw = d[..., 0] - scene.length * jnp.round(d[..., 0] / scene.length)
        return d.at[..., 0].set(dxw)
    return d


def needs_rebuild(scene: Scene, x, nb: Neighbours):
    """True when some particle moved more than skin/2 since the list was built."""
    d = _wrap_dx(scene, _shift(scene, x) - nb.nbrs.reference_position)
    half_skin = 0.5 * scene.skin * scene.dx
    return jnp.max(jnp.sum(d * d, axis=-1)) > half_skin * half_skin


def rebuild(scene: Scene, x, nb: Neighbours) -> Neighbours:
    """Rebuild the list for ``x`` at its current capacity (jittable; overflow is recorded)."""
    return eqx.tree_at(lambda n: n.nbrs, nb, nb.nbrs.update(_shift(scene, x)))


def brute_force_pairs(scene: Scene, x) -> set[tuple[int, int]]:
    """All ordered pairs (a, b), a ≠ b, closer than the kernel support (numpy, for tests)."""
    x = np.asarray(x, dtype=np.float64)
    d = x[:, None, :] - x[None, :, :]
    if scene.periodic_x:
        d[..., 0] -= scene.length * np.round(d[..., 0] / scene.length)
    r2 = np.sum(d * d, axis=-1)
    a, b = np.nonzero((r2 < scene.support**2) & ~np.eye(len(x), dtype=bool))
    return set(zip(a.tolist(), b.tolist()))
