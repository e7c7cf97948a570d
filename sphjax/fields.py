"""Derived fields on the particles: pressure, vorticity, wall-normal profiles of the
tangential velocity and a boundary-layer thickness estimate."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .config import Params, Scene, WallCondition
from .eos import pressure_over_rho0
from .kernels import kernel_f, kernel_w
from .neighbours import Neighbours

__all__ = [
    "pressure",
    "vorticity",
    "bottom_profile",
    "slips",
    "displacement_thickness",
    "layer_edge",
    "overhangs",
]


def pressure(params: Params, delta):
    """P [Pa] from δ (eq. 6)."""
    return params.rho0 * pressure_over_rho0(delta, params.c_s)


def vorticity(scene: Scene, x, v, nb: Neighbours):
    """ω = ∂v/∂x − ∂u/∂y [1/s] per particle, SPH difference gradient over fluid neighbours:
    ∂_i f ≈ Σ_b V0 (f_b − f_a) F r_ab,i. Ghosts are not included (underestimates the wall
    shear within one support of a wall)."""
    n = x.shape[0]
    pad = lambda a, val: jnp.concatenate([a, jnp.full((1,), val, a.dtype)])
    xb, yb = pad(x[:, 0], 1e4)[nb.idx], pad(x[:, 1], 1e4)[nb.idx]
    ub, vb = pad(v[:, 0], 0.0)[nb.idx], pad(v[:, 1], 0.0)[nb.idx]
    rx, ry = x[:n, 0, None] - xb, x[:n, 1, None] - yb
    if scene.periodic_x:
        rx = rx - scene.length * jnp.round(rx / scene.length)
    f = kernel_f(scene.kernel, rx * rx + ry * ry, scene.h)
    dvdx = jnp.sum((vb - v[:, 1, None]) * f * rx, axis=-1)
    dudy = jnp.sum((ub - v[:, 0, None]) * f * ry, axis=-1)
    return scene.volume * (dvdx - dudy)


def slips(scene: Scene) -> bool:
    """True when the scene's walls are free-slip: its profiles mirror even and its
    displacement thickness takes the slip value at the wall."""
    return scene.wall_condition is WallCondition.FREE_SLIP


def bottom_profile(scene: Scene, x, v, station: float, heights, u_wall=0.0, extension=None):
    """Tangential velocity u(y) [m/s] above the bottom wall at x = ``station`` [m], at the
    distances ``heights`` [m] from the wall: a Shepard (normalised kernel) interpolation
    u(p) = Σ_b W(p − x_b) u_b / Σ_b W(p − x_b) over the particles and their images across
    the wall. ``extension`` is what the images carry: ``"odd"``, 2 U_w − u_b (the odd
    extension about the wall velocity ``u_wall``, 0 in the tank frame), so that the
    interpolant meets the no-slip value at the wall without a one-sided bias; ``"even"``,
    u_b, for a free-slip wall (no layer is imposed: a uniform stream reads uniform down to
    the wall). Default: even for a free-slip scene, odd otherwise. NaN where no particle is
    within the support. Smooth in the particle positions. Every particle is visited (for
    snapshots, not for every step)."""
    if extension is None:
        extension = "even" if slips(scene) else "odd"
    if extension not in ("odd", "even"):
        raise ValueError(f"extension={extension!r}: 'odd' (no-slip) or 'even' (free-slip)")
    py = jnp.asarray(heights, x.dtype)[:, None]
    dxp = station - x[None, :, 0]
    w = kernel_w(scene.kernel, dxp * dxp + (py - x[None, :, 1]) ** 2, scene.h)
    wi = kernel_w(scene.kernel, dxp * dxp + (py + x[None, :, 1]) ** 2, scene.h)
    total = jnp.sum(w + wi, axis=-1)
    ub = v[None, :, 0]
    image = ub if extension == "even" else 2.0 * u_wall - ub
    u = jnp.sum(w * ub + wi * image, axis=-1) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, u, jnp.nan)


def displacement_thickness(heights, u, u_wall=0.0, slip=False):
    """Boundary-layer displacement thickness δ* = ∫_0^{y_e} (1 − (u − U_w)/(U_e − U_w)) dy
    [m] of a profile u at ``heights`` from the wall (trapezoidal rule from the wall to the
    last height y_e, whose u is taken as the outer velocity U_e). At the wall u = U_w
    (no-slip), or with ``slip`` the first height's u (a free-slip wall: zero shear there, so
    a flat profile has δ* = 0). NaN when the outer velocity is within 1e-6 m/s of the
    wall's (no outer flow to measure against). For u = U_e (1 − e^(−y/δ)) it is
    δ (1 − e^(−y_e/δ))."""
    du = np.asarray(u, dtype=np.float64) - u_wall
    y = np.concatenate([[0.0], np.asarray(heights, dtype=np.float64)])
    du = np.concatenate([[du[0] if slip else 0.0], du])
    ue = du[-1]
    if not np.isfinite(ue) or abs(ue) < 1e-6:
        return float("nan")
    deficit = 1.0 - du / ue
    return float(np.sum(0.5 * (deficit[1:] + deficit[:-1]) * np.diff(y)))


def layer_edge(heights, u, outer_from):
    """δ99 [m] of a wall layer beneath an outer flow that has a shear of its own (a wave's
    or a bore's velocity grows towards the surface, which a Blasius layer's outer flow does
    not): the lowest height where u reaches 99 % of the outer flow U(y), the straight line
    fitted by least squares to u over the ``heights`` ≥ ``outer_from`` [m] and extended
    down to the wall (interpolated linearly between heights). For u = U(y)(1 − e^(−y/δ))
    with δ small against ``outer_from`` it is δ ln 100. A profile at its outer flow from the
    first height on gives the first height. NaN when fewer than 3 heights lie at or above
    ``outer_from``, when U changes sign (or is within 1e-6 m/s of 0) below it, or when u
    never reaches 99 % of U."""
    y = np.asarray(heights, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    outer = y >= outer_from
    if np.sum(outer) < 3 or not np.all(np.isfinite(u)):
        return float("nan")
    b, a = np.polyfit(y[outer], u[outer], 1)
    U = a + b * y
    below = U[~outer]
    if below.size and (np.min(np.abs(below)) < 1e-6 or np.any(np.sign(below) != np.sign(a))):
        return float("nan")
    ratio = u / U
    reach = np.flatnonzero(ratio >= 0.99)
    if not len(reach):
        return float("nan")
    k = int(reach[0])
    if k == 0:
        return float(y[0])
    r0, r1 = ratio[k - 1], ratio[k]
    return float(y[k - 1] + (0.99 - r0) / (r1 - r0) * (y[k] - y[k - 1]))


def overhangs(x, dx, *, column=2.0, gap=3.0, min_above=3, link=2.0):
    """Where the free surface is multi-valued in x: vertical columns with liquid, air, liquid.

    The particles ``x`` [n, 2] (numpy, one snapshot) are binned in vertical columns ``column``
    dx wide. A column overhangs where two particles consecutive in height are more than
    ``gap`` dx apart and at least ``min_above`` particles of the column lie above that gap:
    liquid above air above liquid, which a single-valued surface y = η(x) cannot make (the
    lattice spacing is 1 dx; a gap of 3 dx is a hole of at least two missing rows). The
    liquid above the gap is ``attached`` when at least ``min_above`` of those particles
    belong to the largest connected body (particles linked within ``link`` dx): an
    overturning crest or an entrapped air pocket. Otherwise it is detached (drops, splash).

    Returns a list of (x_column [m], y_gap_bottom [m], y_gap_top [m], n_above, attached),
    one per overhanging column (its lowest such gap); empty for a single-valued surface.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    width = column * dx
    col = np.floor(x[:, 0] / width).astype(np.int64)
    order = np.lexsort((x[:, 1], col))
    cs, ys = col[order], x[order, 1]
    found = []
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    ends = np.r_[starts[1:], n]
    for a, b in zip(starts, ends, strict=True):
        jumps = np.flatnonzero(np.diff(ys[a:b]) > gap * dx)
        for j in jumps:
            if b - (a + j + 1) >= min_above:
                found.append((a, a + j, b))
                break
    if not found:
        return []
    main = _largest_body(x, link * dx)
    out = []
    for a, j, b in found:
        above = order[j + 1 : b]
        attached = int(np.sum(main[above])) >= min_above
        xc = (cs[a] + 0.5) * width
        out.append((float(xc), float(ys[j]), float(ys[j + 1]), int(b - j - 1), bool(attached)))
    return out


def _largest_body(x, radius):
    """Mask [n] of the particles of the largest set connected by links shorter than
    ``radius`` (a cell-list flood fill; host-side numpy)."""
    cells = {}
    keys = np.floor(x / radius).astype(np.int64)
    for i, k in enumerate(map(tuple, keys)):
        cells.setdefault(k, []).append(i)
    label = np.full(x.shape[0], -1, dtype=np.int64)
    sizes = []
    r2 = radius * radius
    for seed in range(x.shape[0]):
        if label[seed] >= 0:
            continue
        lab = len(sizes)
        label[seed] = lab
        stack, size = [seed], 0
        while stack:
            i = stack.pop()
            size += 1
            ci, cj = keys[i]
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    for j in cells.get((ci + di, cj + dj), ()):
                        if label[j] < 0 and np.sum((x[j] - x[i]) ** 2) <= r2:
                            label[j] = lab
                            stack.append(j)
        sizes.append(size)
    return label == int(np.argmax(sizes))
