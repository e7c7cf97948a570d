"""Closed forms of the paper (§II, §IV): liquids, ω1, Re, We, stability and Blasius; and the
linear sloshing force on a swayed tank.

Table I liquids (SI): ρ [kg/m³], μ [Pa s], σ [N/m]. Characteristic length H (the still
depth) and velocity √(gH) (paper §II-B).
"""

from __future__ import annotations

import dataclasses
import math

G = 9.81

__all__ = [
    "Liquid",
    "LIQUIDS",
    "omega1",
    "reynolds",
    "weber",
    "max_stable_reynolds",
    "max_stable_dx",
    "min_particles",
    "blasius_thickness",
    "sway_force_factor",
]


@dataclasses.dataclass(frozen=True)
class Liquid:
    name: str
    rho: float  # [kg/m³]
    mu: float  # [Pa s]
    sigma: float  # [N/m]

    @property
    def nu(self) -> float:
        """Kinematic viscosity [m²/s]."""
        return self.mu / self.rho


LIQUIDS = {
    "water": Liquid("water", 998.0, 8.94e-4, 0.0728),
    "oil": Liquid("oil", 900.0, 0.045, 0.033),  # sunflower oil
    "glycerine": Liquid("glycerine", 1261.0, 0.934, 0.064),
}


def liquid(name: str) -> Liquid:
    try:
        return LIQUIDS[name]
    except KeyError:
        raise ValueError(f"unknown liquid {name!r}: choose one of {', '.join(LIQUIDS)}") from None


def omega1(length: float, depth: float, g: float = G) -> float:
    """First sloshing frequency [rad/s] from ω² = g k tanh(k H), k = π/L (eq. 1)."""
    k = math.pi / length
    return math.sqrt(g * k * math.tanh(k * depth))


def reynolds(depth: float, nu: float, g: float = G) -> float:
    """Re = H √(gH) / ν (paper §II-B)."""
    return depth * math.sqrt(g * depth) / nu


def weber(depth: float, rho: float, sigma: float, g: float = G) -> float:
    """We = ρ (√(gH))² H / σ = ρ g H² / σ (paper Table I)."""
    return rho * g * depth**2 / sigma


def max_stable_reynolds(
    depth: float,
    dx: float,
    *,
    alpha_min: float = 0.01,
    h_factor: float = 1.33,
    mach_factor: float = 10.0,
) -> float:
    """The highest Re a resolution supports (eqs. 7-8).

    The viscosity must not be below that of Monaghan's term at α = 0.01 (eq. 7,
    ν ≥ α h c_s / 8) with c_s = 10 u_max and u_max = 2√(gH): Re ≲ 30 H / dx with the defaults.
    """
    c_over_sqrt_gh = mach_factor * 2.0
    return 8.0 * depth / (alpha_min * h_factor * dx * c_over_sqrt_gh)


def max_stable_dx(depth: float, re: float, **kw) -> float:
    """The coarsest dx [m] at which Re is stable (inverse of :func:`max_stable_reynolds`)."""
    return max_stable_reynolds(depth, 1.0, **kw) / re


def min_particles(length: float, depth: float, re: float, **kw) -> float:
    """Particles needed to fill L × H at :func:`max_stable_dx` (paper §IV-A table)."""
    dx = max_stable_dx(depth, re, **kw)
    return length * depth / dx**2


def blasius_thickness(x: float, depth: float, re: float) -> float:
    """Laminar boundary-layer thickness δ ≈ √(2 x H / Re) at distance x [m] (eq. 9)."""
    return math.sqrt(2.0 * x * depth / re)


def sway_force_factor(length: float, depth: float, omega: float, g: float = G, modes=200):
    """The liquid's horizontal force on a tank swayed as x_T = A sin(ωt), in linear potential
    theory at steady state, as a multiple of the rigid-mass force: F_x = κ(ω) M A ω² sin(ωt),
    M = ρ L H per metre of span, with

        κ(ω) = 1 + Σ_{m odd} 8 tanh(k_m H) ω² / (m² π² k_m H (ω_m² − ω²)),
        k_m = m π / L,   ω_m² = g k_m tanh(k_m H)

    (the tank frame's potential expanded in the antisymmetric modes, and the force as the
    rate of change of the liquid's momentum; Faltinsen & Timokha, *Sloshing*, 2009, §5).
    κ → 1 as ω → 0, the liquid moving as a rigid mass; it changes sign through each odd
    mode's resonance. The first ``modes`` odd modes are summed (their terms fall as m⁻³)."""
    total = 1.0
    for j in range(modes):
        m = 2 * j + 1
        k = m * math.pi / length
        th = math.tanh(k * depth)
        wm2 = g * k * th
        total += 8.0 * th * omega**2 / (m * m * math.pi**2 * k * depth * (wm2 - omega**2))
    return total
