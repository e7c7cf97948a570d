"""Neighbour lists: strips of cells sorted in x, and the ghost bands' capacities.

Layout and policy (measured: ``benchmarks/bench_engine.py``):

- A Dense list, [n, K] neighbour indices padded with n. The force pass gathers each particle
  field as its own [n, K] array, 3× faster than gathering [n, K, 2] vectors (measured before
  sphjax had its own list, on jax-md's Dense list: jax-md 0.2.29, jax 0.10.2).
- The list holds, for each particle, every particle of the cutoff circle (support + skin)
  and a few just beyond it, found without a distance test: the domain is cut into
  horizontal strips (``STRIPS_PER_CUTOFF`` per cutoff) and the particles are sorted by
  (strip, x). In a strip whose nearest edge lies dy away, the circle covers
  |x − x_a| < sqrt(r_c² − dy²): one contiguous run of the sorted order, whose ends are found
  by bisection inside a column cell (cells of r_c/2 in x, so a few steps). The list is the
  concatenation of these runs, with the particle itself replaced by the pad. No pair
  distance is computed and nothing is compacted (no prefix sum over candidates, no
  scatter), which is what made jax-md's cell-list build cost 4-23 force evaluations here
  against 0.3-2; the price is ~13 % more slots than the circle holds (the strips' corners),
  paid by each force evaluation.
- jax-md's Dense neighbour list (``jax_md.partition``) is the reference the tests and the
  benchmark compare with; the library does not need it.
- The list is built with radius support + skin. A rebuild is due when some particle has moved
  more than skin/2 since the last one; under ``jax.vmap`` the batched driver takes that
  decision once for the whole batch, outside the vmap.
- Where the pair kernel runs, the run's rebuilds take the compiled cell list instead
  (:func:`sphjax.pairs.rebuild_list`): rows of exactly the particles within the cutoff, in
  cell order, 4-5× faster to build than this one on the oil case's 15 000 particles. This
  build stays the reference, sizes every list (:func:`allocate`, :func:`enlarged`) and runs
  wherever the kernel does not.
- Overflow (list width, a cell's bisection depth, or a ghost band) is data:
  ``Neighbours.overflowed``. The run driver checks it between chunks and re-runs an
  overflowed chunk with larger capacities.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .blocks import in_blocks
from .config import Scene
from .walls import band_mask, images

__all__ = [
    "Neighbours",
    "allocate",
    "list_sizes",
    "needs_rebuild",
    "rebuild",
    "rebuilt",
    "brute_force_pairs",
]

CAPACITY_MULTIPLIER = 1.25  # list slots: 1.25 × the longest list at allocation
STRIPS_PER_CUTOFF = 6  # strip height r_c / 6: slots ≈ 1.13 × the circle's (measured)


class Neighbours(eqx.Module):
    """The fluid neighbour list and the capacities of the ghost bands.

    idx: [n, K] neighbour indices, padded with n.
    reference_position: [n, 2] positions at the last build (for the skin test).
    longest, fullest: int scalars, the longest list and the fullest column cell of every
        build since allocation: the list overflowed if a list needed more than K slots or a
        cell held more particles than ``cell_depth`` bisection steps resolve, and
        :func:`enlarged` sizes a new list from them.
    band_need: int [families], the most members each ghost band of ``walls.images(scene)``
        had in any evaluation since allocation (more than its capacity: it overflowed, and
        :func:`enlarged` grows that band alone).
    cell_depth: static bisection steps within a cell (cells of up to 2**cell_depth − 1).
    band_capacity: static capacity of each ghost family of ``walls.images(scene)``.
    """

    idx: jax.Array
    reference_position: jax.Array
    longest: jax.Array
    fullest: jax.Array
    band_need: jax.Array
    cell_depth: int = eqx.field(static=True)
    band_capacity: tuple[int, ...] = eqx.field(static=True)

    @property
    def width(self) -> int:
        return self.idx.shape[-1]

    @property
    def list_overflow(self):
        """True when a list or a cell ran out of room."""
        return (self.longest > self.width) | (self.fullest >= 2**self.cell_depth)

    @property
    def band_overflow(self):
        """True when a ghost band had more members than its capacity."""
        room = jnp.broadcast_to(jnp.asarray(self.band_capacity, jnp.int32), self.band_need.shape)
        return jnp.any(self.band_need > room, axis=-1)

    @property
    def overflowed(self):
        """True when the list, a cell or a ghost band ran out of room."""
        return self.list_overflow | self.band_overflow


class _Grid:
    """Strips and column cells of a scene (all static)."""

    def __init__(self, scene: Scene):
        rc = scene.cutoff
        self.rc = rc
        self.sy = STRIPS_PER_CUTOFF
        self.hs = rc / self.sy
        self.periodic = scene.periodic_x
        m = 2.0 * rc  # room for particles that cross a wall before they are reflected
        self.y0 = -m
        self.ns = int(math.ceil((scene.height + 2 * m) / self.hs))
        if self.periodic:
            self.x0, self.lx = 0.0, scene.length
            self.ncx = max(1, int(scene.length // (0.5 * rc)))
        else:
            self.x0, self.lx = -m, scene.length + 2 * m
            self.ncx = int(math.ceil(self.lx / (0.5 * rc)))
        self.cw = self.lx / self.ncx

    def sort(self, x):
        """(x, y from the grid's origin [n], strip [n], on_grid [n], sort order [n], sorted x
        [n], cell starts [ns·ncx + 1]) of positions x."""
        # A particle outside the grid (two cutoffs beyond a wall, or not finite: a blow-up,
        # which the driver reports) goes to a bucket after the last cell, where no search
        # looks, and lists nothing.
        px, py = x[:, 0] - self.x0, x[:, 1] - self.y0
        if self.periodic:
            px = jnp.mod(px, self.lx)
        on_grid = (py >= 0) & (py < self.ns * self.hs) & (px >= 0) & (px < self.lx)
        px, py = jnp.where(on_grid, px, 0.0), jnp.where(on_grid, py, 0.0)
        strip = jnp.clip(jnp.floor(py / self.hs).astype(jnp.int32), 0, self.ns - 1)
        col = jnp.clip(jnp.floor(px / self.cw).astype(jnp.int32), 0, self.ncx - 1)
        key = jnp.where(on_grid, strip * self.ncx + col, self.ns * self.ncx)
        n = x.shape[0]
        key, sx, order = jax.lax.sort((key, px, jnp.arange(n, dtype=jnp.int32)), num_keys=2)
        starts = jnp.searchsorted(key, jnp.arange(self.ns * self.ncx + 1, dtype=jnp.int32))
        return px, py, strip, on_grid, order, sx, starts.astype(jnp.int32)


def _lower_bound(grid: _Grid, sx, starts, r, q, depth):
    """First sorted index in strip r with x ≥ q (arrays of one shape), by bisection inside
    q's column cell."""
    c = jnp.clip(jnp.floor(q / grid.cw).astype(jnp.int32), 0, grid.ncx - 1)
    lo = starts[r * grid.ncx + c]
    hi = starts[r * grid.ncx + c + 1]
    last = sx.shape[0] - 1
    for _ in range(depth):
        mid = (lo + hi) // 2
        active = lo < hi
        go = sx[jnp.minimum(mid, last)] < q
        lo = jnp.where(active & go, mid + 1, lo)
        hi = jnp.where(active & ~go, mid, hi)
    return lo


def _build(scene: Scene, x, width: int, depth: int):
    """(idx [n, width], longest list, fullest cell) for positions x."""
    grid = _Grid(scene)
    x = jax.lax.stop_gradient(x)
    n = x.shape[0]
    px, py, strip, on_grid, order, sx, starts = grid.sort(x)
    o = jnp.arange(-grid.sy, grid.sy + 1, dtype=jnp.int32)[None, :]
    r = strip[:, None] + o  # [n, S] the strips within reach
    inside = (r >= 0) & (r < grid.ns)
    r = jnp.clip(r, 0, grid.ns - 1)
    edge = r.astype(x.dtype) * grid.hs
    yq = py[:, None]
    dy = jnp.where(o > 0, edge - yq, jnp.where(o < 0, yq - edge - grid.hs, 0.0))
    dy = jnp.maximum(dy, 0.0)
    inside = inside & (dy < grid.rc) & on_grid[:, None]
    # Half-width of the circle at the strip's nearest edge, widened by a few ulps so that
    # rounding never drops a pair at the cutoff.
    eps = 8 * float(jnp.finfo(x.dtype).eps)
    w = jnp.sqrt(jnp.maximum(grid.rc**2 - dy * dy, 0.0)) * (1 + eps) + eps * grid.rc
    xq = px[:, None]
    if grid.periodic:  # the run [x − w, x + w) modulo L: the part inside [0, L) and the rest
        left, right = xq - w, xq + w
        # The wrapped part never overlaps the first when 2w reaches L (a length of two
        # cutoffs, the least the scene allows): it is clipped at the first's far end.
        wrap_lo = jnp.where(left < 0, jnp.maximum(left + grid.lx, right), 0.0)
        wrap_hi = jnp.where(
            left < 0, grid.lx, jnp.where(right > grid.lx, jnp.minimum(right - grid.lx, left), 0.0)
        )
        ends = [jnp.maximum(left, 0.0), wrap_lo, jnp.minimum(right, grid.lx), wrap_hi]
        inside = jnp.concatenate([inside, inside], axis=1)
    else:
        ends = [xq - w, xq + w]
    lb = lambda q: _lower_bound(grid, sx, starts, r, q, depth)
    half = len(ends) // 2
    lo = jnp.concatenate([lb(q) for q in ends[:half]], axis=1)
    hi = jnp.concatenate([lb(q) for q in ends[half:]], axis=1)
    count = jnp.where(inside, hi - lo, 0)
    end = jnp.cumsum(count, axis=1)
    total = end[:, -1]
    # Slot t of a row lies in the run k with end[k-1] ≤ t < end[k]; its sorted index is
    # lo[k] − end[k-1] + t: a sum of steps over the runs (no pair distance, no compaction).
    # Assembled in blocks of rows (:func:`sphjax.blocks.in_blocks`): the [n, width] sums
    # over the runs stay in cache.
    base = lo - (end - count)

    def assemble(base, end, total, me):
        t = jnp.arange(width, dtype=jnp.int32)[None, :]
        js = base[:, :1] + t
        for k in range(1, base.shape[1]):
            js = js + jnp.where(t >= end[:, k - 1 : k], base[:, k : k + 1] - base[:, k - 1 : k], 0)
        valid = t < total[:, None]
        j = order[jnp.clip(js, 0, n - 1)]
        return (jnp.where(valid & (j != me[:, None]), j, n),)

    (idx,) = in_blocks(assemble, base, end, total, jnp.arange(n, dtype=jnp.int32))
    fullest = _cell_max(starts)
    return idx, jnp.max(total).astype(jnp.int32), fullest.astype(jnp.int32)


def _band_counts(scene: Scene, x) -> list[int]:
    return [int(jnp.sum(band_mask(scene, im, x[:, 0], x[:, 1]))) for im in images(scene)]


def _lattice_cell(scene: Scene) -> int:
    """The most lattice sites a column cell can hold: the bisection depth of a scene's lists
    then depends on the scene alone for any start near the lattice (one compiled program)."""
    g = _Grid(scene)
    return (int(g.cw // scene.dx) + 1) * (int(g.hs // scene.dx) + 1)


def _depth_for(cell_population: int) -> int:
    """Bisection steps for cells of up to twice ``cell_population`` + 2 particles."""
    return max(1, int(math.ceil(math.log2(2 * cell_population + 3))))


def allocate(
    scene: Scene,
    x,
    *,
    capacity_multiplier: float = CAPACITY_MULTIPLIER,
    band_capacity: tuple[int, ...] | None = None,
    width: int | None = None,
    cell_depth: int | None = None,
) -> Neighbours:
    """Build a list for positions ``x`` [n, 2] on the host (not jittable: sizes are chosen).

    Every slot costs a pair evaluation whether it holds a neighbour or padding, and an
    overflow is never silent (the driver re-runs the chunk with room to spare,
    :func:`enlarged`, at the cost of a recompile): the list holds ``capacity_multiplier`` ×
    the longest list now (with 1.1, most sloshing test runs overflowed once and recompiled);
    each ghost band 1.1× its population now plus the particles of eight support widths of
    one row (room for a wave running up a wall; a band that is empty now, such as the
    lid's, gets only that). ``width`` and ``cell_depth`` override the list's sizes.
    """
    x = jnp.asarray(x)
    if width is None and cell_depth is None:
        # One build at a width that holds any list near the lattice, cut to the width its
        # longest list asks for: the same list as a build at that width (a row's slots are
        # filled from the front), for one compiled program instead of two.
        fullest = int(_fullest(scene, x))
        cell_depth = _depth_for(max(fullest, _lattice_cell(scene)))
        guess = _wide(scene, capacity_multiplier)
        idx, longest, full = _jit_build(scene, x, guess, cell_depth)
        width = max(1, int(math.ceil(capacity_multiplier * int(longest))))
        if width <= guess:
            return _assemble(scene, x, width, cell_depth, band_capacity,
                             built=(idx[:, :width], longest, full))  # fmt: skip
    else:
        longest, fullest = _sizes(scene, x)
        if width is None:
            width = max(1, int(math.ceil(capacity_multiplier * longest)))
        if cell_depth is None:
            cell_depth = _depth_for(max(fullest, _lattice_cell(scene)))
    return _assemble(scene, x, width, cell_depth, band_capacity)


def _wide(scene: Scene, capacity_multiplier: float) -> int:
    """A list width with room for 1.5× the lattice's neighbours: the cutoff circle's
    π (r_c/dx)² sites, 1.13× for the strips' corners, times ``capacity_multiplier``; a
    multiple of 8."""
    sites = math.pi * (scene.cutoff / scene.dx) ** 2 * 1.13
    return 8 * int(math.ceil(1.5 * capacity_multiplier * sites / 8))


def _cell_max(starts):
    """The population of the fullest column cell, from the cell starts of :meth:`_Grid.sort`."""
    return jnp.max(starts[1:] - starts[:-1])


@functools.partial(jax.jit, static_argnums=0)
def _fullest(scene: Scene, x):
    return _cell_max(_Grid(scene).sort(jax.lax.stop_gradient(x))[-1])


def _sizes(scene: Scene, x) -> tuple[int, int]:
    """(longest list, fullest cell) of positions ``x``, on the host: the cells first, then
    the lists with a bisection just deep enough for them (a deeper one compiles slowly)."""
    fullest = int(_fullest(scene, x))
    _, longest, _ = _jit_build(scene, x, 1, _depth_for(fullest))
    return int(longest), fullest


def _assemble(scene, x, width, cell_depth, band_capacity, built=None):
    if band_capacity is None:
        room = int(np.ceil(scene.support / scene.dx)) * 8
        band_capacity = tuple(int(1.1 * c) + room for c in _band_counts(scene, x))
    idx, longest, fullest = built or _jit_build(scene, x, width, cell_depth)
    return Neighbours(
        idx=idx,
        reference_position=x,
        longest=longest,
        fullest=fullest,
        band_need=jnp.zeros((len(band_capacity),), jnp.int32),
        cell_depth=cell_depth,
        band_capacity=tuple(band_capacity),
    )


_jit_build = jax.jit(_build, static_argnums=(0, 2, 3))


GROWTH = 1.15  # an enlarged list: 1.15 × the longest list the overflowed run needed


def list_sizes(nb: Neighbours) -> dict:
    """The sizes of a list (one system's), as :func:`allocate` takes them: a fresh list of
    the same room is ``allocate(scene, x, **list_sizes(nb))``."""
    return dict(width=nb.width, cell_depth=nb.cell_depth, band_capacity=list(nb.band_capacity))


def enlarged(scene: Scene, x, old: Neighbours, factor: float = 1.5) -> Neighbours:
    """A fresh list for ``x`` with more room than ``old`` after an overflow. ``old`` is best
    the list the overflowed run returned (members of a batch included), which knows what ran
    out of room, and only that grows: the width becomes ``GROWTH`` × the longest list any
    build needed, rounded up to a multiple of 8 (fewer distinct shapes, more compiled
    programs reused), the cells as deep as the fullest one needs, and each ghost band that
    overflowed ``GROWTH`` × the most members it had. A list that does not know why it
    overflowed (the run's own list was lost) grows everything: width and bands by
    ``factor``, cells by one bisection step. Every slot costs a pair evaluation in every
    later step, so room that was not needed is not given (growing every band by 1.5 when a
    side wall's band overflowed left the oil tank's floor band 3.4× fuller than it could
    ever be, and its ghost pairs as dear as the fluid pairs)."""
    x = jnp.asarray(x)
    now = _band_counts(scene, x)
    seen_bands = np.asarray(old.band_need).reshape(-1, len(old.band_capacity)).max(axis=0)
    lists_full = bool(jnp.any(old.list_overflow))
    bands_full = bool(jnp.any(old.band_overflow))
    unknown = not (lists_full or bands_full)
    caps = []
    for c, n, seen in zip(old.band_capacity, now, seen_bands.tolist(), strict=True):
        if unknown:
            c = max(int(factor * c), int(factor * n) + 8)
        elif seen > c:
            c = int(math.ceil(GROWTH * seen)) + 8
        caps.append(max(c, int(1.1 * n) + 8))  # room for the population the list starts from
    longest, fullest = _sizes(scene, x)
    seen = max(int(jnp.max(old.longest)), longest)
    full = max(int(jnp.max(old.fullest)), fullest)
    width, depth = old.width, max(old.cell_depth, _depth_for(full))
    if seen > old.width:
        width = GROWTH * seen
    elif unknown:
        width, depth = factor * old.width, depth + 1
    width = 8 * int(math.ceil(width / 8))
    return _assemble(scene, x, width, depth, tuple(caps))


def _wrap_dx(scene: Scene, d):
    if scene.periodic_x:
        dxw = d[..., 0] - scene.length * jnp.round(d[..., 0] / scene.length)
        return d.at[..., 0].set(dxw)
    return d


def needs_rebuild(scene: Scene, x, nb: Neighbours):
    """True when some particle moved more than skin/2 since the list was built."""
    d = _wrap_dx(scene, x - nb.reference_position)
    half_skin = 0.5 * scene.skin * scene.dx
    return jnp.max(jnp.sum(d * d, axis=-1)) > half_skin * half_skin


def rebuild(scene: Scene, x, nb: Neighbours) -> Neighbours:
    """Rebuild the list for ``x`` at its current capacity (jittable; overflow is recorded)."""
    return rebuilt(nb, x, *_build(scene, x, nb.width, nb.cell_depth))


def rebuilt(nb: Neighbours, x, idx, longest, fullest=0) -> Neighbours:
    """``nb`` with the rows ``idx`` built for ``x``: its longest list and fullest cell the
    largest of any build so far (a build that uses no cells gives ``fullest`` 0)."""
    return eqx.tree_at(
        lambda m: (m.idx, m.reference_position, m.longest, m.fullest),
        nb,
        (idx.astype(nb.idx.dtype), x, jnp.maximum(nb.longest, longest),
         jnp.maximum(nb.fullest, fullest)),
    )  # fmt: skip


def brute_force_pairs(scene: Scene, x) -> set[tuple[int, int]]:
    """All ordered pairs (a, b), a ≠ b, closer than the kernel support (numpy, for tests)."""
    x = np.asarray(x, dtype=np.float64)
    d = x[:, None, :] - x[None, :, :]
    if scene.periodic_x:
        d[..., 0] -= scene.length * np.round(d[..., 0] / scene.length)
    r2 = np.sum(d * d, axis=-1)
    a, b = np.nonzero((r2 < scene.support**2) & ~np.eye(len(x), dtype=bool))
    return set(zip(a.tolist(), b.tolist()))
