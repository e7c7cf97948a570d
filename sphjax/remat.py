"""Rematerialisation of long scans: the checkpoint policies of reverse-mode gradients.

:func:`nested_scan` splits a scan of n iterations into L nested, checkpointed scans of
≈ n^(1/L) iterations, so that reverse mode stores L n^(1/L) carries instead of n
(:func:`sphjax.simulate`'s ``remat``; the policies are described in :mod:`sphjax.grad`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .config import ConfigError

__all__ = ["REMAT_POLICIES", "AUTO_STEPS_BYTES", "remat_levels", "nested_scan"]

REMAT_POLICIES = ("none", "steps", "nested", "auto")

# remat="auto" keeps every step's carry ("steps") when they fit in this many bytes, else
# nests ("nested"): "steps" saves one forward pass of the L + 1 ("nested": 6.4× the forward
# time against 5.1×, benchmarks/bench_grad.py), for memory linear in the steps.
AUTO_STEPS_BYTES = 1 << 30


def remat_levels(remat, n_steps: int | None = None, carry_bytes: int | None = None) -> int:
    """The nesting depth of a ``remat`` policy: "none" → 0, "steps" → 1, "nested" → 2, an
    int L ≥ 2 → L; "auto" → 1 when ``n_steps`` carries of ``carry_bytes`` fit in
    ``AUTO_STEPS_BYTES`` (1 GiB), else 2."""
    if isinstance(remat, str):
        if remat not in REMAT_POLICIES:
            raise ConfigError(
                f"remat={remat!r} is not one of {', '.join(map(repr, REMAT_POLICIES))} "
                "or an int ≥ 2 (nesting levels)"
            )
        if remat == "auto":
            if n_steps is None or carry_bytes is None:
                return 2
            return 1 if n_steps * carry_bytes <= AUTO_STEPS_BYTES else 2
        return REMAT_POLICIES.index(remat)
    if isinstance(remat, bool) or not isinstance(remat, int) or remat < 2:
        raise ConfigError(f"remat={remat!r}: give 'none', 'steps', 'nested', 'auto' or an int ≥ 2")
    return int(remat)


def _blocks(length: int, levels: int, unit: int = 1) -> int:
    """Number of outer blocks of a scan of ``length`` iterations of ``unit`` steps each:
    ≈ (length · unit)^(1/levels), so that each level stores about as many carries as the
    innermost block holds steps; a divisor of ``length`` within a factor 2 of it when there
    is one (no tail scan, so one copy of the body to compile), else as many blocks of
    length / target iterations as fit (the tail shorter than a block); within [2, length]."""
    target = min(float(length), max(2.0, (length * unit) ** (1.0 / levels)))
    divisors = [
        d for d in range(2, length + 1) if length % d == 0 and target / 2 <= d <= 2 * target
    ]
    if divisors:
        return min(divisors, key=lambda d: abs(math.log(d / target)))
    # blocks of m = length / target iterations, as many as fit: the tail (stored at the level
    # below, with no nesting of its own) is shorter than one block
    return max(2, length // max(1, round(length / target)))


def nested_scan(f, carry, length: int, levels: int, unit: int = 1):
    """``lax.scan(f, carry, None, length)`` with nested rematerialisation.

    ``levels`` < 2: a plain scan. Otherwise the scan runs as b blocks, each a checkpointed
    ``nested_scan`` of ``levels − 1`` levels over length // b iterations (plus a tail of the
    remainder), so reverse mode stores b carries at this level. ``unit`` is the number of
    steps one iteration of ``f`` stores in its own backward pass (the steps of a record):
    b ≈ (length · unit)^(1/levels), which balances the carries stored at every level.
    Outputs are stacked over the ``length`` iterations as by ``lax.scan``.
    """
    if levels < 2 or length < 4:
        return jax.lax.scan(f, carry, None, length=length)
    b = _blocks(length, levels, unit)
    m = length // b
    r = length - b * m

    def block(c, _):
        return nested_scan(f, c, m, levels - 1, unit)

    carry, ys = jax.lax.scan(jax.checkpoint(block, prevent_cse=False), carry, None, length=b)
    ys = jax.tree.map(lambda y: y.reshape((b * m,) + y.shape[2:]), ys)
    if r:
        carry, tail = nested_scan(f, carry, r, levels - 1, unit)
        ys = jax.tree.map(lambda a, z: jnp.concatenate([a, z], axis=0), ys, tail)
    return carry, ys
