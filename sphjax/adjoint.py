"""Reverse mode of the fluid pair sums without scatters: a hand-written adjoint that uses the
symmetry of the neighbour list and the parity of the pair terms.

``fluid_pair_sums(scene, params, fields, idx, f_body)`` equals
``pair_sums(scene, params, fields[:n, None], fields[idx], f_body)`` (each particle field
padded with one entry at index n, the list's fill value). Its forward pass is that
expression; its reverse-mode rule (``jax.custom_vjp``) is the one below. It has no
forward-mode rule: :class:`sphjax.grad.Objective` uses it for reverse mode only and the
plain expression for jvp.

Why. Autodiff transposes each gathered field f[idx] into a scatter-add over the n·K slots,
which XLA's CPU backend runs ≈ 8× slower than the gather (measured at 1350 particles: the
seven fields' gathers 0.44 ms, their transposes 3.5 ms, against 0.85 ms for the whole
forward pair sum).

The rule. With output cotangents c (per particle, per output) the loss is
L = Σ_i c_i Σ_{n ∈ N(i)} φ(P_i, P_n), φ the pair terms of the particles' fields P. Each
output's pair term has a parity σ under a ↔ b: φ(P_n, P_j) = σ φ(P_j, P_n), σ = −1 for
dv/dt (the pressure and viscous forces, ∝ r_ab or v_ab) and for the diffusion part of dδ/dt
(∝ δ_a − δ_b), σ = +1 for the continuity part (∝ v_ab·r_ab). The list is symmetric for every
pair whose terms are not zero (n ∈ N(j) ⇔ j ∈ N(n) within the cutoff, and pairs listed
beyond it lie beyond the support, where φ and its derivatives vanish), so

    ∂L/∂P_j = Σ_{n ∈ N(j)} (c_j + σ c_n) ∂φ(P_j, P_n)/∂P_j :

the gradient of a weighted pair sum with respect to the targets' fields only, the
neighbours' fields held constant. The backward pass gathers the fields and the three
cotangents through the list, like the forward pass, and reduces along rows; nothing of size
[n, K] is kept between the passes. The parameters' and the body force's derivatives are half
of the same weighted sum's (each ordered pair is counted twice). The padding entry n is a
constant: its cotangent is zero.

Gain (1350 particles, one XLA CPU thread): the pair sums' vjp 3.5 → 2.9 ms (forward 0.85
ms); a 500-step run's nested reverse gradient 6.3 → 5.7× its forward time. The ghost pairs
(:mod:`sphjax.forces`) are still differentiated by autodiff, scatters included.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .config import Params, Scene
from .equations import Fields, pair_sums

__all__ = ["fluid_pair_sums", "plain_fluid_pair_sums"]


def _split(fields: Fields, idx):
    n = idx.shape[0]
    return Fields(*(f[:n, None] for f in fields)), Fields(*(f[idx] for f in fields))


def plain_fluid_pair_sums(scene: Scene, params: Params, fields: Fields, idx, f_body):
    """The reference expression, differentiated by autodiff: (ax, ay, dδ) [n]."""
    a, b = _split(fields, idx)
    return pair_sums(scene, params, a, b, f_body)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def fluid_pair_sums(scene: Scene, params: Params, fields: Fields, idx, f_body):
    """:func:`plain_fluid_pair_sums` with the scatter-free reverse-mode rule (``idx`` a
    list symmetric within the cutoff, padded with n; no forward-mode rule)."""
    return plain_fluid_pair_sums(scene, params, fields, idx, f_body)


def _fwd(scene, params, fields, idx, f_body):
    a, b = _split(fields, idx)
    return pair_sums(scene, params, a, b, f_body), (params, a, b, idx, f_body)


def _bwd(scene, res, ct):
    params, a, b, idx, f_body = res
    pad = lambda c: jnp.concatenate([c, jnp.zeros((1,), c.dtype)])
    cx, cy, cd = (pad(c) for c in ct)
    ox, oy, od = (c[idx] for c in (cx, cy, cd))  # the neighbours' cotangents [n, K]
    n = idx.shape[0]
    own = lambda c: c[:n, None]
    weights = (own(cx) - ox, own(cy) - oy, own(cd) + od, own(cd) - od)

    def weighted(a, p, fb):
        return sum(jnp.sum(s) for s in pair_sums(scene, p, a, b, fb, weights=weights))

    ga, gp, gb = jax.grad(weighted, argnums=(0, 1, 2))(a, params, f_body)
    g_fields = Fields(*(pad(g[:, 0]) for g in ga))
    half = lambda t: jax.tree.map(lambda x: 0.5 * x, t)
    return half(gp), g_fields, None, half(gb)


fluid_pair_sums.defvjp(_fwd, _bwd)
