"""Design of a tuned liquid damper by gradients: the liquid's viscosity that minimises the
structure's response over a band, by forward-mode gradients, against a grid search and the
equivalent linear tuned-mass damper.

A small tank (L = 0.2 m, H = 0.04 m, H/dx = 4, ρ = 1000 kg/m³) on a structure tuned to its
first mode (ω_s = ω1), ζ_s = 1 %, mass ratio μ = 5 %, pushed by F0/M sin(ωt) (F0/M = 0.02
m/s², ramped in over one period) at ω/ω_s = 0.9, 1.0 and 1.1. The objective is the band's mean
rms amplification J = ⟨rms(X) ω_s² / (F0/M)⟩ over the last 2 of 6 periods, a function of the
liquid's viscosity μ_l (traced ``Params.mu``; it sets the sloshing's damping, the damper's).

1. **Grid search**: J at μ_l = 0.12-1.0 Pa s (ν = 1.2e-4 to 1e-3 m²/s; eq. 7 refuses below
   1.0e-4 at this resolution), six values, log-spaced.
2. **Gradient descent** in log μ_l from each end of the grid: dJ/dμ_l by forward mode
   (:meth:`sphjax.grad.Objective.forward_grad`, one jvp a frequency), Adam with step 0.3 in
   log μ_l, 6 iterations, kept within the grid's range.
3. **The equivalent tuned-mass damper** (the first mode's sloshing mass μ m1/m_l on a spring
   at ω1, the rest of the liquid rigid, a dashpot of damping ratio ζ_d): its J over the same
   ramped force and windows, minimised over ζ_d, beside Den Hartog's optimum (tuning
   1/(1 + μ_d), damping √(3μ_d / (8 (1 + μ_d)³))) for the same mass.

    python benchmarks/damper_design.py --json docs/damper-design.json    # ≈ 10 min of one core
    python benchmarks/damper_design.py --report docs/damper-design.json  # docs/damper.md
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from docs_tables import DOCS, add_arguments, markdown_table, report_or_measure  # noqa: E402

from sphjax import scenes  # noqa: E402
from sphjax.config import Start  # noqa: E402
from sphjax.grad import Objective  # noqa: E402
from sphjax.theory import den_hartog, omega1, sloshing_mass  # noqa: E402

LENGTH, DEPTH, ROWS, RHO = 0.2, 0.04, 4, 1000.0
ZETA_S, MASS_RATIO, FORCE = 0.01, 0.05, 0.02
BAND = (0.9, 1.0, 1.1)
PERIODS, LAST = 6, 2
GRID = tuple(float(v) for v in np.geomspace(0.12, 1.0, 6))
STEPS, RATE = 6, 0.3


def objectives(rows: int = ROWS, mu: float = GRID[0]) -> list[Objective]:
    """One :class:`Objective` per band frequency: the rms of X ω_s² / (F0/M) over the last
    ``LAST`` periods, as a function of ``mu``."""
    w1 = omega1(LENGTH, DEPTH)
    out = []
    for q in BAND:
        scene, params = scenes.sloshing_tank(
            length=LENGTH, depth=DEPTH, height=0.1, rows=rows, rho0=RHO, mu=mu,
            amplitude=0.0, omega=q * w1, start=Start.RAMP, ramp_periods=1.0, structure=True,
            structure_omega=w1, structure_damping=ZETA_S, mass_ratio=MASS_RATIO,
            structure_force=FORCE,
        )  # fmt: skip
        period = 2 * math.pi / (q * w1)
        scale = w1 * w1 / FORCE

        def loss(r, period=period, scale=scale):
            late = r["t"] > (PERIODS - LAST) * period
            x2 = jnp.where(late, r["x"] ** 2, 0.0)
            return jnp.sqrt(jnp.sum(x2) / jnp.sum(late)) * scale

        out.append(Objective(
            scene, params, loss, names=("mu",), t_end=PERIODS * period, record_every=20,
            observe=lambda scene, p, s: {"x": s.structure[0]}, mode="forward",
        ))  # fmt: skip
    return out


def band(obs, mu: float, grad: bool = False):
    """J (and dJ/dμ_l) at the viscosity ``mu`` [Pa s]."""
    if not grad:
        return float(np.mean([ob.value({"mu": mu}) for ob in obs])), None
    vals = [ob.forward_grad({"mu": mu}) for ob in obs]
    return float(np.mean([v for v, _ in vals])), float(np.mean([g["mu"] for _, g in vals]))


def descend(obs, start: float, bounds, steps: int = STEPS) -> list[dict]:
    """Adam in log μ_l from ``start``, projected onto ``bounds`` (the grid's range: below it
    eq. 7 refuses the resolution): the iterates (μ_l, J, dJ/dμ_l)."""
    opt = optax.adam(RATE)
    x = jnp.asarray(math.log(start))
    state = opt.init(x)
    path = []
    for _ in range(steps):
        mu = float(jnp.exp(x))
        j, g = band(obs, mu, grad=True)
        path.append(dict(mu=mu, J=j, dJ_dmu=g))
        print(f"  μ_l = {mu:.4g} Pa s: J = {j:.4f}, dJ/dμ_l = {g:.4g}", flush=True)
        upd, state = opt.update(jnp.asarray(g * mu), state)  # d/d log μ_l
        x = jnp.clip(optax.apply_updates(x, upd), math.log(bounds[0]), math.log(bounds[1]))
    return path


def tmd_band(zetas) -> np.ndarray:
    """The equivalent tuned-mass damper's J at the band, over the same ramped force and
    windows as the SPH runs, for each damping ratio of ``zetas`` [Z]: a structure (ζ_s) with
    the liquid's rigid part μ (1 − m1/m_l) and the first mode's mass μ_d = μ m1/m_l on a
    spring at ω1 = ω_s, relative displacement y, integrated by fourth-order Runge-Kutta
    (2000 steps a period) for all Z at once."""
    r1 = sloshing_mass(LENGTH, DEPTH)
    mu_d, rigid = MASS_RATIO * r1, MASS_RATIO * (1 - r1)
    ws = omega1(LENGTH, DEPTH)
    zd = np.asarray(zetas, np.float64)
    out = []
    for q in BAND:
        w = q * ws
        period, n = 2 * math.pi / w, 2000

        def rhs(t, y, w=w, period=period):
            s = min(t / period, 1.0)  # the one-period ramp
            f = FORCE * s**3 * (10 - 15 * s + 6 * s * s) * math.sin(w * t)
            spring = ws * ws * y[2] + 2 * zd * ws * y[3]
            acc = (f - ws * ws * y[0] - 2 * ZETA_S * ws * y[1] + mu_d * spring) / (1 + rigid)
            return np.stack([y[1], acc, y[3], -spring - acc])

        y, h, sq, count = np.zeros((4, len(zd))), period / n, 0.0, 0
        for k in range(PERIODS * n):
            t = k * h
            k1 = rhs(t, y)
            k2 = rhs(t + h / 2, y + h / 2 * k1)
            k3 = rhs(t + h / 2, y + h / 2 * k2)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + rhs(t + h, y + h * k3))
            if t + h > (PERIODS - LAST) * period:
                sq, count = sq + y[0] ** 2, count + 1
        out.append(np.sqrt(sq / count) * ws * ws / FORCE)
    return np.mean(out, axis=0)


def tmd_steady(zeta_d: float) -> float:
    """The same damper's J in steady state: the band's mean of |X| / √2 from the 2-DOF
    frequency response (units of ω_s = ω1 and F0/M)."""
    r1 = sloshing_mass(LENGTH, DEPTH)
    mu_d, rigid = MASS_RATIO * r1, MASS_RATIO * (1 - r1)
    out = []
    for w in BAND:
        damper = mu_d * (1 + 2j * zeta_d * w) / (1 - w * w + 2j * zeta_d * w)
        out.append(abs(1 / (1 - w * w * (1 + rigid) + 2j * ZETA_S * w - w * w * damper)))
    return float(np.mean(out) / math.sqrt(2))


def linear_reference() -> dict:
    """The equivalent tuned-mass damper's best damping for J over the runs' windows and in
    steady state, and J at Den Hartog's damping."""
    zs = np.geomspace(0.01, 1.0, 60)
    js = tmd_band(zs)
    k = int(np.argmin(js))
    steady = [tmd_steady(z) for z in zs]
    m = int(np.argmin(steady))
    mu_d = MASS_RATIO * sloshing_mass(LENGTH, DEPTH)
    f, z = den_hartog(mu_d)
    return dict(mu_d=mu_d, zeta_opt=float(zs[k]), J_opt=float(js[k]),
                zeta_opt_steady=float(zs[m]), J_opt_steady=float(steady[m]),
                den_hartog_tuning=f, den_hartog_zeta=z,
                J_den_hartog_zeta=float(tmd_band([z])[0]),
                J_den_hartog_zeta_steady=tmd_steady(z))  # fmt: skip


def design_table(entry) -> str:
    grid = entry["grid"]
    best = min(grid, key=lambda g: g["J"])
    rows = [[f"{g['mu']:.3g}", f"{g['J']:.3f}"] for g in grid]
    text = markdown_table("The band's rms amplification J against the liquid's viscosity "
                          "(grid):", ["μ_l [Pa s]", "J"], rows)  # fmt: skip
    rows = []
    for d in entry["descents"]:
        last, first = d["path"][-1], d["path"][0]
        k = next(i for i, g in enumerate(grid) if abs(g["mu"] - d["start"]) < 1e-12)
        near = grid[k + 1] if k + 1 < len(grid) else grid[k - 1]
        slope = (near["J"] - grid[k]["J"]) / (near["mu"] - grid[k]["mu"])
        rows.append([f"{d['start']:.3g}", f"{first['dJ_dmu']:.3g}", f"{slope:.3g}",
                     f"{last['mu']:.3g}", f"{last['J']:.3f}", f"{len(d['path'])}"])  # fmt: skip
    text += "\n" + markdown_table(
        f"Gradient descent (Adam in log μ_l) against the grid's best, μ_l = {best['mu']:.3g} "
        f"Pa s with J = {best['J']:.3f}; the forward-mode dJ/dμ_l at the start against the "
        "grid's slope to its neighbour [1/(Pa s)]:",
        ["from μ_l", "dJ/dμ_l", "grid's slope", "to μ_l", "J there", "iterations"],
        rows)  # fmt: skip
    lin = entry["linear"]
    text += "\n" + markdown_table(
        f"The equivalent tuned-mass damper (μ_d = {lin['mu_d']:.4f}) at the same band, over "
        "the runs' windows and in steady state:",
        ["", "ζ_d", "J (windows)", "J (steady)"],
        [["best for the windows", f"{lin['zeta_opt']:.3f}", f"{lin['J_opt']:.3f}", "–"],
         ["best in steady state", f"{lin['zeta_opt_steady']:.3f}", "–",
          f"{lin['J_opt_steady']:.3f}"],
         ["Den Hartog's", f"{lin['den_hartog_zeta']:.3f}", f"{lin['J_den_hartog_zeta']:.3f}",
          f"{lin['J_den_hartog_zeta_steady']:.3f}"]],
    )  # fmt: skip
    return text


RENDER = {"design": design_table}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=ROWS)
    ap.add_argument("--quick", action="store_true", help="H/dx = 3, 3 grid values, 2 steps")
    add_arguments(ap, os.path.join(DOCS, "damper.md"))
    a = ap.parse_args(argv)
    report_or_measure("damper_design", a, argv, RENDER, measure)
    return 0


def measure(a) -> dict:
    """The grid, the two descents and the linear reference (module docstring)."""
    rows, values, steps = (3, (0.15, 0.4, 1.0), 2) if a.quick else (a.rows, GRID, STEPS)
    obs = objectives(rows, values[0])
    grid = []
    for mu in values:
        grid.append(dict(mu=mu, J=band(obs, mu)[0]))
        print(f"grid μ_l = {mu:.4g} Pa s: J = {grid[-1]['J']:.4f}", flush=True)
    ends = (values[0], values[-1])
    descents = [dict(start=s, path=descend(obs, s, ends, steps)) for s in ends]
    return dict(rows=rows, grid=grid, descents=descents, linear=linear_reference())


if __name__ == "__main__":
    sys.exit(main())
