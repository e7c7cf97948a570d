"""Does a run's cost depend on the viscosity? One forward run of the calibration twin's tank
at each of several μ multipliers m, its neighbour-list rebuilds and its wall time.

The case is the twin's of ``benchmarks/studies/calibration_studies.py``: glycerine, no-slip,
ω/ω1 = 1.0, tank-rest start, at H/dx = ``--rows``, with the fit's fixed step (that of the
start, m = 3, at ``dt_factor`` 0.9) for ``--periods`` periods. A lower μ moves the particles
more between rebuilds, so they rebuild more often; this measures what that costs. Every run
uses one list (allocated for the start and enlarged, before the timed rounds, until no m
overflows it), so the width is the same for all; the m values are timed in turn within each
round (the machine's drift cancels), after compilation.

    python benchmarks/studies/rebuild_cost.py   # H/dx = 6, m = 3 and 0.95
    python benchmarks/studies/rebuild_cost.py --json docs/rebuild-cost.json
    python benchmarks/studies/rebuild_cost.py --report docs/rebuild-cost.json
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs_tables

import docs_tables  # noqa: E402

PAGE = os.path.join(docs_tables.DOCS, "calibration-twin.md")


def measure(a) -> dict:
    import jax
    import jax.numpy as jnp
    from calibration_studies import tank

    from sphjax.calibration import calibrate
    from sphjax.driver import simulate_jit
    from sphjax.integrate import prime
    from sphjax.neighbours import allocate, enlarged
    from sphjax.state import initial_state
    from sphjax.tank import plan_fit

    ms = [float(v) for v in a.m.split(",")]
    scene, params = tank("glycerine", a.rows, 1.0)
    period = 2 * math.pi / float(params.omega)
    start = params.replace(mu=params.mu * 3.0)  # the fit's start fixes its step
    fit = inspect.signature(calibrate).parameters  # the step the fits plan by default
    n_steps, dt, _ = plan_fit(
        scene,
        start,
        a.periods * period,
        fit["records_per_period"].default,
        fit["dt_factor"].default,
    )
    x0 = initial_state(scene, params).x
    nb = allocate(scene, x0)

    def one(m, nb):
        p = params.replace(mu=params.mu * m)
        s = prime(scene, p, initial_state(scene, p), nb)
        t0 = time.perf_counter()
        out = simulate_jit(scene, p, s, nb, n_steps=n_steps, dt=jnp.asarray(dt, p.dtype),
                           record_every=n_steps)  # fmt: skip
        jax.block_until_ready(out)
        return time.perf_counter() - t0, int(out[3]), out[1]

    for _ in range(4):  # a list that no m overflows (compiles too)
        over = None
        for m in ms:
            nb_out = one(m, nb)[2]
            if bool(nb_out.overflowed):
                over = nb_out
        if over is None:
            break
        nb = enlarged(scene, x0, over)
    else:
        raise RuntimeError("the list still overflows after 4 enlargements")
    walls = {m: [] for m in ms}
    rebuilds = {}
    for r in range(a.rounds):
        for m in ms:
            w, k, _ = one(m, nb)
            walls[m].append(w)
            rebuilds[m] = k
            print(f"round {r} m = {m:g}: {w:.1f} s, {k} rebuilds", flush=True)
    base = statistics.median(walls[ms[0]])
    rows = [dict(m=m, rebuilds=rebuilds[m], wall_s=statistics.median(walls[m]),
                 walls_s=walls[m], against_first=statistics.median(walls[m]) / base)
            for m in ms]  # fmt: skip
    return dict(particles=scene.n_particles, rows_per_depth=a.rows, periods=a.periods,
                steps=n_steps, dt=dt, width=int(nb.idx.shape[-1]), rounds=a.rounds,
                runs=rows)  # fmt: skip


CAPTION = ("{particles} particles (H/dx = {rows_per_depth}), {periods:g} periods, {steps} "
           "steps of {dt:.4g} s, list width {width}; medians of {rounds} rounds.")  # fmt: skip
COLUMNS = ["m = μ/μ0", "list rebuilds", "steps per rebuild", "wall [s]", "wall against the first"]


def markdown(entry) -> str:
    def row(r):
        per = f"{entry['steps'] / r['rebuilds']:.0f}" if r["rebuilds"] else "-"
        return (f"{r['m']:g}", r["rebuilds"], per, f"{r['wall_s']:.1f}",
                f"{r['against_first']:.3f}×")  # fmt: skip

    return docs_tables.markdown_table(CAPTION.format(**entry), COLUMNS, map(row, entry["runs"]))


RENDER = {"rebuild_cost": markdown}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=6, help="H/dx")
    ap.add_argument("--periods", type=float, default=3.0)
    ap.add_argument("--m", default="3,0.95", help="μ multipliers, comma-separated")
    ap.add_argument("--rounds", type=int, default=3)
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    docs_tables.report_or_measure("rebuild_cost", a, argv, RENDER, measure, "studies")


if __name__ == "__main__":
    main()
