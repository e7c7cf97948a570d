"""Closed forms of the paper (§II, §IV): liquids, ω1, Re, We, stability and Blasius; the
linear sloshing force on a swayed tank and moment on a rolled one; and the linear tank on a
structure (a tuned liquid damper) with its equivalent tuned-mass damper and Den Hartog's
optimum.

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
    "roll_moment",
    "sloshing_mass",
    "coupled_frequencies",
    "structure_response",
    "den_hartog",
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


def _sech(x: float) -> float:
    """1/cosh x without overflow."""
    e = math.exp(-abs(x))
    return 2.0 * e / (1.0 + e * e)


def _csch(x: float) -> float:
    """1/sinh x (x > 0) without overflow."""
    e = math.exp(-x)
    return 2.0 * e / (1.0 - e * e)


def roll_moment(length: float, depth: float, pivot_y: float, omega: float, g: float = G,
                modes: int = 200) -> float:  # fmt: skip
    """m(ω) [m⁴/s² per rad]: the moment about the pivot that the liquid exerts on a tank
    rolled as θ = Θ sin(ωt) (counter-clockwise) about a pivot on its centre line, ``pivot_y``
    above the floor, in linear potential theory at steady state: M = ρ m(ω) Θ sin(ωt) per
    metre of span, in phase with θ (the theory has no quadrature).

    With x from the tank's centre, y from the floor and p = ``pivot_y``, the laboratory's
    potential over the still domain is φ = θ' [−x (y − p)] + Σ_n sin(k_n x) Y_n(y, t),
    k_n = (2n − 1)π/L: the rigid rotation's potential (which meets the side walls' normal
    velocity −θ' (y − p)) and the antisymmetric modes, Y_n = A_n cosh(k_n y)/cosh(k_n H)
    + B_n cosh(k_n (H − y))/sinh(k_n H). The floor's condition ∂φ/∂y = θ' x fixes
    B_n = −2 X_n θ'/k_n, X_n = 4 (−1)^(n+1)/(k_n² L) the sine coefficients of x; the free
    surface's φ_tt + g φ_y = 0 at y = H gives

        A_n'' + ω_n² A_n = X_n [θ''' (H − p + 2/(k_n sinh k_n H)) + g θ'],
        ω_n² = g k_n tanh(k_n H).

    The moment on the tank is the weight's moment about the pivot less the rate of change of
    the liquid's angular momentum about it, M = −ρ g ∫x dA − dL/dt, with d/dt ∫x dA = ∫φ_x dA
    and L = ρ ∫(x φ_y − (y − p) φ_x) dA, each integral over the still domain in closed form.
    As ω → 0 it is the static moment of the weight whose surface stays level,
    g L H (L²/(12H) + H/2 − p) (the modes' sum gives the wedge's L³/12); for a pivot far
    below (p → −∞), m/p² → ω² L H κ(ω), the swayed tank's force
    (:func:`sway_force_factor`) times the lever. The first ``modes`` modes are summed."""
    L, H, p, w2 = length, depth, pivot_y, omega * omega
    # the rigid rotation's potential: ∫φ_x dA / θ', L / (ρ θ')
    mom = -L * (H * H / 2 - p * H)
    ang = L * (((H - p) ** 3 + p**3) / 3 - H * L * L / 12)
    for j in range(modes):
        k = (2 * j + 1) * math.pi / L
        kh = k * H
        sign = 1.0 if j % 2 == 0 else -1.0
        xn = 4.0 * sign / (k * k * L)
        th, sech, csch, half = math.tanh(kh), _sech(kh), _csch(kh), math.tanh(kh / 2)
        a = xn * (g - w2 * (H - p + 2.0 * csch / k)) / (g * k * th - w2)
        b = -2.0 * xn / k
        int_y = a * th / k + b / k  # ∫ Y dy / θ'
        int_yy = a * (H * th / k - (1.0 - sech) / (k * k)) + b * half / (k * k)  # ∫ y Y dy
        jump = a * (1.0 - sech) - b * half  # Y(H) − Y(0)
        mom += 2.0 * sign * int_y
        ang += 2.0 * sign * (jump / (k * k) - (int_yy - p * int_y))
    return -g * mom + w2 * ang


def sloshing_mass(length: float, depth: float, mode: int = 1) -> float:
    """m_n / m_l: the share of the liquid's mass that sloshes in the odd mode ``mode`` (1, 3,
    …) of a swayed tank, 8 tanh(k_n H) / (n² π² k_n H), k_n = nπ/L: the residues of
    :func:`sway_force_factor`, which is κ = 1 + Σ_n (m_n/m_l) ω² / (ω_n² − ω²), a rigid
    mass with a tuned mass m_n at ω_n per mode (Σ_n m_n = m_l). 8/π² ≈ 0.81 of a shallow
    tank sloshes in its first mode."""
    if mode < 1 or mode % 2 == 0:
        raise ValueError(f"mode={mode!r}: the swayed tank's force modes are the odd ones")
    k = mode * math.pi / length
    return 8.0 * math.tanh(k * depth) / (mode * mode * math.pi**2 * k * depth)


def _characteristic(length, depth, omega_s, mass_ratio, omega, modes, g=G):
    """ω_s² − ω² (1 + μ κ(ω)): zero at the free vibrations of the linear tank on the
    structure (:func:`coupled_frequencies`)."""
    kappa = sway_force_factor(length, depth, omega, g, modes)
    return omega_s**2 - omega**2 * (1.0 + mass_ratio * kappa)


def coupled_frequencies(length: float, depth: float, omega_s: float, mass_ratio: float,
                        modes: int = 200, g: float = G) -> tuple[float, float]:  # fmt: skip
    """The two natural frequencies [rad/s] about the first sloshing mode of an undamped
    structure (ω_s = √(k/M)) carrying the tank, liquid to structure mass ratio μ = m_l/M, in
    linear potential theory: the roots of −M ω² X + k X = F_l = m_l κ(ω) ω² X
    (:func:`sway_force_factor`), ω_s² = ω² (1 + μ κ(ω)), one below ω1 and one between ω1
    and ω3. ``modes = 1`` is the equivalent tuned-mass damper: the first mode's sloshing mass
    :func:`sloshing_mass` on a spring tuned to ω1, the rest of the liquid rigid. Found by
    bisection on each side of ω1 (κ has its pole there)."""
    k = math.pi / length
    w1 = math.sqrt(g * k * math.tanh(k * depth))
    w3 = math.sqrt(g * 3 * k * math.tanh(3 * k * depth))
    f = lambda w: _characteristic(length, depth, omega_s, mass_ratio, w, modes, g)
    roots = []
    for lo, hi in ((1e-6 * w1, w1 * (1 - 1e-12)), (w1 * (1 + 1e-12), w3 * (1 - 1e-12))):
        if f(lo) * f(hi) > 0:
            raise ValueError(f"no natural frequency in ({lo:.4g}, {hi:.4g}) rad/s")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
        roots.append(0.5 * (lo + hi))
    return roots[0], roots[1]


def structure_response(length: float, depth: float, omega_s: float, zeta_s: float,
                       mass_ratio: float, omega: float, modes: int = 200,
                       g: float = G) -> float:  # fmt: skip
    """|X| ω_s² / (F0/M): the dynamic amplification of a structure pushed by F0 sin(ωt),
    carrying the tank with inviscid linear liquid: 1 / |ω_s² − ω² (1 + μ κ(ω)) + 2iζ_s ω_s ω|
    times ω_s². Without liquid (μ = 0), the bare oscillator's."""
    re = _characteristic(length, depth, omega_s, mass_ratio, omega, modes, g)
    return omega_s**2 / math.hypot(re, 2.0 * zeta_s * omega_s * omega)


def den_hartog(mass_ratio: float) -> tuple[float, float]:
    """Den Hartog's optimal tuned-mass damper on an undamped structure pushed by a harmonic
    force (*Mechanical Vibrations*, 1956): the tuning f = ω_d/ω_s = 1/(1 + μ) and the damping
    ratio ζ_d = √(3μ / (8 (1 + μ)³)), μ the damper's mass over the structure's, for which the
    structure's amplification at its two fixed points is equal and maximal there, √(1 + 2/μ)."""
    mu = mass_ratio
    return 1.0 / (1.0 + mu), math.sqrt(3.0 * mu / (8.0 * (1.0 + mu) ** 3))
