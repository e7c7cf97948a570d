"""Declarative cases: each returns (scene, params) for a standard problem.

All lengths in metres. Every factory chooses a resolution by a count of particles across a
characteristic length so that the lattice fills the fluid exactly (rows × dx = depth).
"""

from __future__ import annotations

import math

from .config import Block, Params, Scene, Start, Viscosity, Wall, WallCondition
from .kernels import Kernel

__all__ = ["hydrostatic", "dam_break", "poiseuille", "couette", "sloshing_tank"]

G = 9.81


def hydrostatic(
    *,
    depth: float = 0.06,
    length: float = 0.3,
    height: float = 0.15,
    rows: int = 10,
    kernel: Kernel = Kernel.GAUSSIAN,
    alpha: float | None = None,
    h_factor: float | None = None,
    dtype=None,
):
    """Liquid at rest in a closed tank; c_s = 10 · 2√(gH) (paper §IV-A), artificial viscosity.

    Defaults per kernel, measured (0.12 m tank, 10 rows, 1.5 s): the Gaussian at the paper's
    h = 1.33 dx is still with α = 0.02. Wendland C2 is not: at α = 0.02 the tank starts moving
    (0.02-0.14 m/s by 1.5 s for h = 1.33-2 dx); at h = 1.5 dx and α = 0.05 the speed stays at
    2e-4 m/s and the bottom pressure within 0.2 %, so those are its defaults here.
    """
    wendland = Kernel(kernel) is Kernel.WENDLAND_C2
    alpha = (0.05 if wendland else 0.02) if alpha is None else alpha
    h_factor = (1.5 if wendland else 1.33) if h_factor is None else h_factor
    dx = depth / rows
    length = round(length / dx) * dx
    scene = Scene(
        length=length,
        height=height,
        fluid=(Block(0.0, 0.0, length, depth),),
        dx=dx,
        kernel=kernel,
        h_factor=h_factor,
        viscosity=Viscosity.ARTIFICIAL,
        wall_condition=WallCondition.NO_SLIP,
    )
    params = Params.make(alpha=alpha, c_s=20.0 * math.sqrt(G * depth), dtype=dtype)
    return scene, params


def dam_break(
    *,
    a: float = 0.05715,
    rows: int = 40,
    tank_length: float = 5.0,
    tank_height: float = 2.5,
    kernel: Kernel = Kernel.GAUSSIAN,
    alpha: float = 0.02,
    wall_condition: WallCondition = WallCondition.FREE_SLIP,
    dtype=None,
):
    """Martin & Moyce (1952) n² = 2: a column a wide and 2a high collapsing at t = 0 in a
    tank ``tank_length``·a long; free-slip walls (by default), artificial viscosity α
    (water). ``rows`` particles over the column height 2a (dx = 2a/rows)."""
    dx = 2.0 * a / rows
    scene = Scene(
        length=tank_length * a,
        height=tank_height * a,
        fluid=(Block(0.0, 0.0, a, 2.0 * a),),
        dx=dx,
        kernel=kernel,
        viscosity=Viscosity.ARTIFICIAL,
        wall_condition=wall_condition,
    )
    c_s = 10.0 * math.sqrt(2.0 * G * 2.0 * a)  # ten times the largest free-fall speed
    params = Params.make(alpha=alpha, c_s=c_s, rho0=1000.0, dtype=dtype)
    return scene, params


def _channel(width, rows, columns, kernel, h_factor, viscosity, wall_condition):
    """Scene of a channel [0, columns·dx] × [0, width], periodic in x, walls at y = 0, width.

    ``columns=None`` takes at least 12 columns and more when the neighbour cutoff needs them
    (the periodic length must exceed two cutoffs: h_factor ≳ 1.8 with the Gaussian).
    """
    dx = width / rows
    if columns is None:
        probe = Scene(
            length=width,
            height=width,
            fluid=(Block(0.0, 0.0, width, width),),
            dx=dx,
            kernel=kernel,
            h_factor=h_factor,
        )
        columns = max(12, math.ceil(2.0 * probe.cutoff / dx + 0.5))
    return Scene(
        length=columns * dx,
        height=width,
        fluid=(Block(0.0, 0.0, columns * dx, width),),
        dx=dx,
        walls=frozenset({Wall.BOTTOM, Wall.TOP}),
        periodic_x=True,
        kernel=kernel,
        h_factor=h_factor,
        viscosity=viscosity,
        wall_condition=wall_condition,
    )


def poiseuille(
    *,
    width: float = 1e-3,
    rows: int = 20,
    columns: int | None = None,
    nu: float = 1e-6,
    force: float = 1e-4,
    wall_condition: WallCondition = WallCondition.NO_SLIP,
    viscosity: Viscosity = Viscosity.CLEARY,
    h_factor: float = 1.33,
    eps: float = 0.01,
    kernel: Kernel = Kernel.GAUSSIAN,
    dtype=None,
):
    """Body-force-driven flow between no-slip plates y = 0 and y = width, periodic in x
    (Morris, Fox & Zhu 1997, §5.1: width 1 mm, ν = 1e-6 m²/s, F = 1e-4 m/s²).

    ``columns=None``: 12, or more where the cutoff of ``h_factor`` needs a longer period.
    ``viscosity`` is CLEARY (eq. 2) or MORRIS; ``eps`` is the ε of 1/(r² + ε h²).
    """
    scene = _channel(width, rows, columns, kernel, h_factor, viscosity, wall_condition)
    u_max = force * width**2 / (8.0 * nu)
    params = Params.make(
        rho0=1000.0,
        mu=1000.0 * nu,
        c_s=max(10.0 * u_max, 1e-3),
        gravity=(force, 0.0),
        eps=eps,
        dtype=dtype,
    )
    return scene, params


def couette(
    *,
    width: float = 1e-3,
    rows: int = 20,
    columns: int | None = None,
    nu: float = 1e-6,
    wall_speed: float = 2.5e-5,
    wall_condition: WallCondition = WallCondition.NO_SLIP,
    viscosity: Viscosity = Viscosity.CLEARY,
    h_factor: float = 1.33,
    eps: float = 0.01,
    kernel: Kernel = Kernel.GAUSSIAN,
    dtype=None,
):
    """Flow between a still plate y = 0 and one moving at ``wall_speed`` at y = width
    (Morris, Fox & Zhu 1997, §5.2), periodic in x, started from rest.

    Same scene as :func:`poiseuille` for the same geometry and options (one compilation).
    """
    scene = _channel(width, rows, columns, kernel, h_factor, viscosity, wall_condition)
    params = Params.make(
        rho0=1000.0,
        mu=1000.0 * nu,
        c_s=max(10.0 * wall_speed, 1e-3),
        gravity=(0.0, 0.0),
        wall_velocity=(0.0, 0.0, 0.0, wall_speed),
        eps=eps,
        dtype=dtype,
    )
    return scene, params


def sloshing_tank(
    *,
    length: float = 1.0,
    depth: float = 0.06,
    height: float = 0.3,
    dx: float | None = None,
    rows: int = 15,
    rho0: float = 1261.0,
    mu: float = 0.934,
    amplitude: float = 0.03,
    omega: float | None = None,
    omega_ratio: float = 1.2,
    wall_condition: WallCondition = WallCondition.NO_SLIP,
    kernel: Kernel = Kernel.GAUSSIAN,
    start: Start = Start.TANK_REST,
    ramp_periods: float = 2.0,
    heave: float = 0.0,
    roll: float = 0.0,
    phase=(0.0, 0.0, 0.0),
    pivot=None,
    structure: bool = False,
    structure_omega: float | None = None,
    structure_damping: float = 0.0,
    mass_ratio: float = 0.0,
    structure_force: float = 0.0,
    dtype=None,
):
    """The paper's swaying tank (§II): liquid of depth H in a tank L long, swayed as
    x_T = A sin(ωt); defaults are glycerine (Table I) at ω/ω1 = 1.2, no-slip walls.

    ``heave`` A_y [m] and ``roll`` Θ [rad] add heave and roll at the same ω
    (:mod:`sphjax.motion`), with ``phase`` (φ_x, φ_y, φ_θ) [rad], about ``pivot`` (x, y) [m]
    in tank coordinates (default: the tank's centre). ``amplitude = 0`` leaves the sway out.

    ``structure``: the tank rides a 1-DOF structure (:mod:`sphjax.structure`) of natural
    frequency ``structure_omega`` [rad/s] (default ω1: tuned to the first sloshing mode),
    damping ratio ``structure_damping``, liquid-to-structure mass ratio ``mass_ratio``, pushed
    by ``structure_force`` F0/M [m/s²] sin(ωt + φ_x); the sway, if ``amplitude > 0``, is then
    the ground's.

    ω1 follows the depth: ω1 = √(g k tanh(kH)), k = π/L (eq. 1). c_s = 10 · 2√(gH).

    ``start`` (:class:`~sphjax.config.Start`): ``"tank-rest"`` (default, still liquid at rest
    relative to the tank), ``"lab-rest"`` (at rest in the laboratory: uniform −Aω in the tank
    frame) or ``"ramp"`` (the amplitude ramped smoothly from 0 over the first
    ``ramp_periods`` excitation periods, see :mod:`sphjax.motion`). The start is part of the
    scene, so :func:`sphjax.initial_state` and :func:`sphjax.run` follow it.
    """
    dx = depth / rows if dx is None else dx
    k = math.pi / length
    w1 = math.sqrt(G * k * math.tanh(k * depth))
    if omega is None:
        omega = omega_ratio * w1
    scene = Scene(
        length=length,
        height=height,
        fluid=(Block(0.0, 0.0, length, depth),),
        dx=dx,
        kernel=kernel,
        viscosity=Viscosity.CLEARY,
        wall_condition=wall_condition,
        sway=amplitude > 0 or not (heave > 0 or roll > 0 or structure),
        structure=structure,
        heave=heave > 0,
        roll=roll > 0,
        start=start,
        ramp_periods=ramp_periods,
    )
    params = Params.make(
        rho0=rho0,
        mu=mu,
        c_s=20.0 * math.sqrt(G * depth),
        amplitude=amplitude,
        omega=omega,
        heave=heave,
        roll=roll,
        phase=phase,
        pivot=(0.5 * length, 0.5 * height) if pivot is None else pivot,
        structure_omega=w1 if structure_omega is None else structure_omega,
        structure_damping=structure_damping,
        mass_ratio=mass_ratio,
        structure_force=structure_force,
        dtype=dtype,
    )
    return scene, params
