"""Periodic rezoning onto the regular lattice, keeping the liquid volume (paper §IV-B: the
oil no-slip case needs it; the paper cites Chaniotis et al. 2002 for remeshing and a
volume-conserving rezoning of its own).

Every ``scene.rezone_every`` steps the particles are replaced by nodes of the initial
lattice ((i + ½) dx, (j + ½) dx):

1. the liquid concentration C(node) = Σ_b V0 W(node − x_b) is scattered onto the lattice
   from the particles and their wall images (so that C = 1 next to a wall);
2. the n nodes with the largest C become the particles: their number is the particles'
   number, so the liquid volume n V0 is kept exactly, rezoning after rezoning;
3. velocity and density are interpolated there by Shepard's normalised kernel sum over the
   particles and their images, which carry the velocity of the solver's own ghosts (the
   wall condition; the odd, Takeda extension was tried for no-slip walls and lost 4.9 % of
   the horizontal momentum of a resonant state per rezoning against 2.8 % with the paper's
   zero ghosts and 0.6 % with free slip) and, for density, the hydrostatic head.

The lattice scatter is O(n (2R + 1)²) with R = ⌈support/dx⌉, done once per rezoning; the
neighbour list is rebuilt and the rates re-evaluated after it (:func:`sphjax.integrate.rezoned`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, Params, Scene
from .equations import body_head
from .kernels import kernel_w
from .motion import affine_field, frame
from .walls import image_map, images

__all__ = ["rezone", "lattice_shape", "with_rezoning"]


def with_rezoning(scene: Scene, interval: float | None, dt) -> Scene:
    """The scene rezoned every ``interval`` [s] (None: as it is), in steps of the smallest
    member Δt ``dt`` [s] (a batch rezones all its members at the same step)."""
    if interval is None:
        return scene
    if not interval > 0:
        raise ConfigError(f"rezone_interval={interval} must be > 0 [s]")
    return scene.replace(rezone_every=max(1, round(interval / float(np.min(dt)))))


def lattice_shape(scene: Scene) -> tuple[int, int]:
    """(columns, rows) of the rezoning lattice over the whole domain."""
    return round(scene.length / scene.dx), round(scene.height / scene.dx)


def _sources(scene: Scene, params: Params, x, v, delta, t):
    """Particles and their wall images (for Shepard sums): positions [S, 2], velocities
    [S, 2], δ [S]."""
    xs, vs, ds = [x], [v], [delta]
    f = affine_field(frame(scene, params, t))
    for im in images(scene):
        m = image_map(scene, params, im)
        gx, gy = m.ox + m.sx * x[:, 0], m.oy + m.sy * x[:, 1]
        xs.append(jnp.stack([gx, gy], axis=-1))
        vs.append(jnp.stack([m.cu + m.su * v[:, 0], m.cv + m.sv * v[:, 1]], axis=-1))
        head = body_head(f, 0.5 * (gx + x[:, 0]), 0.5 * (gy + x[:, 1]), gx - x[:, 0], gy - x[:, 1])
        ds.append(delta + head / params.c_s**2)
    return jnp.concatenate(xs), jnp.concatenate(vs), jnp.concatenate(ds)


def _scatter(scene: Scene, xs, values):
    """Σ_b W(node − x_b) [values_b] on the lattice: returns (Σ W [M], Σ W·values [M, k])."""
    nx, ny = lattice_shape(scene)
    dx = scene.dx
    r = math.ceil(scene.support / dx)
    off = jnp.arange(-r, r + 1)
    oi, oj = jnp.meshgrid(off, off, indexing="ij")
    oi, oj = oi.ravel(), oj.ravel()  # [(2r+1)²]
    i0 = jnp.floor(xs[:, 0] / dx).astype(jnp.int32)
    j0 = jnp.floor(xs[:, 1] / dx).astype(jnp.int32)
    i = i0[:, None] + oi[None, :]
    j = j0[:, None] + oj[None, :]
    px = (i.astype(xs.dtype) + 0.5) * dx
    py = (j.astype(xs.dtype) + 0.5) * dx
    w = kernel_w(scene.kernel, (px - xs[:, :1]) ** 2 + (py - xs[:, 1:]) ** 2, scene.h)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    flat = jnp.where(inside, i * ny + j, nx * ny).ravel()  # out of range → dropped
    m = nx * ny
    wsum = jnp.zeros((m,), xs.dtype).at[flat].add(w.ravel(), mode="drop")
    wv = jnp.zeros((m, values.shape[1]), xs.dtype)
    wv = wv.at[flat].add(
        (w[:, :, None] * values[:, None, :]).reshape(-1, values.shape[1]), mode="drop"
    )
    return wsum, wv


def rezone(scene: Scene, params: Params, x, v, delta, t):
    """(x, v, δ) of the same number of particles on lattice nodes (module doc)."""
    n = x.shape[0]
    nx, ny = lattice_shape(scene)
    xs, vs, ds = _sources(scene, params, x, v, delta, t)
    wsum, wv = _scatter(scene, xs, jnp.concatenate([vs, ds[:, None]], axis=1))
    conc = scene.volume * wsum
    _, pick = jax.lax.top_k(conc, n)
    pick = jnp.sort(pick)  # a deterministic, spatially ordered particle numbering
    i, j = pick // ny, pick % ny
    new_x = jnp.stack([(i + 0.5) * scene.dx, (j + 0.5) * scene.dx], axis=-1).astype(x.dtype)
    vals = wv[pick] / wsum[pick][:, None]
    return new_x, vals[:, :2], vals[:, 2]
