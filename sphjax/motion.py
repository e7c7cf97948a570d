"""The tank's rigid motion and the body force it gives in the tank frame.

The tank moves as a rigid body: a point r of the tank frame (origin at the floor's left end)
sits in the laboratory at

    X(r, t) = p + d(t) + R(θ(t)) (r − p),

with p the pivot (``params.pivot``, in tank coordinates), d = (x_p, y_p) the sway and heave
of the pivot, and R(θ) the rotation by the roll angle θ (counter-clockwise positive). Each
degree of freedom q ∈ {x_p, y_p, θ} present in the scene (``scene.sway``, ``scene.heave``,
``scene.roll``) is harmonic at the one excitation frequency ω:

    q(t) = Q r(t) sin(ωt + φ_q),     Q = A, A_y, Θ (``amplitude``, ``heave``, ``roll``),

φ_q from ``params.phase``. Without a ramp (``Start.TANK_REST`` and ``Start.LAB_REST``)
r ≡ 1. With ``Start.RAMP`` every amplitude rises smoothly over the first
T_r = N · 2π/ω (N = ``scene.ramp_periods``) with the quintic smoothstep

    r(s) = s³ (10 − 15 s + 6 s²),   s = clip(t / T_r, 0, 1),

for which r, r' and r'' vanish at s = 0 and r' and r'' vanish at s = 1: the motion starts
at rest with zero acceleration and joins Q sin(ωt + φ) with continuous velocity and
acceleration for any N, integer or not. With r' = r_s / T_r, r'' = r_ss / T_r²,
r_s = 30 s²(1 − s)², r_ss = 60 s (1 − s)(1 − 2s), and S, C = sin, cos(ωt + φ):

    q'  = Q (r' S + r ω C),      q'' = Q [(r'' − ω² r) S + 2 ω r' C].

A scene without the ramp traces none of the r terms. ω = 0 with φ = π/2 holds a DOF at its
amplitude: a tank tilted by Θ, or shifted, at rest.

On a structure (``scene.structure``, :mod:`sphjax.structure`) the prescribed sway is the
ground's, x_g, and the tank's is x_p = x_g + X, with X and its derivatives read from
``params.structure_state`` (which the integrator sets from the state).

**The tank frame.** Writing a particle's laboratory acceleration through the frame's
(X'' = d'' + R[r'' + 2θ' J r' + θ'' J (r − p) − θ'² (r − p)], J the rotation by +90°,
J (a, b) = (−b, a)) and Newton's law X'' = g + (pair forces), the particle feels in the tank
frame, besides its pair forces, the body force

    f(r, v) = Rᵀ (g − d'')  +  θ'² (r − p)  −  θ'' J (r − p)  −  2 θ' J v
              translation     centrifugal      Euler             Coriolis

(derived in ``docs/model-notes.md``). Its first three terms are affine in r: the field
f_a(r) = f_p + θ'² (r − p) − θ'' J (r − p), f_p its value at the pivot (the Euler term is not
a gradient: its curl is −2θ''). :class:`Frame` holds what the step needs;
:func:`body_force_field` is f at every particle. The pair sums need the head of f_a along
the segment between two points, ∫ f_a · dl = f_a(midpoint) · (r_b − r_a), exact for an
affine field (:func:`sphjax.equations.body_head`). Between a particle and its wall image the
midpoint lies on the wall, so the ghost's pressure meets the wall's Neumann condition
∂P/∂n = ρ f·n there (the wall is at rest in the tank frame). The Coriolis term is left out
of the heads: it vanishes at a no-slip wall and for liquid at rest in the tank.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .config import Params, Scene, Start

__all__ = [
    "Frame",
    "frame",
    "body_force",
    "body_force_field",
    "affine_field",
    "lab_rest_velocity",
    "max_body_force",
    "tank_position",
    "tank_velocity",
    "tank_acceleration",
    "tank_pose",
    "lab_velocity_of_pivot",
    "ground_acceleration",
    "structure_force",
    "ramp",
]

# Bounds of the smoothstep's derivatives over s ∈ [0, 1]: max r_s = 30/16 at s = 1/2,
# max |r_ss| = 60 √3/18 = 10/√3 at s = (3 ± √3)/6.
_RS_MAX = 30.0 / 16.0
_RSS_MAX = 10.0 / math.sqrt(3.0)


class Frame(NamedTuple):
    """The tank frame's motion at one time, as the step needs it.

    force: f_p = Rᵀ (g − d''), the body force at the pivot [2] [m/s²] (everywhere, when the
      tank does not roll); pivot [2] [m]; rate θ' [rad/s]; accel θ'' [rad/s²]. ``rate`` and
      ``accel`` are None when the scene does not roll."""

    force: object
    pivot: object
    rate: object
    accel: object


def _ramped(scene: Scene) -> bool:
    return scene.moving and scene.start is Start.RAMP


def ramp(scene: Scene, params: Params, t):
    """(r, r', r'') of the amplitude ramp at time t [s] ([-], [1/s], [1/s²]).

    Only for a scene with ``Start.RAMP``; T_r = ramp_periods · 2π/ω is written through
    1/T_r = ω / (2π N), so ω = 0 gives r ≡ 0 rather than a division by zero.
    """
    if not _ramped(scene):
        raise ValueError(f"scene.start={scene.start.value!r} has no amplitude ramp")
    inv_tr = params.omega / (2.0 * math.pi * scene.ramp_periods)  # 1/T_r [1/s]
    s = jnp.clip(t * inv_tr, 0.0, 1.0)
    one_s = 1.0 - s
    r = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    r_s = 30.0 * s * s * one_s * one_s
    r_ss = 60.0 * s * one_s * (1.0 - 2.0 * s)
    return r, r_s * inv_tr, r_ss * inv_tr * inv_tr


def _harmonic(scene: Scene, params: Params, amp, phase, t, order: int):
    """The ``order``-th time derivative (0, 1 or 2) of q = Q r(t) sin(ωt + φ) (module
    docstring); only the terms that derivative has are traced."""
    w = params.omega
    arg = w * t + phase
    if not _ramped(scene):
        if order == 1:
            return amp * w * jnp.cos(arg)
        return amp * jnp.sin(arg) * (1.0 if order == 0 else -w * w)
    r, r1, r2 = ramp(scene, params, t)
    s, c = jnp.sin(arg), jnp.cos(arg)
    if order == 0:
        return amp * r * s
    if order == 1:
        return amp * (r1 * s + r * w * c)
    return amp * ((r2 - w * w * r) * s + 2 * w * r1 * c)


_DOFS = ("sway", "heave", "roll")  # the order of params.phase


def _series(scene: Scene, params: Params, row: int, t, order: int):
    """The ``order``-th derivative of the time series' DOF ``row`` at t: the uniform cubic
    B-spline Σ_j c_j B((t − t0)/Δ − j) (:mod:`sphjax.series`), t held within the samples."""
    n = scene.motion_samples
    u = jnp.clip((t - params.series_t0) / params.series_dt, 0.0, n - 1.0)
    i = jnp.clip(jnp.floor(u), 0, n - 2)
    s = u - i
    c = jax.lax.dynamic_slice_in_dim(params.series[row], i.astype(jnp.int32), 4)
    r = 1.0 - s
    basis = (
        (r**3 / 6, (3 * s**3 - 6 * s**2 + 4) / 6, (-3 * s**3 + 3 * s**2 + 3 * s + 1) / 6, s**3 / 6),
        (-0.5 * r**2, 1.5 * s**2 - 2 * s, -1.5 * s**2 + s + 0.5, 0.5 * s**2),
        (r, 3 * s - 2, 1 - 3 * s, s),
    )[order]
    return sum(c[k] * basis[k] for k in range(4)) / params.series_dt**order


def _tabulated(scene: Scene, params: Params, row: int, t, order: int):
    """The series' DOF, multiplied by the ramp r(t) with ``Start.RAMP`` (product rule)."""
    q = lambda k: _series(scene, params, row, t, k)
    if not _ramped(scene):
        return q(order)
    r = ramp(scene, params, t)
    return (r[0] * q(0), r[1] * q(0) + r[0] * q(1), r[2] * q(0) + 2 * r[1] * q(1) + r[0] * q(2))[
        order
    ]


def _dof(scene: Scene, params: Params, name: str, t, order: int):
    """A DOF's ``order``-th derivative at t, or None when the scene lacks it. On a structure
    the tank's sway is the ground's plus the structure's X (``params.structure_state``)."""
    if name == "sway" and scene.structure:
        x = params.structure_state[..., order]
        ground = _prescribed(scene, params, name, t, order)
        return x if ground is None else ground + x
    return _prescribed(scene, params, name, t, order)


def _prescribed(scene: Scene, params: Params, name: str, t, order: int):
    """The prescribed part of a DOF (harmonic or a series; the ground's sway on a
    structure), or None when the scene lacks it."""
    if not getattr(scene, name):
        return None
    row = _DOFS.index(name)
    if scene.motion_samples:
        return _tabulated(scene, params, row, t, order)
    amp = {"sway": params.amplitude, "heave": params.heave, "roll": params.roll}[name]
    return _harmonic(scene, params, amp, params.phase[..., row], t, order)


def _or0(q, like):
    return jnp.zeros_like(like) if q is None else q


def ground_acceleration(scene: Scene, params: Params, t):
    """x_g''(t) [m/s²]: the prescribed sway's acceleration (on a structure, the ground's);
    0 without sway."""
    return _or0(_prescribed(scene, params, "sway", t, 2), params.amplitude * t)


def structure_force(scene: Scene, params: Params, t):
    """F(t)/M [m/s²]: the harmonic force on the structure per its mass, F0/M r(t) sin(ωt + φ_x)
    (``params.structure_force``; ramped with ``Start.RAMP``)."""
    return _harmonic(scene, params, params.structure_force, params.phase[..., 0], t, 0)


def tank_pose(scene: Scene, params: Params, t):
    """(d [2] [m], θ [rad]) at time t: the pivot's displacement and the roll angle."""
    z = params.omega * t
    q = lambda name: _or0(_dof(scene, params, name, t, 0), z)
    return jnp.stack([q("sway"), q("heave")], axis=-1), q("roll")


def lab_velocity_of_pivot(scene: Scene, params: Params, t):
    """(d' [2] [m/s], θ' [rad/s]) at time t: the pivot's laboratory velocity and the roll
    rate (zeros for the DOFs the scene lacks)."""
    z = params.omega * t
    q = lambda name: _or0(_dof(scene, params, name, t, 1), z)
    return jnp.stack([q("sway"), q("heave")], axis=-1), q("roll")


def tank_position(scene: Scene, params: Params, t):
    """x_p(t) [m]: the sway A r(t) sin(ωt + φ_x); 0 without sway."""
    return _or0(_dof(scene, params, "sway", t, 0), params.amplitude * t)


def tank_velocity(scene: Scene, params: Params, t):
    """x_p'(t) [m/s]: A ω cos(ωt + φ_x), or its ramped form; 0 without sway."""
    return _or0(_dof(scene, params, "sway", t, 1), params.amplitude * t)


def tank_acceleration(scene: Scene, params: Params, t):
    """x_p''(t) [m/s²]; see the module docstring for the ramped form."""
    return _or0(_dof(scene, params, "sway", t, 2), params.amplitude * t)


def frame(scene: Scene, params: Params, t) -> Frame:
    """The tank frame at time t [s] (:class:`Frame`)."""
    g = params.gravity
    ax, ay = (_dof(scene, params, name, t, 2) for name in ("sway", "heave"))
    fx = g[..., 0] if ax is None else g[..., 0] - ax  # g − d''
    fy = g[..., 1] if ay is None else g[..., 1] - ay
    if not scene.roll:
        return Frame(jnp.stack([fx, fy], axis=-1), params.pivot, None, None)
    th, th1, th2 = (_dof(scene, params, "roll", t, k) for k in range(3))
    c, s = jnp.cos(th), jnp.sin(th)
    force = jnp.stack([c * fx + s * fy, -s * fx + c * fy], axis=-1)  # Rᵀ (g − d'')
    return Frame(force, params.pivot, th1, th2)


def body_force(scene: Scene, params: Params, t):
    """The body force at the pivot [2] [m/s²] at time t [s]: f_p = Rᵀ (g − d''), the force
    everywhere in a tank that does not roll ((A ω² sin(ωt), −g) for the paper's sway)."""
    return frame(scene, params, t).force


def affine_field(fr: Frame):
    """The affine part f_a of the body force as :func:`sphjax.equations.body_head` reads it:
    f_p [2] when the tank does not roll, else (f_p, p, θ'², θ'') [6]."""
    if fr.rate is None:
        return fr.force
    return jnp.concatenate([fr.force, fr.pivot, jnp.stack([fr.rate * fr.rate, fr.accel])])


def body_force_field(fr: Frame, x, v):
    """f(r, v) at positions x [n, 2] with velocities v [n, 2]: [n, 2] [m/s²]."""
    f = jnp.broadcast_to(fr.force[None, :], x.shape)
    if fr.rate is None:
        return f
    r = x - fr.pivot[None, :]
    w, wd = fr.rate, fr.accel
    # θ'² r − θ'' J r − 2 θ' J v, with −J (a, b) = (b, −a)
    fx = w * w * r[:, 0] + wd * r[:, 1] + 2.0 * w * v[:, 1]
    fy = w * w * r[:, 1] - wd * r[:, 0] - 2.0 * w * v[:, 0]
    return f + jnp.stack([fx, fy], axis=-1)


def lab_rest_velocity(scene: Scene, params: Params, x):
    """The tank-frame velocity [n, 2] at t = 0 of liquid at rest in the laboratory, at
    positions x [n, 2]: −Rᵀ d'(0) − θ'(0) J (r − p)."""
    t0 = jnp.zeros((), x.dtype)
    ux, uy = (_or0(_dof(scene, params, name, t0, 1), t0) for name in ("sway", "heave"))
    v = jnp.broadcast_to(-jnp.stack([ux, uy]).astype(x.dtype), x.shape)
    if scene.roll:
        th, th1 = (_dof(scene, params, "roll", t0, k) for k in range(2))
        c, s = jnp.cos(th), jnp.sin(th)
        v = jnp.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], axis=-1)
        r = x - params.pivot[None, :]
        v = v - th1 * jnp.stack([-r[:, 1], r[:, 0]], axis=-1)
    return v


def _bounds(scene: Scene, params: Params, name: str):
    """Upper bounds of (|q|, |q'|, |q''|) over time for a DOF the scene has.

    Harmonic: (Q, Q ω, Q ω²) without the ramp; with it, by the product rule with
    |r| ≤ 1, |r'| ≤ max r_s / T_r and |r''| ≤ max |r_ss| / T_r². A series: the B-spline
    is a convex combination of its coefficients, its derivative one of their first
    differences over Δ and its second derivative of their second differences over Δ²."""
    row = _DOFS.index(name)
    if scene.motion_samples:
        c = params.series[row]
        d1 = jnp.diff(c)
        q = (jnp.max(jnp.abs(c)), jnp.max(jnp.abs(d1)) / params.series_dt,
             jnp.max(jnp.abs(jnp.diff(d1))) / params.series_dt**2)  # fmt: skip
    else:
        amp = {"sway": params.amplitude, "heave": params.heave, "roll": params.roll}[name]
        w = params.omega
        q = (amp, amp * w, amp * w * w)
    if not _ramped(scene):
        return q
    inv_tr = params.omega / (2.0 * math.pi * scene.ramp_periods)
    r1, r2 = _RS_MAX * inv_tr, _RSS_MAX * inv_tr * inv_tr
    return q[0], r1 * q[0] + q[1], r2 * q[0] + 2 * r1 * q[1] + q[2]


def _structure_bound(scene: Scene, params: Params):
    """A bound of the structure's |X''| for the time-step limit (not known before the run):
    its drive, the ground's acceleration and the force per mass, amplified at resonance by
    1 / (2ζ_s + 0.04), as a structure with a damper's damping of 2 % at least would be. The
    acoustic limit is the smaller by a factor of about 50 in the paper's tanks (it governs
    unless |f| exceeds some 10³ g), so the bound need not be sharp."""
    drive = jnp.abs(params.structure_force)
    if scene.sway:
        drive = drive + _bounds(scene, params, "sway")[2]
    return drive / (2.0 * params.structure_damping + 0.04)


def max_body_force(scene: Scene, params: Params):
    """An upper bound of |f| over time and over the tank [m/s²] (for the time-step limit).

    |g| + |x_p''| + |y_p''| + (θ'² + |θ''|) R, R the tank corner farthest from the pivot,
    + 2 |θ'| c_s: a weakly compressible liquid moves well below its sound speed c_s.
    """
    g = jnp.sqrt(jnp.sum(params.gravity**2, axis=-1))
    for name in ("sway", "heave"):
        if getattr(scene, name):
            g = g + _bounds(scene, params, name)[2]
    if scene.structure:
        g = g + _structure_bound(scene, params)
    if scene.roll:
        px, py = params.pivot[..., 0], params.pivot[..., 1]
        far = jnp.sqrt(jnp.maximum(px**2, (scene.length - px) ** 2)
                       + jnp.maximum(py**2, (scene.height - py) ** 2))  # fmt: skip
        _, rate, accel = _bounds(scene, params, "roll")
        g = g + (rate**2 + accel) * far + 2.0 * rate * params.c_s
    return g
