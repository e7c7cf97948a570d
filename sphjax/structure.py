"""A tuned liquid damper: the tank on a one-degree-of-freedom structure (per metre of span).

A structure of mass M, stiffness k and damping c carries the tank; it stands on the ground,
whose sway x_g(t) is the scene's prescribed sway (harmonic, or a record such as an
earthquake's: :mod:`sphjax.motion`), and it may be pushed by a force F(t). Its displacement
X relative to the ground is the tank's sway, x_p = x_g + X. With the liquid's horizontal
load on the tank F_l (:mod:`sphjax.loads`), Newton's law for the structure and the tank,
M (x_g'' + X'') = −k X − c X' + F_l + F, reads per its mass

    X'' = −ω_s² X − 2 ζ_s ω_s X' + μ F_l / m_l + F/M − x_g'',

with ω_s = √(k/M), ζ_s = c / (2 M ω_s) and μ = m_l / M the liquid's mass over the
structure's (``Params.structure_omega``, ``structure_damping``, ``mass_ratio``,
``structure_force``): all traced, so a batch can vary them and ``jax.grad`` differentiate
with respect to them.

**The liquid's load from the step's rates.** The fluid pairs' forces cancel in pairs (the
symmetric SPH forms), so the walls' force on the liquid is m Σ_a (a_a − f_a), the particles'
accelerations less the body force, and F_l / m_l = −⟨a_x − f_x⟩, the mean over the
particles: no second pass over the ghost pairs (checked against
:func:`sphjax.loads.wall_loads` in ``tests/test_structure.py``).

**Time integration.** X joins the particles' kick-drift-kick step
(:mod:`sphjax.integrate`) with the same half kicks and the same first-order prediction of the
velocity at the new point: U½ = U + Δt/2 A, X' = X + Δt U½, U_p = U½ + Δt/2 A; the rates at
the new point then give A' and U' = U½ + Δt/2 A'. The liquid's rates at the new point need
the tank's acceleration there, which depends on them through the liquid's load: the step
takes the acceleration of the step before, A (an explicit, staggered coupling). Its error
in A' is μ (A' − A) = O(μ Δt): the scheme stays consistent, and first order in this one term
only (against 10⁵ steps a period, far below the sloshing's own errors). The error is fed
back multiplied by up to μ (the liquid's added mass, at most its mass, over the
structure's), so the coupling is stable for μ < 1; ``Params`` refuses μ ≥
:data:`sphjax.config.MASS_RATIO_MAX` (0.5). An implicit coupling (iterating each step's
rates) would cost one force evaluation per iteration for mass ratios dampers do not use.
"""

from __future__ import annotations

import jax.numpy as jnp

from .config import Params, Scene
from .motion import frame, ground_acceleration, structure_force

__all__ = ["bind", "acceleration", "liquid_force", "structure_energy"]


def bind(scene: Scene, params: Params, structure_state) -> Params:
    """``params`` with the structure's state (X, X', X'') [3] at the time to be evaluated
    (the tank's sway then follows it); ``params`` itself without a structure."""
    if not scene.structure:
        return params
    return params.replace(structure_state=structure_state)


def liquid_force(scene: Scene, params: Params, t, dvdt):
    """F_l / m_l [m/s²]: the liquid's horizontal load on the tank per the liquid's mass, from
    the accelerations ``dvdt`` [n, 2] at time t (evaluated with ``params``' structure
    state): −⟨a_x − f_x⟩ (module docstring)."""
    return frame(scene, params, t).force[0] - jnp.mean(dvdt[:, 0])


def acceleration(scene: Scene, params: Params, t, dvdt):
    """X'' [m/s²] at time t from the particles' accelerations ``dvdt`` there, with X and X'
    from ``params.structure_state`` (module docstring)."""
    x, u = params.structure_state[0], params.structure_state[1]
    w, z = params.structure_omega, params.structure_damping
    return (
        -w * w * x
        - 2.0 * z * w * u
        + params.mass_ratio * liquid_force(scene, params, t, dvdt)
        + structure_force(scene, params, t)
        - ground_acceleration(scene, params, t)
    )


def structure_energy(params: Params, state, liquid_mass):
    """(kinetic ½ M X'² relative to the ground, elastic ½ k X²) [J/m] of structure states
    [..., 3], with M = m_l / μ (``liquid_mass`` m_l [kg/m]; μ > 0)."""
    m = liquid_mass / params.mass_ratio
    w = params.structure_omega
    return 0.5 * m * state[..., 1] ** 2, 0.5 * m * (w * state[..., 0]) ** 2
