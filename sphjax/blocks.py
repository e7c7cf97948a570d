"""Row blocks: a computation over the rows of large arrays, evaluated a block at a time.

XLA's CPU backend splits a long chain of elementwise operations on [M, K] arrays into
several fusions and writes each one's [M, K] result to memory for the next. Once M × K
outgrows the cache (the oil tank at dx = 2 mm: 15 000 particles × 96 slots, 5.8 MB an array
in float32), the pair loop is bound by that memory traffic, not by its arithmetic. The same
computation on blocks of :data:`ROWS` rows keeps the intermediates in cache. Measured on the
oil tank (one XLA thread): the fluid pair sums 2× faster at 64-256 rows than whole, and no
faster below 64 (the loop's own cost).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["ROWS", "in_blocks"]

# Rows per block on a CPU; 0 evaluates every computation whole (the earlier layout, kept
# selectable for ``benchmarks/bench_engine.py --layouts``). Read when a function is traced.
# On other backends the default is whole: a GPU runs a whole [M, K] array in parallel, and
# a loop of blocks would serialise it (not measured here: no GPU was at hand).
ROWS = 128


def in_blocks(fn, *rows, size: int | None = None):
    """``fn(*rows)`` (arrays with a leading axis M; ``fn`` returns a tuple of arrays with the
    same leading axis) evaluated ``size`` rows at a time in a loop, results joined; whole
    when M ≤ ``size`` or ``size`` ≤ 0. The default is :data:`ROWS` on a CPU and whole on
    other backends. The rows are shared evenly among ceil(M / ``size``) blocks (150 rows
    make two blocks of 75, not 128 + 22 padded to 256); the last block is padded by
    repeating the last row, whose results are dropped. Differentiable and vmappable (a
    ``lax.map``)."""
    if size is None:
        size = ROWS if jax.default_backend() == "cpu" else 0
    m = rows[0].shape[0]
    if size <= 0 or m <= size:
        return fn(*rows)
    blocks = -(-m // size)
    size = -(-m // blocks)  # the blocks evened out: at most blocks - 1 padded rows

    def split(a):
        pad = [(0, blocks * size - m)] + [(0, 0)] * (a.ndim - 1)
        return jnp.pad(a, pad, mode="edge").reshape(blocks, size, *a.shape[1:])

    out = jax.lax.map(lambda r: fn(*r), tuple(split(a) for a in rows))
    return tuple(o.reshape(blocks * size, *o.shape[2:])[:m] for o in out)
