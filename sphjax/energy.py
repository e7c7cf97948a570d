"""The liquid's energy budget in the tank frame, and the tank's power into it (per metre of
span).

In the tank frame the liquid's kinetic energy K = ½ m Σ |v|² and elastic energy
E = m Σ e(ρ) change as

    d(K + E)/dt = P_f − D + (error),

- P_f = m Σ v · f(r, v): the power of the body force (gravity and the frame's inertial
  forces; the Coriolis term does no work): the tank's drive, seen from the tank;
- D = −m Σ v · a_ν ≥ 0: the viscous dissipation, a_ν the viscous part of the pair sums
  (fluid and ghost pairs: the walls are at rest in the tank frame), computed by the pair
  kernel with the pressures set to zero. It is the physical viscosity's (Cleary or Morris,
  ``D_physical``) or Monaghan's artificial one (``D_artificial``), whichever the scene has;
- e(ρ) = ∫ P/ρ² dρ = (c_s²/γ) [(x^(γ−1) − 1)/(γ − 1) + 1/x − 1], x = 1 + δ (Tait, eq. 6):
  the pressure terms of the pair sums exchange K and E without loss (the symmetric SPH
  form), so what is left is the time step's error, δ-SPH's and the ghost walls'.

:func:`budget_closure` integrates the records over each period: the closure error is
Δ(K + E) − ∫ (P_f − D) dt, reported against ∫ P_f⁺ dt, the drive's work in the period.

The work the tank does on the liquid in the laboratory, P_tank = F_w·V_p + θ' M_w
(F_w, M_w the walls' force and moment on the liquid, :mod:`sphjax.loads`; V_p the pivot's
velocity), is what a damper designer reads: over a steady cycle it equals the energy the
liquid dissipates, E_d = ∮ P_tank dt.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from . import pairs
from .config import GhostPressure, Params, Scene, Viscosity
from .eos import GAMMA
from .forces import pair_inputs
from .loads import tank_loads
from .motion import body_force_field, frame, lab_velocity_of_pivot
from .neighbours import Neighbours

__all__ = ["TERMS", "elastic_energy", "viscous_accelerations", "energy_terms", "tank_power",
           "budget_closure"]  # fmt: skip

# The records of :func:`energy_terms` (one of the two dissipations, by the scene's viscosity).
TERMS = ("kinetic", "elastic", "body_power", "D_physical", "D_artificial", "tank_power")


def elastic_energy(params: Params, delta):
    """m Σ e(ρ) [J/m]: the elastic energy of the Tait liquid (module docstring)."""
    c2 = params.c_s * params.c_s
    # x^(γ−1) − 1 and 1/x − 1 written without their cancellation (δ ~ 1e-3 in float32)
    grow = jnp.expm1((GAMMA - 1.0) * jnp.log1p(delta)) / (GAMMA - 1.0)
    return jnp.sum((c2 / GAMMA) * (grow - delta / (1.0 + delta)))


def viscous_accelerations(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """The viscous part of the pair sums [n, 2] [m/s²]: the pair kernel with every pressure
    (and the ghosts' hydrostatic head) set to zero."""
    if scene.viscosity is Viscosity.NONE:
        return jnp.zeros_like(x)
    fields, fams, scal, _ = pair_inputs(scene, params, x, v, delta, t)
    fields = fields.at[:, 4].set(0.0).at[:, 7].set(0.0)
    mirror = dataclasses.replace(scene, ghost_pressure=GhostPressure.MIRROR)
    ax, ay, _ = pairs.pair_forces(mirror, nb.band_capacity, fields, nb.idx, fams, scal)
    return jnp.stack([ax, ay], axis=-1)


def tank_power(scene: Scene, params: Params, t, loads: dict):
    """P_tank [W/m]: the power of the walls' force and moment on the liquid, with the
    walls' laboratory velocity (module docstring); ``loads`` the liquid's load on the tank
    (:func:`sphjax.loads.lab_loads`), the opposite of the walls' on the liquid."""
    vp, rate = lab_velocity_of_pivot(scene, params, t)
    return -(jnp.sum(loads["force"] * vp) + rate * loads["moment"])


def energy_terms(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours,
                 loads: dict | None = None) -> dict:  # fmt: skip
    """The budget's terms at one time [J/m, W/m]: ``kinetic``, ``elastic``, ``body_power``
    (P_f), ``dissipation`` (D, under ``D_physical`` or ``D_artificial``) and ``tank_power``.
    ``loads``: the tank's loads at this time (:func:`sphjax.loads.tank_loads`), when the
    caller has them already."""
    if loads is None:
        loads = tank_loads(scene, params, x, v, delta, t, nb)
    mass = params.rho0 * scene.volume
    f = body_force_field(frame(scene, params, t), x, v)
    a_nu = viscous_accelerations(scene, params, x, v, delta, t, nb)
    name = "D_artificial" if scene.viscosity is Viscosity.ARTIFICIAL else "D_physical"
    return {
        "kinetic": 0.5 * mass * jnp.sum(v * v),
        "elastic": mass * elastic_energy(params, delta),
        "body_power": mass * jnp.sum(v * f),
        name: -mass * jnp.sum(v * a_nu),
        "tank_power": tank_power(scene, params, t, loads),
    }


def _integral(t, y):
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def budget_closure(t, terms: dict, period: float) -> list[dict]:
    """Per whole period of the records (numpy): Δ(K + E), ∫ P_f dt, ∫ D dt, the closure error
    Δ(K + E) − ∫ (P_f − D) dt and its share of ∫ P_f⁺ dt; and E_d = ∮ P_tank dt."""
    t = np.asarray(t, np.float64)
    energy = np.asarray(terms["kinetic"], np.float64) + np.asarray(terms["elastic"], np.float64)
    d = np.asarray(terms.get("D_physical", terms.get("D_artificial")), np.float64)
    pf = np.asarray(terms["body_power"], np.float64)
    pt = np.asarray(terms["tank_power"], np.float64)
    out = []
    k = 0
    tol = 1e-6 * period  # the records' clock rounding (sphjax.tank.WINDOW_TOLERANCE)
    while (k + 1) * period <= t[-1] + tol:
        sel = (t >= k * period - tol) & (t <= (k + 1) * period + tol)
        ts = t[sel]
        if len(ts) >= 3:
            drive, loss = _integral(ts, pf[sel]), _integral(ts, d[sel])
            change = float(energy[sel][-1] - energy[sel][0])
            err = change - (drive - loss)
            positive = _integral(ts, np.maximum(pf[sel], 0.0))
            out.append(dict(period=k + 1, energy_change=change, body_work=drive,
                            dissipated=loss, closure_error=err,
                            closure_share=err / positive if positive > 0 else None,
                            tank_work=_integral(ts, pt[sel])))  # fmt: skip
        k += 1
    return out
