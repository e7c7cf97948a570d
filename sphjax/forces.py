"""Rates of change of every particle: fluid pairs, ghost pairs and the body force."""

from __future__ import annotations

import jax.numpy as jnp

from .config import GhostPressure, Params, Scene
from .eos import pressure_over_rho0
from .equations import Fields, pair_sums
from .motion import body_force
from .neighbours import Neighbours
from .walls import ImageMap, band_mask, image_map, images

__all__ = ["rates"]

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


def rates(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """(dv/dt [n, 2], dδ/dt [n], band_overflow) at positions x [n, 2], velocities v [n, 2],
    relative densities δ [n] and time t, with neighbour list ``nb`` valid for ``x``."""
    n = x.shape[0]
    p = pressure_over_rho0(delta, params.c_s)
    inv = 1.0 / (1.0 + delta)
    pterm = p * inv * inv
    fp = _padded(x, v, delta, pterm, inv)
    f_body = body_force(scene, params, t)

    # Fluid-fluid pairs: the [n, K] Dense list, each field gathered on its own.
    idx = nb.idx
    a = Fields(*(f[:n, None] for f in fp))
    ax, ay, dd = pair_sums(scene, params, a, _take(fp, idx), f_body)

    # Ghost pairs: the fluid particles near each wall and corner (see walls.py), all families
    # in one pass; each slot carries the affine map of its family.
    overflow = jnp.array(False)
    fams = images(scene)
    if fams:
        bands, maps = [], []
        for im, cap in zip(fams, nb.band_capacity, strict=True):
            mask = band_mask(scene, im, x[:, 0], x[:, 1])
            overflow = overflow | (jnp.sum(mask) > cap)
            bands.append(jnp.nonzero(mask, size=cap, fill_value=n)[0])
            m = image_map(scene, params, im)
            maps.append([jnp.full((cap,), c, x.dtype) for c in m])
        band = jnp.concatenate(bands)
        m = ImageMap(*(jnp.concatenate(c)[:, None] for c in zip(*maps)))
        idx_pad = jnp.concatenate([idx, jnp.full((1, idx.shape[1]), n, idx.dtype)], axis=0)
        cand = jnp.concatenate([idx_pad[band], band[:, None]], axis=1)  # neighbours + self
        b = _take(fp, cand)
        gx, gy = m.ox + m.sx * b.x, m.oy + m.sy * b.y
        gu, gv = m.cu + m.su * b.u, m.cv + m.sv * b.v
        if scene.ghost_pressure is GhostPressure.HYDROSTATIC:
            # P_g = P_b + ρ_b f·(x_g − x_b): the wall's Neumann condition ∂P/∂n = ρ f·n.
            raw_p = jnp.concatenate([p, jnp.zeros((1,), p.dtype)])
            head = f_body[0] * (gx - b.x) + f_body[1] * (gy - b.y)
            g_pterm = (raw_p[cand] + (1.0 + b.delta) * head) * b.inv * b.inv
            # The ghost's density carries the same head (first order), so that density
            # diffusion sees the hydrostatic state across the wall.
            g_delta = b.delta + head / params.c_s**2 if scene.density_diffusion else b.delta
        else:
            g_pterm, g_delta = b.pterm, b.delta
        ghost = Fields(gx, gy, gu, gv, g_pterm, b.inv, g_delta)
        target = Fields(*(f[band][:, None] for f in fp))
        gax, gay, gdd = pair_sums(scene, params, target, ghost, f_body)
        ax = ax.at[band].add(gax, mode="drop")
        ay = ay.at[band].add(gay, mode="drop")
        dd = dd.at[band].add(gdd, mode="drop")

    dvdt = jnp.stack([ax + f_body[0], ay + f_body[1]], axis=-1)
    return dvdt, dd, overflow
