"""The liquid's loads on the tank against closed forms, and their table.

1. **Sway force over frequency.** The paper's tank (L = 1 m, H = 0.06 m, glycerine, free-slip
   walls: the potential theory's conditions) swayed as x_T = A r(t) sin(ωt), ramped in over
   2 periods, at ω/ω1 away from the resonances. The force's component at ω, fitted by least
   squares over the last 3 periods (with the first mode's free oscillation at ω1 fitted
   beside it, and a constant), against linear theory's F_x = κ(ω) M A ω² sin(ωt)
   (:func:`sphjax.theory.sway_force_factor`); the lowest frequency is the rigid-mass limit
   κ → 1.
2. **Hydrostatic wall pressure at rest.** Sensors on the floor and the side walls of the still
   tank, against ρ g (H − y).
3. **Roll moment at low frequency.** Rolled by Θ = 2° at ω/ω1 = 0.1 about a pivot on the
   floor's centre and 0.1 m below it: the moment's component in phase with θ against the
   static moment of the weight, W (L²/(12H) + H/2 − p_y) Θ (the surface level in the
   laboratory).
3b. **Roll moment over frequency.** Rolled by small Θ (linear waves) at ω/ω1 away from the
   resonances, ramped in over 2 periods, about a pivot 0.1 m below the floor's centre (and
   on it): the moment's component at ω over the next 3 periods (fitted as the force is)
   against linear potential theory's ρ m(ω) Θ (:func:`sphjax.theory.roll_moment`).
4. **The energy budget** of the paper's glycerine case (A = 0.03 m, ω/ω1 = 1.2, no-slip, from
   tank rest, 3 periods) with each kernel: per period the closure error
   Δ(K + E) − ∫ (P_f − D) dt against the drive's work, the dissipated energy and the tank's
   work E_d with the equivalent damping ζ_eq (:mod:`sphjax.energy`).

    python benchmarks/loads_validation.py --json docs/loads.json     # ≈ 10 min of one core
    python benchmarks/loads_validation.py --report docs/loads.json   # the tables into docs/loads.md

``--rows`` sets H/dx (default 12, the accurate preset); ``--quick`` runs H/dx = 6 and three
frequencies; ``--only NAME`` measures one table (its JSON then holds that one, and
``--report`` rewrites that region alone):

    python benchmarks/loads_validation.py --only roll_frequency --json docs/loads-roll.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from docs_tables import DOCS, add_arguments, markdown_table, meta, report, write_json  # noqa: E402

from sphjax import scenes  # noqa: E402
from sphjax.config import WallCondition  # noqa: E402
from sphjax.driver import run  # noqa: E402
from sphjax.loads import wall_pressure  # noqa: E402
from sphjax.tank import TankLoads, plan_case  # noqa: E402
from sphjax.theory import G, omega1, roll_moment, sway_force_factor  # noqa: E402

LENGTH, DEPTH, RHO, MU = 1.0, 0.06, 1261.0, 0.934
RATIOS = (0.3, 0.5, 0.7, 1.4, 2.0)
QUICK_RATIOS = (0.5, 0.7, 1.4)
ROLL_RATIOS = (0.5, 0.7, 1.4, 2.0)
RAMP, FIT = 2, 3  # periods of ramp, then periods fitted
RECORDS_PER_PERIOD = 400


def amplitude_for(ratio: float) -> float:
    """A [m]: A/L = 0.005 near the first mode (linear waves); 0.02 below ω/ω1 = 0.6, where
    the waves stay small and the force M A ω² needs the larger A to stand above the
    pressure noise."""
    return 0.02 if ratio < 0.6 else 0.005


def fit_component(t, f, omega, omega_free):
    """(in-phase, quadrature) amplitudes [N/m] of f at ω (f ≈ a sin ωt + b cos ωt + ...),
    the free mode at ``omega_free`` and a constant fitted beside it."""
    cols = [np.sin(omega * t), np.cos(omega * t), np.ones_like(t)]
    if abs(omega_free / omega - 1.0) > 0.1:
        cols += [np.sin(omega_free * t), np.cos(omega_free * t)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1), f, rcond=None)
    return float(coef[0]), float(coef[1])


def sway_case(ratio: float, rows: int) -> dict:
    w1 = omega1(LENGTH, DEPTH)
    omega = ratio * w1
    amp = amplitude_for(ratio)
    scene, params = scenes.sloshing_tank(
        length=LENGTH, depth=DEPTH, rows=rows, rho0=RHO, mu=MU, amplitude=amp, omega=omega,
        wall_condition=WallCondition.FREE_SLIP, start="ramp", ramp_periods=RAMP,
    )  # fmt: skip
    period = 2 * math.pi / omega
    t0 = time.perf_counter()
    n, dt, every = plan_case(scene, params, RAMP + FIT, RECORDS_PER_PERIOD, 1.0)
    res = run(scene, params, n_steps=n, dt=dt, record_every=every, observe=TankLoads((0.5,)))
    wall = time.perf_counter() - t0
    t = np.asarray(res.records["t"], np.float64)
    fx = np.asarray(res.records["force"], np.float64)[:, 0]
    keep = t > RAMP * period
    a, b = fit_component(t[keep], fx[keep], omega, w1)
    rigid = RHO * LENGTH * DEPTH * amp * omega**2
    kappa = sway_force_factor(LENGTH, DEPTH, omega)
    return dict(
        omega_ratio=ratio, amplitude=amp, rows=rows, particles=scene.n_particles,
        kappa_theory=kappa, kappa_sph=a / rigid, quadrature=b / rigid,
        error=(a / rigid - kappa) / abs(kappa), rigid_force=rigid, steps=int(res.n_steps),
        wall_s=wall,
    )  # fmt: skip


def roll_angle_for(ratio: float) -> float:
    """Θ [degrees] of a roll at ω/ω1: the tilted floor drives the first mode as a sway of
    g Θ / ω² would, so Θ is smaller than A/L by far for waves as linear (0.1° near the first
    mode, 0.2° beyond)."""
    return 0.1 if 0.6 < ratio < 1.6 else 0.2


def roll_case(pivot_y: float, rows: int, ratio: float = 0.1, degrees: float = 2.0,
              ramp: float = 0.5, fit: float = 1.0) -> dict:  # fmt: skip
    """The moment's component at ω (in phase with θ, and in quadrature) of the tank rolled by
    ``degrees`` at ω/ω1 = ``ratio`` about (L/2, ``pivot_y``), over ``fit`` periods after a
    ramp of ``ramp``, against the static moment and linear theory."""
    w1 = omega1(LENGTH, DEPTH)
    omega, theta = ratio * w1, math.radians(degrees)
    scene, params = scenes.sloshing_tank(
        length=LENGTH, depth=DEPTH, rows=rows, rho0=RHO, mu=MU, amplitude=0.0, roll=theta,
        omega=omega, pivot=(LENGTH / 2, pivot_y), wall_condition=WallCondition.FREE_SLIP,
        start="ramp", ramp_periods=ramp,
    )  # fmt: skip
    n, dt, every = plan_case(scene, params, ramp + fit, RECORDS_PER_PERIOD, 1.0)
    t0 = time.perf_counter()
    res = run(scene, params, n_steps=n, dt=dt, record_every=every, observe=TankLoads((0.5,)))
    wall = time.perf_counter() - t0
    t = np.asarray(res.records["t"], np.float64)
    m = np.asarray(res.records["moment"], np.float64)
    keep = t > ramp * 2 * math.pi / omega
    a, b = fit_component(t[keep], m[keep], omega, w1)
    static = RHO * G * LENGTH * DEPTH * (LENGTH**2 / (12 * DEPTH) + DEPTH / 2 - pivot_y) * theta
    linear = RHO * roll_moment(LENGTH, DEPTH, pivot_y, omega) * theta
    return dict(omega_ratio=ratio, pivot_y=pivot_y, degrees=degrees, rows=rows,
                moment_theory=static, moment_linear=linear, moment_sph=a, quadrature=b,
                error=a / static - 1.0, error_linear=a / linear - 1.0, steps=int(res.n_steps),
                wall_s=wall)  # fmt: skip


def roll_frequency_cases(rows: int) -> list[dict]:
    """The roll over frequency about the pivot below the floor, a second amplitude at
    ω/ω1 = 0.7, and two frequencies about the floor's centre."""
    plan = [(-0.1, r, roll_angle_for(r)) for r in ROLL_RATIOS]
    plan += [(-0.1, 0.7, 2 * roll_angle_for(0.7)), (0.0, 0.7, roll_angle_for(0.7)),
             (0.0, 1.4, roll_angle_for(1.4))]  # fmt: skip
    out = []
    for py, r, deg in plan:
        out.append(roll_case(py, rows, r, deg, RAMP, FIT))
        print(json.dumps(out[-1]), flush=True)
    return out


def energy_case(rows: int, kernel: str) -> dict:
    from sphjax.energy import budget_closure

    scene, params = scenes.sloshing_tank(
        length=LENGTH, depth=DEPTH, rows=rows, rho0=RHO, mu=MU, kernel=kernel
    )
    n, dt, every = plan_case(scene, params, 3, 200, 1.0)
    t0 = time.perf_counter()
    res = run(scene, params, n_steps=n, dt=dt, record_every=every, observe=TankLoads((0.5,)))
    wall = time.perf_counter() - t0
    r = {k: np.asarray(v) for k, v in res.records.items()}
    amp, w = float(params.amplitude), float(params.omega)
    rows_out = budget_closure(r["t"], r, 2 * math.pi / w)
    for row in rows_out:
        row["zeta_eq"] = row["tank_work"] / (math.pi * w * amp**2) / (2 * RHO * LENGTH * DEPTH * w)
    return dict(rows=rows, kernel=kernel, periods=rows_out, steps=int(res.n_steps), wall_s=wall)


def hydrostatic_case(rows: int) -> dict:
    scene, params = scenes.sloshing_tank(length=LENGTH, depth=DEPTH, rows=rows, rho0=RHO, mu=MU)
    scene = scene.replace(sway=False)
    res = run(scene, params, t_end=0.5)
    s = res.state
    sensors = [(0.25, 0.0), (0.5, 0.0), (0.0, 0.01), (0.0, 0.03), (1.0, 0.02), (1.0, 0.05)]
    xy = jnp.asarray(sensors, s.x.dtype)
    p, norm = (np.asarray(a) for a in wall_pressure(scene, params, s.x, s.delta, s.t, xy))
    rho_g_h = RHO * G * DEPTH
    want = [RHO * G * (DEPTH - y) for _, y in sensors]
    return dict(
        rows=rows, sensors=sensors, pressure=p.tolist(), theory=want, normalisation=norm.tolist(),
        error=[(float(a) - b) / rho_g_h for a, b in zip(p, want, strict=True)],
    )  # fmt: skip


def sway_table(cases) -> str:
    rows = [
        [f"{c['omega_ratio']:g}", f"{c['amplitude']:g}", f"{c['kappa_theory']:.3f}",
         f"{c['kappa_sph']:.3f}", f"{100 * c['error']:+.1f} %", f"{c['quadrature']:+.3f}",
         c["rows"], c["steps"], f"{c['wall_s']:.0f}"]
        for c in cases
    ]  # fmt: skip
    cols = ["ω/ω1", "A [m]", "κ theory", "κ sphjax", "error", "quadrature / rigid", "H/dx",
            "steps", "wall [s]"]  # fmt: skip
    return markdown_table("The sway force F_x = κ M A ω² sin(ωt):", cols, rows)


def hydrostatic_table(h) -> str:
    rows = [
        [f"({x:g}, {y:g})", f"{want:.1f}", f"{got:.1f}", f"{100 * err:+.2f} %", f"{nrm:.2f}"]
        for (x, y), want, got, err, nrm in zip(
            h["sensors"], h["theory"], h["pressure"], h["error"], h["normalisation"], strict=True
        )
    ]
    cols = ["sensor (x, y) [m]", "ρ g (H − y) [Pa]", "sphjax [Pa]", "error / ρgH",
            "normalisation"]  # fmt: skip
    return markdown_table(f"Wall pressure of the still tank at H/dx = {h['rows']}:", cols, rows)


def roll_table(cases) -> str:
    rows = [
        [f"{c['omega_ratio']:g}", f"{c['pivot_y']:g}", f"{c['moment_theory']:.4g}",
         f"{c['moment_sph']:.4g}", f"{100 * c['error']:+.1f} %", c["rows"], c["steps"],
         f"{c['wall_s']:.0f}"]
        for c in cases
    ]  # fmt: skip
    cols = ["ω/ω1", "pivot y [m]", "static M [N m/m]", "sphjax [N m/m]", "error", "H/dx",
            "steps", "wall [s]"]  # fmt: skip
    return markdown_table("The roll moment's amplitude at Θ = 2°:", cols, rows)


def roll_frequency_table(cases) -> str:
    rows = [
        [f"{c['omega_ratio']:g}", f"{c['pivot_y']:g}", f"{c['degrees']:g}",
         f"{c['moment_theory']:.4g}", f"{c['moment_linear']:.4g}", f"{c['moment_sph']:.4g}",
         f"{100 * c['error_linear']:+.1f} %", f"{c['quadrature'] / abs(c['moment_linear']):+.3f}",
         c["rows"], c["steps"], f"{c['wall_s']:.0f}"]
        for c in cases
    ]  # fmt: skip
    cols = ["ω/ω1", "pivot y [m]", "Θ [°]", "static M [N m/m]", "linear theory [N m/m]",
            "sphjax [N m/m]", "error", "quadrature / theory", "H/dx", "steps",
            "wall [s]"]  # fmt: skip
    return markdown_table("The roll moment's component in phase with θ:", cols, rows)


def energy_table(cases) -> str:
    rows = [
        [c["kernel"], c["rows"], p["period"], f"{p['dissipated']:.3f}", f"{p['tank_work']:.3f}",
         f"{p['zeta_eq']:.3f}", f"{100 * p['closure_share']:+.1f} %"]
        for c in cases for p in c["periods"]
    ]  # fmt: skip
    cols = ["kernel", "H/dx", "period", "dissipated [J/m]", "tank's work E_d [J/m]", "ζ_eq",
            "closure error / drive"]  # fmt: skip
    return markdown_table("The energy budget of the paper's glycerine case:", cols, rows)


RENDER = {"sway": sway_table, "hydrostatic": hydrostatic_table, "roll": roll_table,
          "roll_frequency": roll_frequency_table, "energy": energy_table}  # fmt: skip


def measure(name: str, rows: int, quick: bool):
    """One table's entry, measured at H/dx = ``rows``."""
    if name == "sway":
        out = []
        for r in QUICK_RATIOS if quick else RATIOS:
            out.append(sway_case(r, rows))
            print(json.dumps(out[-1]), flush=True)
        return out
    if name == "hydrostatic":
        return hydrostatic_case(rows)
    if name == "roll":
        return [roll_case(py, rows) for py in (0.0, -0.1)]
    if name == "roll_frequency":
        return roll_frequency_cases(rows)
    return [energy_case(rows, k) for k in ("gaussian", "wendland-c2")]


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=12)
    ap.add_argument("--quick", action="store_true", help="H/dx = 6, three frequencies")
    ap.add_argument("--only", choices=sorted(RENDER), default=None, help="measure one table")
    add_arguments(ap, os.path.join(DOCS, "loads.md"))
    a = ap.parse_args(argv)
    if a.report:
        report(a.report, a.page, "loads_validation", RENDER)
        return 0
    rows = 6 if a.quick else a.rows
    out = {}
    for name in [a.only] if a.only else list(RENDER):
        out[name] = measure(name, rows, a.quick)
        print(RENDER[name](out[name]), flush=True)
    if a.json:
        write_json(a.json, dict(meta("loads_validation", argv, **vars(a)), **out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
