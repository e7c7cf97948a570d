"""The SPH equations of the paper (§III), as sums over pairs.

Notation: δ = ρ/ρ0 − 1, V0 = dx² the particle volume (mass m = ρ0 V0), p̃ = P/ρ0, and
∇_a W_ab = F(r²) r_ab with r_ab = x_a − x_b (see :mod:`sphjax.kernels`). Written with these,
ρ0 cancels from every term but the physical viscosity, which enters as ν = μ/ρ0.

- continuity (eq. 3):  dρ_a/dt = Σ_b m_b v_ab·∇_a W_ab
                       ⇒ dδ_a/dt = V0 Σ_b F v_ab·r_ab
- momentum (eq. 4):    dv_a/dt = −Σ_b m_b (P_a/ρ_a² + P_b/ρ_b² + Π_ab) ∇_a W_ab + f
                       ⇒ dv_a/dt = −V0 Σ_b F [p̃_a/(1+δ_a)² + p̃_b/(1+δ_b)² + Π̃_ab] r_ab + f
- Cleary viscosity (eq. 2): Π_ab = −8 μ/(ρ_a ρ_b) (v_ab·r_ab)/(r_ab² + ε h²)
                       ⇒ Π̃_ab = −8 ν (v_ab·r_ab) / [(1+δ_a)(1+δ_b)(r_ab² + ε h²)]
- Monaghan artificial viscosity (Monaghan 1992), for approaching pairs (v_ab·r_ab < 0):
                       Π_ab = −α h c_s (v_ab·r_ab) / [ρ̄_ab (r_ab² + ε h²)],
  equivalent to Cleary's with ν = α h c_s / 8 (eq. 7).
- Morris et al. (1997) viscosity, an alternative to eq. 2 for the physical μ:
                       dv_a/dt += Σ_b m_b 2μ/(ρ_a ρ_b) (r_ab·∇_a W_ab)/(r_ab² + ε h²) v_ab.
  On a square lattice with h = 1.33 dx, Cleary's (v·r) r / r² weighting is not a smooth
  integrand and its lattice sum gives 0.94 ν for a shear flow; Morris's gives 0.999 ν
  (tests/test_viscous_flows.py measures both).
- δ-SPH density diffusion (Molteni & Colagrossi 2009), optional (``scene.density_diffusion``),
  with its hydrostatic part removed (Fourtakas et al. 2019) so that a liquid at rest under a
  body force f stays at rest:
                       dδ_a/dt += 2 δ h c_s V0 Σ_b F [(δ_a − δ_b) − f·r_ab / c_s²],
  the Laplacian 2 Σ_b (g_a − g_b) F V0 of the dynamic density (δ minus its hydrostatic
  part, whose difference between a and b is f·r_ab / c_s² to first order in δ). In a
  rolling tank f·r_ab is the head of the body force's affine part along r_ab,
  f_a(midpoint)·r_ab (:func:`body_head`).
- Tait EOS (eq. 6) in :mod:`sphjax.eos`; x' = v (eq. 5) in :mod:`sphjax.integrate`.

The functions take target fields shaped [M, 1] and neighbour fields shaped [M, K] and return
per-target sums [M]. A term the scene does not use is not traced at all.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .config import Params, Scene, Viscosity
from .kernels import kernel_f

__all__ = ["Fields", "pair_sums", "body_head"]


class Fields(NamedTuple):
    """Particle fields entering the pair sums (each [M, 1] for targets or [M, K] for
    neighbours): position x, y; velocity u, v; pressure term p̃/(1+δ)²; 1/(1+δ); δ."""

    x: object
    y: object
    u: object
    v: object
    pterm: object
    inv: object
    delta: object


def _row_dot(x, y):
    """Σ_k x y over the last axis, as a contraction (``dot_general``). The same sum written
    ``jnp.sum(x * y, axis=-1)`` runs ≈ 10× slower in XLA's CPU backend whenever the arrays
    have a size-one axis, as every per-member array of a vmapped batch of one does (measured
    at 1350 particles: the vmapped pair sums of one member 1.9-5.9 ms against 0.55 ms)."""
    x, y = jnp.broadcast_arrays(x, y)
    return jnp.einsum("...k,...k->...", x, y)


def body_head(f_body, xm, ym, rx, ry):
    """∫ f_a · dl over the segment r = (rx, ry) with midpoint (xm, ym): the head of the
    body force's affine part f_a between the segment's ends [m²/s²].

    ``f_body`` is f [2] for a uniform force (then f·r), or (f_p, p, θ'², θ'') [6] for the
    affine field of a rolling tank, f_a(x) = f_p + θ'² (x − p) − θ'' J (x − p)
    (:func:`sphjax.motion.affine_field`), for which f_a(midpoint)·r is exact."""
    head = f_body[0] * rx + f_body[1] * ry
    if f_body.shape[-1] > 2:
        px, py, w2, wd = f_body[2], f_body[3], f_body[4], f_body[5]
        dx, dy = xm - px, ym - py
        head = head + w2 * (dx * rx + dy * ry) + wd * (dy * rx - dx * ry)
    return head


def pair_sums(scene: Scene, params: Params, a: Fields, b: Fields, f_body=None):
    """Σ_b of the momentum and continuity terms: returns (dv_x/dt, dv_y/dt, dδ/dt), each [M].
    ``f_body`` (the body force, as :func:`body_head` reads it) is needed with density
    diffusion."""
    rx = a.x - b.x
    if scene.periodic_x:
        rx = rx - scene.length * jnp.round(rx / scene.length)
    ry = a.y - b.y
    r2 = rx * rx + ry * ry
    f = kernel_f(scene.kernel, r2, scene.h)  # zero outside the support
    vr = (a.u - b.u) * rx + (a.v - b.v) * ry  # v_ab · r_ab
    s = a.pterm + b.pterm  # pressure (eq. 4)
    if scene.viscosity is Viscosity.CLEARY:  # (eq. 2)
        nu = params.mu / params.rho0
        s = s - 8.0 * nu * a.inv * b.inv * vr / (r2 + params.eps * scene.h**2)
    elif scene.viscosity is Viscosity.ARTIFICIAL:  # Monaghan; ν ≈ α h c_s / 8 (eq. 7)
        rho_bar = 1.0 + 0.5 * (a.delta + b.delta)
        pi = -params.alpha * scene.h * params.c_s * vr / (rho_bar * (r2 + params.eps * scene.h**2))
        s = s + jnp.where(vr < 0, pi, 0.0)
    elif scene.viscosity not in (Viscosity.NONE, Viscosity.MORRIS):
        raise ValueError(f"unknown viscosity model {scene.viscosity!r}")
    g = f * s
    v0 = scene.volume
    ax = -v0 * _row_dot(g, rx)
    ay = -v0 * _row_dot(g, ry)
    if scene.viscosity is Viscosity.MORRIS:
        nu = params.mu / params.rho0
        k = f * a.inv * b.inv * r2 / (r2 + params.eps * scene.h**2)
        ax = ax + (2.0 * nu * v0) * _row_dot(k, a.u - b.u)
        ay = ay + (2.0 * nu * v0) * _row_dot(k, a.v - b.v)
    dd = v0 * _row_dot(f, vr)  # (eq. 3)
    if scene.density_diffusion:  # δ-SPH, hydrostatic part removed
        head = body_head(f_body, a.x - 0.5 * rx, a.y - 0.5 * ry, rx, ry)
        dyn = (a.delta - b.delta) - head / params.c_s**2
        coef = 2.0 * params.diffusion * scene.h * params.c_s * v0
        dd = dd + coef * _row_dot(f, dyn)
    return ax, ay, dd
