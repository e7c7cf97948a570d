"""The liquid's energy budget (sphjax.energy).

- the Tait liquid's elastic energy against a quadrature of ∫ P/ρ² dρ;
- a swaying glycerine tank (0.2 m × 0.03 m, 6 rows, at ω/ω1 = 1 ramped in over a period,
  3 periods recorded 200 times a period): in each period the change of K + E equals the
  body force's work less the viscous dissipation within 2 % of the drive's work (measured
  0.9-1.5 %), the dissipation is ≥ 0 at every record, and the tank's work in the
  laboratory is positive.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from sphjax import scenes
from sphjax.config import Params
from sphjax.driver import run
from sphjax.energy import budget_closure, elastic_energy, energy_terms
from sphjax.tank import plan_case


def test_elastic_energy_is_the_integral_of_p_over_rho_squared():
    params = Params.make(c_s=12.0, rho0=1000.0, dtype=jnp.float32)
    for d in (-0.01, 0.002, 0.03):
        rho = np.linspace(1.0, 1.0 + d, 20001)  # ρ/ρ0
        p = 144.0 / 7.0 * (rho**7 - 1.0)  # Tait, P/ρ0 (eq. 6)
        want = np.trapezoid(p / rho**2, rho)
        got = float(elastic_energy(params, jnp.asarray([d], jnp.float32)))
        assert abs(got - want) <= 1e-3 * abs(want), (d, got, want)


@dataclasses.dataclass(frozen=True)
class Budget:
    needs_neighbours = True

    def __call__(self, scene, params, s, nb):
        return energy_terms(scene, params, s.x, s.v, s.delta, s.t, nb)


def test_the_budget_closes_per_period():
    scene, params = scenes.sloshing_tank(
        length=0.2, depth=0.03, height=0.1, rows=6, amplitude=0.006, omega_ratio=1.0,
        start="ramp", ramp_periods=1,
    )  # fmt: skip
    n, dt, every = plan_case(scene, params, 3, 200, 1.0)
    res = run(scene, params, n_steps=n, dt=dt, record_every=every, observe=Budget())
    r = {k: np.asarray(v) for k, v in res.records.items()}
    rows = budget_closure(r["t"], r, 2 * math.pi / float(params.omega))
    assert len(rows) == 3
    for row in rows:
        assert abs(row["closure_share"]) <= 0.02, row
        assert row["dissipated"] > 0 and row["tank_work"] > 0, row
    assert np.min(r["D_physical"]) >= 0.0
