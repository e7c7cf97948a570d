"""The extreme cases too long for the test suite (the cheap ones are in
``tests/test_extremes.py``).

    python benchmarks/extremes.py --float32   # float32 against float64 over 10⁶ steps
    python benchmarks/extremes.py --water     # water at coarse resolutions: the α it needs

``--float32``: a tank at rest (H = 0.03 m, 5 rows, 0.09 m long, Gaussian kernel, α = 0.02)
advanced 10⁶ steps (184 s of physical time) in float32 and in float64. Printed: the time
reached, the largest drift of a particle from its start, the largest speed, the bottom
pressure against ρ g H, and the float32-float64 differences. Density is stored as
δ = ρ/ρ0 − 1, so float32 resolves it to ~1e-7 δ-units instead of ~1e-7 ρ0.

``--water``: water (ν = 1e-6 m²/s) in the paper's tank, which no CPU resolution can make
stable with its physical viscosity (eq. 7 needs dx ≤ 11 µm, 46e6 particles). With Monaghan's
artificial viscosity α the paper expects stability for α ≥ 0.01 (eq. 7's α_min); the script
runs α = 0.005, 0.01, 0.05 (``--alphas``) at H/dx = 6 (``--rows``) for 3 periods at
ω/ω1 = 1.0 and prints whether it stayed sane and the numerical viscosity α h c_s / 8 it
carries, against water's.

``--json FILE`` writes every figure of the tables with the command, XLA_FLAGS and jax
version; ``--report FILE`` rewrites the tables of ``docs/extremes.md`` that the file holds,
running nothing:

    python benchmarks/extremes.py --float32 --json docs/extremes-float32.json   # ~25 min
    python benchmarks/extremes.py --report docs/extremes-float32.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import docs_tables
import jax
import numpy as np

PAGE = os.path.join(docs_tables.DOCS, "extremes.md")


def float32_vs_float64(n_steps=1_000_000):
    import sphjax as sj
    from sphjax import scenes

    out = {}
    for dtype in ("float32", "float64"):
        with jax.enable_x64(dtype == "float64"):
            scene, params = scenes.hydrostatic(depth=0.03, length=0.09, height=0.06, rows=5)
            params = sj.Params.make(
                alpha=0.02, c_s=float(params.c_s), dtype=dtype
            )  # same values, this precision
            s0 = sj.initial_state(scene, params)
            t0 = time.perf_counter()
            res = sj.run(scene, params, n_steps=n_steps, chunk_steps=100_000)
            wall = time.perf_counter() - t0
            s = res.state
            x0, x = np.asarray(s0.x, np.float64), np.asarray(s.x, np.float64)
            delta = np.asarray(s.delta, np.float64)
            bottom = x[:, 1] < 1.5 * scene.dx
            p_bottom = float(params.c_s) ** 2 * np.mean(delta[bottom])  # P/ρ0 ≈ c² δ
            y_b = np.mean(x[bottom, 1])
            out[dtype] = dict(
                t=float(s.t),
                drift=float(np.max(np.linalg.norm(x - x0, axis=1))),
                vmax=float(np.max(np.linalg.norm(np.asarray(s.v, np.float64), axis=1))),
                p_rel=p_bottom / (9.81 * (0.03 - y_b)),
                x=x,
                delta=delta,
                wall=wall,
                dt=float(res.dt),
            )
    a, b = out["float32"], out["float64"]
    dx = 0.03 / 5
    entry = dict(
        steps=n_steps,
        dx=dx,
        runs={
            k: {f: v[f] for f in ("t", "dt", "drift", "vmax", "p_rel", "wall")}
            for k, v in out.items()
        },
        difference=dict(
            t=a["t"] - b["t"],
            positions_dx=float(np.max(np.abs(a["x"] - b["x"]))) / dx,
            delta=float(np.max(np.abs(a["delta"] - b["delta"]))),
        ),
    )
    print(f"\n## float32 against float64, tank at rest, {n_steps} steps\n")
    print(float32_markdown(entry))
    d = entry["difference"]
    print(
        f"\nfloat32 − float64: t {d['t']:.3g} s, positions {d['positions_dx']:.3g} dx, "
        f"δ {d['delta']:.3g}"
    )
    return entry


def float32_markdown(entry: dict) -> str:
    """The table of :func:`float32_vs_float64` (``--json``'s ``float32`` entry)."""
    lines = [
        "| dtype | t end [s] | Δt [s] | max drift [dx] | max speed [m/s] | P(bottom)/ρg(H−y) "
        "| wall [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, v in entry["runs"].items():
        lines.append(
            f"| {k} | {v['t']:.6f} | {v['dt']:.4g} | {v['drift'] / entry['dx']:.3g} "
            f"| {v['vmax']:.3g} | {v['p_rel']:.4f} | {v['wall']:.0f} |"
        )
    return "\n".join(lines)


def water(rows_list=(6,), alphas=(0.005, 0.01, 0.05), periods=3.0):
    import sphjax as sj
    from sphjax import Viscosity, scenes
    from sphjax.sloshing import run_case
    from sphjax.theory import liquid

    w = liquid("water")
    rows = []
    for n_rows in rows_list:
        for alpha in alphas:
            scene, params = scenes.sloshing_tank(rows=n_rows, omega_ratio=1.0, rho0=w.rho, mu=w.mu)
            scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
            params = params.replace(alpha=alpha)
            nu_num = alpha * scene.h * float(params.c_s) / 8
            t0 = time.perf_counter()
            try:
                case = run_case(scene, params, (0.05,), periods=periods, snapshots=1)
                error, steps, emax = None, int(case.steps), 1e3 * float(np.max(case.eta))
            except sj.SimulationError as e:
                error, steps, emax = str(e).split(";")[0], None, None
            rows.append(
                dict(rows=n_rows, particles=scene.n_particles, alpha=alpha, nu_numerical=nu_num,
                     nu_water=w.nu, steps=steps, wall_s=time.perf_counter() - t0, error=error,
                     eta_max_mm=emax)
            )  # fmt: skip
            print(f"water, H/dx = {n_rows}, α = {alpha}: {error or 'sane'}", file=sys.stderr)
    print("\n## Water at coarse resolutions, ω/ω1 = 1.0, no-slip, artificial viscosity\n")
    print(water_markdown(rows))
    return rows


def water_markdown(rows) -> str:
    """The table of :func:`water` (``--json``'s ``water`` entry)."""
    lines = [
        "| H/dx | N | α | numerical ν = α h c_s / 8 [m²/s] | × water's ν | steps | wall [s] "
        "| outcome | max elevation at 5 cm [mm] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        outcome = (
            "sane"
            if r["error"] is None
            else "blew up: " + r["error"].removeprefix("blow-up: ")[:50]
        )
        emax = "-" if r["eta_max_mm"] is None else f"{r['eta_max_mm']:.1f}"
        lines.append(
            f"| {r['rows']} | {r['particles']} | {r['alpha']} | {r['nu_numerical']:.3g} "
            f"| {r['nu_numerical'] / r['nu_water']:.0f} | {r['steps'] or '-'} | {r['wall_s']:.0f} "
            f"| {outcome} | {emax} |"
        )
    return "\n".join(lines)


RENDER = {"float32": float32_markdown, "water": water_markdown}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--water", action="store_true")
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--rows", default="6", help="--water: resolutions H/dx (multiples of 3)")
    ap.add_argument("--alphas", default="0.005,0.01,0.05", help="--water: α values")
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(a.report, a.page, "extremes", RENDER)
        return
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    out = {}
    if a.float32 or not a.water:
        out["float32"] = float32_vs_float64(a.steps)
    if a.water or not a.float32:
        out["water"] = water(
            tuple(int(r) for r in a.rows.split(",")), tuple(float(x) for x in a.alphas.split(","))
        )
    if a.json:
        docs_tables.write_json(a.json, dict(docs_tables.meta("extremes", argv, **vars(a)), **out))


if __name__ == "__main__":
    main()
