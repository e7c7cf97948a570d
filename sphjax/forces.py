"""Rates of change of every particle: fluid pairs, ghost pairs and the body force."""

from __future__ import annotations

import jax.numpy as jnp

from .blocks import in_blocks
from .config import GhostPressure, Params, Scene
from .eos import pressure_over_rho0
from .equations import Fields, pair_sums
from .kernels import kernel_f, kernel_w
from .motion import body_force
from .neighbours import Neighbours
from .walls import ImageMap, band_mask, image_map, images

__all__ = ["rates", "rates_and_bands", "concentration"]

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


def _ghost_slots(scene: Scene, params: Params, x, nb: Neighbours):
    """Ghost pairs: the fluid particles near each wall and corner (see walls.py), all families
    in one pass. Returns (band [M] the target particles, cand [M, K+1] the particles whose
    images are their ghost neighbours (list + self), the affine map of each slot's family
    [M, 1] per component, the members of each family [families])."""
    n = x.shape[0]
    need = []
    bands, maps = [], []
    for im, cap in zip(images(scene), nb.band_capacity, strict=True):
        mask = band_mask(scene, im, x[:, 0], x[:, 1])
        need.append(jnp.sum(mask, dtype=jnp.int32))
        bands.append(jnp.nonzero(mask, size=cap, fill_value=n)[0])
        m = image_map(scene, params, im)
        maps.append([jnp.full((cap,), c, x.dtype) for c in m])
    band = jnp.concatenate(bands)
    m = ImageMap(*(jnp.concatenate(c)[:, None] for c in zip(*maps)))
    idx = nb.idx
    idx_pad = jnp.concatenate([idx, jnp.full((1, idx.shape[1]), n, idx.dtype)], axis=0)
    cand = jnp.concatenate([idx_pad[band], band[:, None]], axis=1)  # neighbours + self
    return band, cand, m, jnp.stack(need)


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


def rates_and_bands(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """:func:`rates` with the members of each ghost band [families] as its third value (what
    :attr:`Neighbours.band_need` records). The pairs are evaluated in blocks of targets
    (:func:`sphjax.blocks.in_blocks`)."""
    n = x.shape[0]
    p = pressure_over_rho0(delta, params.c_s)
    inv = 1.0 / (1.0 + delta)
    pterm = p * inv * inv
    fp = _padded(x, v, delta, pterm, inv)
    f_body = body_force(scene, params, t)

    # Fluid-fluid pairs: the [n, K] Dense list, each field gathered on its own.
    def fluid(me, idx):
        a = Fields(*(f[me][:, None] for f in fp))
        return pair_sums(scene, params, a, _take(fp, idx), f_body)

    ax, ay, dd = in_blocks(fluid, jnp.arange(n), nb.idx)

    need = jnp.zeros((len(nb.band_capacity),), jnp.int32)
    if images(scene):
        band, cand, m, need = _ghost_slots(scene, params, x, nb)
        raw_p = jnp.concatenate([p, jnp.zeros((1,), p.dtype)])

        def ghosts(band, cand, *m):
            m = ImageMap(*m)
            b = _take(fp, cand)
            gx, gy = m.ox + m.sx * b.x, m.oy + m.sy * b.y
            gu, gv = m.cu + m.su * b.u, m.cv + m.sv * b.v
            if scene.ghost_pressure is GhostPressure.HYDROSTATIC:
                # P_g = P_b + ρ_b f·(x_g − x_b): the wall's Neumann condition ∂P/∂n = ρ f·n.
                head = f_body[0] * (gx - b.x) + f_body[1] * (gy - b.y)
                g_pterm = (raw_p[cand] + (1.0 + b.delta) * head) * b.inv * b.inv
                # The ghost's density carries the same head (first order), so that density
                # diffusion sees the hydrostatic state across the wall.
                g_delta = b.delta + head / params.c_s**2 if scene.density_diffusion else b.delta
            else:
                g_pterm, g_delta = b.pterm, b.delta
            ghost = Fields(gx, gy, gu, gv, g_pterm, b.inv, g_delta)
            target = Fields(*(f[band][:, None] for f in fp))
            return pair_sums(scene, params, target, ghost, f_body)

        gax, gay, gdd = in_blocks(ghosts, band, cand, *m)
        ax = ax.at[band].add(gax, mode="drop")
        ay = ay.at[band].add(gay, mode="drop")
        dd = dd.at[band].add(gdd, mode="drop")

    dvdt = jnp.stack([ax + f_body[0], ay + f_body[1]], axis=-1)
    return dvdt, dd, need
