"""What makes the no-slip oil crests tip over: the model's stabilisers taken away one at a time.

The no-slip oil runs of ``benchmarks/oil_runs.py`` show small crest overhangs (a few
particles, at most 24 mm) where the paper's no-slip oil does not overturn. This script
restarts such a run from the snapshot before one with an overhang and advances it to the
next snapshot under variants of the model: as it ran (the check that the restart reproduces
the stored overhang), without rezoning, without δ-SPH, with particle shifting added, and
with half the step. An overhang that every variant keeps is not made by the stabiliser
taken away.

    python benchmarks/studies/oil_overhang_trials.py --out OUT --json docs/oil-overhang-trials.json
    python benchmarks/studies/oil_overhang_trials.py --report docs/oil-overhang-trials.json

``OUT`` holds the finished run (``OUT/no-slip-1.2.h5``, from ``oil_runs.py run``). Each
variant costs one snapshot interval, 3528 steps of 15 000 particles (about 2 CPU-minutes;
the half step twice that). The JSON is rewritten after each variant, so an interrupted
study keeps what it measured.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

# docs_tables and oil_runs, in benchmarks/
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import docs_tables  # noqa: E402
from oil_runs import CASES, DX, LENGTH, OVERHANG_COLUMN, WALL_BAND, _longest_run  # noqa: E402

VARIANTS = ("as run", "no rezoning", "no δ-SPH", "shifting", "half Δt")


def crest_columns(x) -> list[float]:
    """The x [m] of the attached overhanging columns (sphjax.fields.overhangs) away from the
    side walls, as oil_runs.py counts crest overhangs."""
    from sphjax.fields import overhangs

    cols = overhangs(x, DX, column=OVERHANG_COLUMN)
    inner = (f[0] for f in cols if f[4] and WALL_BAND < f[0] < LENGTH - WALL_BAND)
    return sorted(round(float(c), 4) for c in inner)


def front(x, x0, x1, width=0.004) -> dict:
    """The surface heights [m] either side of an overhang between ``x0`` and ``x1``: the
    highest particle in ``width`` columns 2 cm before and after it."""

    def top(a, b):
        m = (x[:, 0] >= a) & (x[:, 0] < b)
        return float(x[m, 1].max()) if np.any(m) else float("nan")

    return dict(before=top(x0 - 0.02, x0 - 0.02 + width), after=top(x1 + 0.02, x1 + 0.02 + width))


def trial(case, k, variant, out):
    """Advance ``case`` from snapshot ``k`` to snapshot ``k + 1`` under ``variant``."""
    import jax.numpy as jnp

    import sphjax as sj
    from sphjax.io import read_result
    from sphjax.rezone import with_rezoning
    from sphjax.sloshing import CaseOptions, add_case_arguments, build_case
    from sphjax.state import State
    from sphjax.tank import plan_case

    wall, ratio, periods = CASES[case]
    snaps = read_result(os.path.join(out, case + ".h5"))["snapshots"]
    p = argparse.ArgumentParser()
    add_case_arguments(p, preset="accurate")  # the case options of `sphjax run`
    a = p.parse_args(["--liquid", "oil", "--dx", str(DX), "--wall", wall,
                      "--omega-ratio", str(ratio), "--periods", str(periods)])  # fmt: skip
    opts = CaseOptions.from_args(a)
    tc = build_case(opts)  # the defaults `sphjax run --liquid oil --dx 0.002` ran with
    scene, params = tc.scene, tc.params
    _, dt, _ = plan_case(scene, params, periods, 100, opts.dt_factor)  # the run's own Δt
    rezone = None if variant == "no rezoning" else tc.rezone_interval
    if variant == "no δ-SPH":
        scene = scene.replace(density_diffusion=False)
    if variant == "shifting":
        scene = scene.replace(shifting=True)  # params.shift: the default A = 2
    if variant == "half Δt":
        dt = dt / 2
    scene = with_rezoning(scene, rezone, dt)
    t0, t1 = float(snaps["t"][k]), float(snaps["t"][k + 1])
    f32 = jnp.float32
    x, v, d = (jnp.asarray(snaps[n][k], f32) for n in ("x", "v", "delta"))
    state = State(x=x, v=v, delta=d, t=jnp.asarray(t0, f32), t_err=jnp.asarray(0.0, f32),
                  step=jnp.asarray(round(t0 / float(dt)), jnp.int32), dvdt=jnp.zeros_like(v),
                  ddelta=jnp.zeros_like(d), structure=jnp.zeros((3,), f32))  # fmt: skip
    n = round((t1 - t0) / float(dt))
    w0 = time.process_time()
    res = sj.run(scene, params, n_steps=n, dt=dt, state=state, allow_unstable=True)
    end = np.asarray(res.state.x)
    cols = crest_columns(end)
    row = dict(variant=variant, steps=n, rezone_every=scene.rezone_every,
               delta_sph=scene.density_diffusion, shifting=scene.shifting, columns=cols,
               cpu_s=time.process_time() - w0)  # fmt: skip
    if cols:
        row["front"] = front(end, cols[0], cols[-1])
    return row, t0, t1, snaps


def run(a):
    data = {}
    if a.json and os.path.exists(a.json):
        import json

        with open(a.json) as f:
            data = json.load(f)
    entry = data.get("trials", {})
    rows = [r for r in entry.get("rows", []) if r["variant"] not in a.variants.split(",")]
    for variant in a.variants.split(","):
        row, t0, t1, snaps = trial(a.case, a.snapshot, variant, a.out)
        stored = crest_columns(np.asarray(snaps["x"][a.snapshot + 1]))
        entry = dict(case=a.case, snapshot=a.snapshot, t0=t0, t1=t1,
                     before=crest_columns(np.asarray(snaps["x"][a.snapshot])),
                     stored=stored, rows=rows + [row])  # fmt: skip
        rows = entry["rows"]
        print(f"{variant}: overhanging columns at {row['columns']} (stored: {stored})", flush=True)
        if a.json:
            meta = docs_tables.meta("oil_overhang_trials", folder="studies", **vars(a))
            data.update(meta, trials=entry)
            docs_tables.write_json(a.json, data)
    print(trials_markdown(entry))


def trials_markdown(entry) -> str:
    cm = lambda xs: ", ".join(f"{x * 100:.1f}" for x in xs) or "none"  # noqa: E731
    # as oil_runs.py measures an overhang: its longest run of adjacent columns [mm]
    longest = lambda xs: 1e3 * _longest_run(xs, OVERHANG_COLUMN * DX)  # noqa: E731
    lines = [
        f"{entry['case']}, snapshot {entry['snapshot']} (t = {entry['t0']:.3f} s) to the next "
        f"(t = {entry['t1']:.3f} s). Crest overhangs at the start: {cm(entry['before'])} cm; "
        f"stored at the end: {cm(entry['stored'])} cm from the left wall.",
        "",
        "| variant | steps | overhanging columns at the end [cm] | longest overhang [mm] "
        "| surface 2 cm before / after [mm] | CPU [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in entry["rows"]:
        fr = r.get("front")
        f = f"{fr['before'] * 1e3:.0f} / {fr['after'] * 1e3:.0f}" if fr else "-"
        lines.append(
            f"| {r['variant']} | {r['steps']} | {cm(r['columns'])} | {longest(r['columns']):.0f} "
            f"| {f} | {r['cpu_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="sphjax-out/oil", help="the oil runs' directory")
    ap.add_argument("--case", default="no-slip-1.2", choices=sorted(CASES))
    ap.add_argument("--snapshot", type=int, default=32, help="start from this snapshot")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    docs_tables.add_arguments(ap, os.path.join(docs_tables.DOCS, "model-notes.md"))
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(
            a.report, a.page, "oil_overhang_trials", {"trials": trials_markdown}, "studies"
        )
        return
    bad = [v for v in a.variants.split(",") if v not in VARIANTS]
    if bad:
        sys.exit(f"--variants: unknown {bad}; choose from {', '.join(VARIANTS)}")
    run(a)


if __name__ == "__main__":
    main()
