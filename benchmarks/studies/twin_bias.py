"""Where the twin's two ensemble losses put their minimum in m = μ/μ0, on a grid of m.

The twin of ``calibration_studies.py``: glycerine, no-slip, ω/ω1 = 1.0, 10 periods, the
reference the per-period maxima at 1, 5 and 50 cm of one run at m = 1 from a start perturbed
by 10⁻³ dx (seeds 101-103). At each m on the grid, M members (the fits' starts: seed 0)
run once, and against each reference this script evaluates

- ⟨L⟩, the mean of the members' losses (``ensemble_loss="members"``, what the fits so far
  fitted), which is the loss of the members' mean plus their spread about it, and
- L(mean), the loss of the members' mean per-period maxima (``ensemble_loss="mean"``),

with the fits' own loss (soft per-period maxima, normalised by the reference's mean square),
and the members' spread [mm²] (the variance of a maximum over the members, averaged over
periods and probes). A spread that falls with m pulls the minimum of ⟨L⟩ to a larger m than
the one whose mean maxima match the reference.

    python benchmarks/studies/twin_bias.py --json docs/twin-bias.json
    python benchmarks/studies/twin_bias.py --report docs/twin-bias.json     # the table in the docs
    python benchmarks/studies/twin_bias.py --rows 6 --m-values 1,1.1 \
        --json docs/twin-bias-rows6.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs_tables

import calibration_studies as cs  # noqa: E402
import docs_tables  # noqa: E402

PAGE = os.path.join(docs_tables.DOCS, "calibration-twin.md")


def measure(rows: int, members: int, m_values, seeds, periods: float) -> dict:
    import jax.numpy as jnp

    from sphjax.calibration import loss_function
    from sphjax.ensemble import EnsembleObjective
    from sphjax.tank import ProbeDepths, plan_fit, still_depth

    scene, params = cs.tank("glycerine", rows, 1.0)
    period = 2 * math.pi / float(params.omega)
    refs = {s: cs.twin_reference(scene, params, periods, s) for s in seeds}
    n_steps, dt, every = plan_fit(scene, params, periods * period, 100, 0.9)
    times = np.arange(1, n_steps // every + 1) * every * dt
    depth = still_depth(scene)
    scored = {}
    for s, ref in refs.items():
        temperature = 0.02 * float(np.max(np.abs(ref.values)))
        _, misfit, scale = loss_function(ref, times, depth, 0.0, period, temperature)
        scored[s] = (misfit, scale)
    grid = []
    for m in m_values:
        t0 = time.process_time()
        p = params.replace(mu=params.mu * m)
        obj = EnsembleObjective(scene, p, lambda r: jnp.zeros(()), members=members,
                                n_steps=n_steps, dt=dt, observe=ProbeDepths(cs.PROBE_X),
                                record_every=every, allow_unstable=True)  # fmt: skip
        obj.values()
        eta = np.asarray(obj.last_records["depth"]) - depth  # [M, T, P]
        row = dict(m=m, cpu_s=time.process_time() - t0, refs={})
        for s, (misfit, scale) in scored.items():
            mis = np.stack([np.asarray(misfit(jnp.asarray(e))) for e in eta])  # [M, k, P]
            own = np.mean(mis**2, axis=(1, 2)) / scale  # each member's loss: a paired
            row["refs"][str(s)] = dict(  # comparison of two m (the same starts) needs them
                members=float(np.mean(own)),
                mean=float(np.mean(np.mean(mis, axis=0) ** 2)) / scale,
                member_losses=own.tolist(),
            )
        sims = np.stack([np.asarray(misfit(jnp.asarray(e))) for e in eta])  # any reference
        row["spread_mm2"] = float(np.mean(np.var(sims, axis=0))) * 1e6
        print(f"m = {m:g}: spread {row['spread_mm2']:.2f} mm², {row['cpu_s']:.0f} CPU-s, "
              + ", ".join(f"{s}: ⟨L⟩ {v['members']:.4f} L(mean) {v['mean']:.4f}"
                          for s, v in row["refs"].items()), flush=True)  # fmt: skip
        grid.append(row)
    return dict(rows=rows, members=members, periods=periods, particles=scene.n_particles,
                seeds=list(seeds), grid=grid)  # fmt: skip


def _argmin(grid, seed, key) -> float:
    vals = [r["refs"][str(seed)][key] for r in grid]
    return grid[int(np.argmin(vals))]["m"]


def markdown(entry: dict) -> str:
    seeds = entry["seeds"]
    head = " | ".join(f"ref {s}: ⟨L⟩ / L(mean)" for s in seeds)
    lines = [f"| m | {head} | members' spread [mm²] |", "|---|" + "---|" * (len(seeds) + 1)]
    for r in entry["grid"]:
        cells = []
        for s in seeds:
            v = r["refs"][str(s)]
            bold = lambda key, x, s=s, m=r["m"]: (
                f"**{x:.4f}**" if _argmin(entry["grid"], s, key) == m else f"{x:.4f}"
            )
            cells.append(f"{bold('members', v['members'])} / {bold('mean', v['mean'])}")
        lines.append(f"| {r['m']:g} | " + " | ".join(cells) + f" | {r['spread_mm2']:.1f} |")
    lines.append(
        f"\n{entry['members']} members, H/dx = {entry['rows']} ({entry['particles']} particles), "
        f"{entry['periods']:g} periods; bold: each column's smallest on the grid."
    )
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=3)
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--m-values", default="0.8,1,1.25,1.6,2")
    ap.add_argument("--seeds", default="101,102,103")
    ap.add_argument("--periods", type=float, default=10.0)
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args()
    if a.report:  # the table of its size (twin_bias at H/dx = 3, else twin_bias_rowsN)
        with open(a.report) as f:
            names = [k for k in json.load(f) if k.startswith("twin_bias")]
        docs_tables.report(a.report, a.page, "twin_bias", dict.fromkeys(names, markdown), "studies")
        return
    m_values = [float(v) for v in a.m_values.split(",")]
    seeds = [int(v) for v in a.seeds.split(",")]
    entry = measure(a.rows, a.members, m_values, seeds, a.periods)
    print(markdown(entry))
    if a.json:
        meta = docs_tables.meta("twin_bias", folder="studies", **vars(a))
        name = "twin_bias" if a.rows == 3 else f"twin_bias_rows{a.rows}"  # a table per size
        docs_tables.write_json(a.json, dict(meta, **{name: entry}))


if __name__ == "__main__":
    main()
