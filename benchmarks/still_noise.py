"""Does a still tank stay still? Velocity and density noise of oil at rest, per kernel.

    python benchmarks/still_noise.py                       # dx = 2 mm, 0.8 s, both kernels
    python benchmarks/still_noise.py --rows 30 --t-end 0.8 --length 0.1 --json FILE

Oil (Table I) at rest in a tank L × H (H = 0.06 m, no sway, no rezoning, no stabiliser) at
the paper's resolution: the physical viscosity is then 2 % below eq. 7's bound (α h c_s / 8
with α = 0.0098). The lattice start is not an exact equilibrium, so a small velocity noise
appears at once; a stable scheme keeps it small, an unstable one grows it. Printed per
kernel, every 0.065 s: the rms and largest |δ − δ_hydrostatic| and the largest speed, and
the growth rate of the largest speed over the second half of the run (e-folding time), then
a summary row per kernel: the table of ``docs/model-notes.md``, which ``--report FILE``
rewrites from a ``--json`` file without running anything:

    python benchmarks/still_noise.py --report docs/still-noise.json
"""

from __future__ import annotations

import argparse
import math
import os
import time

import docs_tables
import jax.numpy as jnp
import numpy as np

import sphjax as sj
from sphjax import scenes
from sphjax.kernels import Kernel
from sphjax.theory import liquid

DEPTH = 0.06
PAGE = os.path.join(docs_tables.DOCS, "model-notes.md")


def _observe(scene, params, s):
    hydro = -params.gravity[1] * (DEPTH - s.x[:, 1]) / params.c_s**2
    e = s.delta - hydro
    return {
        "rms": jnp.sqrt(jnp.mean(e**2)),
        "emax": jnp.max(jnp.abs(e)),
        "vmax": jnp.max(jnp.sqrt(jnp.sum(s.v**2, axis=-1))),
    }


def one(kernel: Kernel, rows: int, t_end: float, length: float) -> dict:
    oil = liquid("oil")
    scene, params = scenes.sloshing_tank(
        length=length, depth=DEPTH, rows=rows, rho0=oil.rho, mu=oil.mu, kernel=kernel
    )
    scene = scene.replace(sway=False)
    t0, c0 = time.perf_counter(), time.process_time()
    res = sj.run(
        scene, params, t_end=t_end, observe=_observe, record_every=500, allow_unstable=True
    )
    r = {k: np.asarray(v) for k, v in res.records.items()}
    half = r["t"] > 0.5 * t_end
    slope = np.polyfit(r["t"][half], np.log(r["vmax"][half]), 1)[0]
    x, v = np.asarray(res.state.x), np.asarray(res.state.v)
    fastest = int(np.argmax(np.sum(v * v, axis=-1)))
    return dict(
        kernel=kernel.value,
        rows=rows,
        particles=scene.n_particles,
        steps=res.n_steps,
        t=r["t"].tolist(),
        rms=r["rms"].tolist(),
        emax=r["emax"].tolist(),
        vmax=r["vmax"].tolist(),
        efolding_s=(1.0 / slope) if slope > 0 else math.inf,
        fastest_at=x[fastest].tolist(),
        wall_s=time.perf_counter() - t0,
        cpu_s=time.process_time() - c0,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=30, help="H/dx (30: the paper's 2 mm)")
    ap.add_argument("--t-end", type=float, default=0.8, help="duration [s]")
    ap.add_argument("--length", type=float, default=0.1, help="tank length [m]")
    ap.add_argument("--kernels", default="wendland-c2,gaussian")
    ap.add_argument("--json", default=None, help="write every figure here")
    ap.add_argument(
        "--report", default=None, metavar="FILE", help="rewrite the page's table from this JSON"
    )
    ap.add_argument("--page", default=PAGE, help="the page --report rewrites")
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(a.report, a.page, "still_noise", {"runs": summary_markdown})
        return
    out = []
    for name in a.kernels.split(","):
        r = one(Kernel(name), a.rows, a.t_end, a.length)
        out.append(r)
        print(
            f"\n{r['kernel']}: H/dx = {r['rows']}, {r['particles']} particles, {r['steps']} steps"
        )
        print("| t [s] | rms δ−δ_h | max δ−δ_h | max speed [m/s] |\n|---|---|---|---|")
        for i in range(0, len(r["t"]), 3):
            print(
                f"| {r['t'][i]:.3f} | {r['rms'][i]:.2e} | {r['emax'][i]:.2e} | {r['vmax'][i]:.2e} |"
            )
        print(
            f"e-folding time of the largest speed (second half): {r['efolding_s']:.3g} s; "
            f"fastest particle at {np.round(r['fastest_at'], 4).tolist()}"
        )
    print("\n" + summary_markdown(out))
    if a.json:
        docs_tables.write_json(
            a.json, dict(docs_tables.meta("still_noise", argv, **vars(a)), runs=out)
        )


def summary_markdown(runs) -> str:
    """One row per kernel (``--json``'s ``runs``): the largest speed and density error at the
    first and last records, the e-folding time of the largest speed, where the fastest
    particle is at the end."""
    lines = [
        "| kernel | H/dx | particles | steps | largest speed [m/s], first → last record "
        "| largest \\|δ − δ_h\\|, first → last | e-folding time [s] "
        "| fastest particle (x, y) [m] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        t, v, e = r["t"], r["vmax"], r["emax"]
        x, y = r["fastest_at"]
        lines.append(
            f"| {r['kernel']} | {r['rows']} | {r['particles']} | {r['steps']} "
            f"| {v[0]:.1e} (t = {t[0]:.2f} s) → {v[-1]:.1e} (t = {t[-1]:.2f} s) "
            f"| {e[0]:.1e} → {e[-1]:.1e} | {r['efolding_s']:.2g} | ({x:.3f}, {y:.3f}) |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
