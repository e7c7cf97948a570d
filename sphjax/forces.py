"""Rates of change of every particle: fluid pairs, ghost pairs and the body force."""

from __future__ import annotations

import jax.numpy as jnp

from . import pairs
from .config import Params, Scene
from .eos import pressure_over_rho0
from .equations import Fields
from .kernels import kernel_f, kernel_w
from .motion import affine_field, body_force_field, frame
from .neighbours import Neighbours
from .walls import ImageMap, band_mask, images

__all__ = ["rates", "rates_and_bands", "wall_accelerations", "pair_inputs", "concentration"]

_FAR = 1.0e4  # [m] the padding particle sits here: outside every support, in every scene


def _padded(x, v, delta, pterm, inv):
    """Per-particle fields with one extra padding entry at index n (the list's fill value)."""
    pad = lambda arr, val: jnp.concatenate([arr, jnp.full((1,), val, arr.dtype)])
    return Fields(
        x=pad(x[:, 0], _FAR),
        y=pad(x[:, 1], _FAR),
        u=pad(v[:, 0], 0.0),
        v=pad(v[:, 1], 0.0),
        pterm=pad(pterm, 0.0),
        inv=pad(inv, 1.0),
        delta=pad(delta, 0.0),
    )


def _take(fields: Fields, idx) -> Fields:
    return Fields(*(f[idx] for f in fields))


# Public names of the two helpers above, for benchmarks that time the pair terms' parts.
padded_fields = _padded  # per-particle Fields with the padding entry at index n
take_fields = _take  # Fields gathered at the neighbour indices idx


def _ghost_slots(scene: Scene, params: Params, x, nb: Neighbours):
    """The ghost bands (:func:`sphjax.pairs.bands`): (band [M], the particles whose images
    are each row's ghost neighbours (list + self) [M, K+1], the affine map of each row's
    family [M, 1] per component, the members of each family [families])."""
    n = x.shape[0]
    band, fam, need = pairs.bands(scene, x, nb.band_capacity)
    m = ImageMap(*(c[fam][:, None] for c in pairs.families(scene, params, x.dtype)[:, :8].T))
    idx = nb.idx
    idx_pad = jnp.concatenate([idx, jnp.full((1, idx.shape[1]), n, idx.dtype)], axis=0)
    cand = jnp.concatenate([idx_pad[band], band[:, None]], axis=1)  # neighbours + self
    return band, cand, m, need


def concentration(scene: Scene, params: Params, x, nb: Neighbours):
    """Particle concentration C_a = Σ_b V0 W_ab (1 inside the liquid, ghosts included; < 1
    near a free surface) and its gradient ∇C_a = Σ_b V0 F_ab r_ab, over fluid and ghost
    neighbours: (C [n], ∇C [n, 2]). Used by particle shifting."""
    n = x.shape[0]
    v0 = scene.volume
    xp = jnp.concatenate([x, jnp.full((1, 2), _FAR, x.dtype)])

    def sums(xa, xb):
        r = xa - xb
        if scene.periodic_x:
            r = r.at[..., 0].add(-scene.length * jnp.round(r[..., 0] / scene.length))
        r2 = jnp.sum(r * r, axis=-1)
        w = kernel_w(scene.kernel, r2, scene.h)
        f = kernel_f(scene.kernel, r2, scene.h)
        return v0 * jnp.sum(w, axis=-1), v0 * jnp.sum(f[..., None] * r, axis=-2)

    c, g = sums(x[:, None, :], xp[nb.idx])
    c = c + v0 * kernel_w(scene.kernel, jnp.zeros((), x.dtype), scene.h)  # self
    if images(scene):
        band, cand, m, _ = _ghost_slots(scene, params, x, nb)
        bx, by = xp[cand, 0], xp[cand, 1]
        ghost = jnp.stack([m.ox + m.sx * bx, m.oy + m.sy * by], axis=-1)
        gc, gg = sums(xp[band][:, None, :], ghost)
        c = c.at[band].add(gc, mode="drop")
        g = g.at[band].add(gg, mode="drop")
    return c[:n], g[:n]


def rates(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """(dv/dt [n, 2], dδ/dt [n], band_overflow) at positions x [n, 2], velocities v [n, 2],
    relative densities δ [n] and time t, with neighbour list ``nb`` valid for ``x``."""
    a, d, need = rates_and_bands(scene, params, x, v, delta, t, nb)
    return a, d, jnp.any(need > jnp.asarray(nb.band_capacity, jnp.int32))


def pair_inputs(scene: Scene, params: Params, x, v, delta, t):
    """The pair kernel's inputs at (x, v, δ, t): (fields, families, scalars, frame)."""
    p = pressure_over_rho0(delta, params.c_s)
    inv = 1.0 / (1.0 + delta)
    fp = _padded(x, v, delta, p * inv * inv, inv)
    fields = jnp.stack([*fp, jnp.concatenate([p, jnp.zeros((1,), p.dtype)])], axis=-1)
    fr = frame(scene, params, t)
    scal = pairs.scalars(scene, params, affine_field(fr), x.dtype)
    return fields, pairs.families(scene, params, x.dtype), scal, fr


def rates_and_bands(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """:func:`rates` with the members of each ghost band [families] as its third value (what
    :attr:`Neighbours.band_need` records). The pair sums, fluid and ghost, run in the
    compiled kernel or on the XLA path (:func:`sphjax.pairs.pair_forces`)."""
    fields, fams, scal, fr = pair_inputs(scene, params, x, v, delta, t)
    ax, ay, dd = pairs.pair_forces(scene, nb.band_capacity, fields, nb.idx, fams, scal)
    need = jnp.stack(
        [jnp.sum(band_mask(scene, im, x[:, 0], x[:, 1]), dtype=jnp.int32) for im in images(scene)]
    ) if images(scene) else jnp.zeros((0,), jnp.int32)  # fmt: skip
    dvdt = jnp.stack([ax, ay], axis=-1) + body_force_field(fr, x, v)
    return dvdt, dd, need


def wall_accelerations(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """The acceleration the walls give each particle through its ghost pairs [n, 2] [m/s²]:
    the same kernel as :func:`rates_and_bands`, over the ghost pairs alone."""
    fields, fams, scal, _ = pair_inputs(scene, params, x, v, delta, t)
    cap = nb.band_capacity
    ax, ay, _ = pairs.pair_forces(scene, cap, fields, nb.idx, fams, scal, walls_only=True)
    return jnp.stack([ax, ay], axis=-1)
