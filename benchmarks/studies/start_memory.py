"""How long do perturbed starts stay apart? Two members of an ensemble, side by side.

    python benchmarks/studies/start_memory.py --json docs/start-memory.json   # the cases below
    python benchmarks/studies/start_memory.py --cases "oil,6,1,0.1,2;glycerine,3,1,none" --t-end 1
    python benchmarks/studies/start_memory.py --report docs/start-memory.json

The ensemble gradient (:mod:`sphjax.ensemble`) averages over runs whose starts differ by
10⁻³ dx, the part of a start an experiment does not control. That only samples the run's
noise if the members stay apart. Each case (liquid, H/dx, m = the μ multiplier, rezoning
interval [s] or "none", duration [s]) runs three members in the paper's tank, at ω/ω1 = 0.9
for oil and 1.0 for glycerine (the interFoam records' cases), as one batch, one member at a
time as a fit's members run on a CPU (:func:`sphjax.scan.resolve_member_block`): A and B,
two members of ``perturbed_states`` (10⁻³ dx apart), and A', A moved by 10 times less
(10⁻⁴ dx). Every 0.1 s (after each rezoning, when rezoned) it prints and keeps the largest
difference of velocity [m/s] and of position [dx] of B and of A' from A, and the share of
B's particles at A's position to the bit (rezoned: node by node, over the lattice nodes both
hold, and the share of B's nodes that A holds too). While the runs remember their starts the
differences keep their ratio, about 10·√2 at first; once both have fallen to what rounding
leaves, the ratio is about 1: the 10⁻³ dx start is then as forgotten as the 10⁻⁴ dx one, and
what the members differ by later is rounding, which only a chaotic flow grows.

``--json FILE`` keeps the cases already in FILE that this run does not measure (processes
with other cases add to one file). ``--report FILE`` rewrites the table of
``docs/calibration-oil.md`` from a ``--json`` file without running anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import scenes
from sphjax.driver import run
from sphjax.ensemble import perturbed_states
from sphjax.rezone import lattice_shape, with_rezoning
from sphjax.scan import resolve_member_block, stack_params
from sphjax.state import initial_state
from sphjax.tank import plan_fit
from sphjax.theory import liquid as table

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs_tables

import docs_tables  # noqa: E402

PAGE = os.path.join(docs_tables.DOCS, "calibration-oil.md")
RATIOS = {"oil": 0.9, "glycerine": 1.0}  # ω/ω1 of the interFoam record of each liquid
CASES = "oil,12,2.9633,0.1,9;oil,12,5.3994,0.1,9;oil,12,5.3994,none,3;glycerine,6,1,none,3"
SAMPLE = 0.1  # [s] between samples (the paper's rezoning interval for oil)


def parse_cases(text: str, t_end: float) -> list[tuple]:
    """``"liquid,rows,m,rezone[,t_end];..."`` as (liquid, H/dx, m, rezoning interval [s] or
    None, duration [s], ``t_end`` where a case names none)."""
    out = []
    for item in text.split(";"):
        lq, rows, m, rz, *t = item.split(",")
        if lq not in RATIOS or len(t) > 1:
            raise SystemExit(
                f"--cases: {item!r} must be liquid,H/dx,m,rezone[,t_end] with a liquid of "
                f"{sorted(RATIOS)}, e.g. oil,12,5.4,0.1,9"
            )
        dur = float(t[0]) if t else t_end
        if not (math.isfinite(dur) and dur > 0):
            raise SystemExit(f"--cases: {item!r}: the duration {dur} must be > 0 [s]")
        out.append((lq, int(rows), float(m), None if rz == "none" else float(rz), dur))
    return out


def one(lq: str, rows: int, m: float, rezone: float | None, t_end: float, seed: int) -> dict:
    """The three members of one case over ``t_end`` [s], sampled every :data:`SAMPLE` s (or
    after each rezoning)."""
    props = table(lq)
    scene, params = scenes.sloshing_tank(
        rows=rows, omega_ratio=RATIOS[lq], rho0=props.rho, mu=props.mu * m
    )
    _, dt, _ = plan_fit(scene, params, t_end, 20, 0.9)  # the step a fit takes
    scene = with_rezoning(scene, rezone, dt)
    every = scene.rezone_every or max(1, round(SAMPLE / float(dt)))  # after each rezoning
    n_steps = every * max(1, round(t_end / (every * float(dt))))
    samples = []

    def apart(x, v, i):
        """(max |Δv| [m/s], max |Δx| [dx], share at one position) of member ``i`` from A.
        Rezoned (sampled just after a rezoning), the particles sit on lattice nodes and are
        numbered anew each time, so one node taken by one member and not the other renumbers
        the rest: the members are compared node by node, over the nodes both hold, and Δx
        is 0 there by construction."""
        if not scene.rezone_every:
            same = np.all(x[i] == x[0], axis=-1)
            return np.max(np.abs(v[i] - v[0])), np.max(np.abs(x[i] - x[0])) / scene.dx, same

        def node(y):  # the lattice node each particle sits on, numbered as rezone numbers them
            k = np.round(y / scene.dx - 0.5).astype(np.int64)
            return k[:, 0] * lattice_shape(scene)[1] + k[:, 1]

        _, ia, ib = np.intersect1d(node(x[0]), node(x[i]), return_indices=True)
        return np.max(np.abs(v[i][ib] - v[0][ia])), 0.0, len(ia) / len(x[0])

    def sample(state, nb):
        x, v = np.asarray(state.x), np.asarray(state.v)
        (dv, dx, same), (dv2, dx2, _) = apart(x, v, 1), apart(x, v, 2)
        row = dict(
            t=float(np.asarray(state.t)[0]),
            dv=float(dv),  # B − A: 10⁻³ dx apart at the start
            dv_small=float(dv2),  # A' − A: 10⁻⁴ dx
            dx=float(dx),
            dx_small=float(dx2),
            same=float(np.mean(same)),  # B's share at A's positions (nodes, rezoned)
            vmax=float(np.max(np.abs(v))),
        )
        samples.append(row)
        print(
            f"  t = {row['t']:.2f} s: max |Δv| B−A {row['dv']:.2e}, A'−A {row['dv_small']:.2e} "
            f"m/s (ratio {ratio(row):.3g}); max |Δx| B−A {row['dx']:.2e} dx, A'−A "
            f"{row['dx_small']:.2e} dx; same position {100 * row['same']:.1f} %",
            flush=True,
        )
        return {}

    ab = perturbed_states(scene, params, 2, 1e-3, seed)
    shift = perturbed_states(scene, params, 1, 1e-4, seed + 1).x - initial_state(scene, params).x
    starts = jax.tree.map(lambda a: jnp.concatenate([a, a[:1]]), ab)  # A, B, A
    starts = dataclasses.replace(starts, x=starts.x.at[2].add(shift[0]))  # A, B, A'

    t0 = time.perf_counter()
    run(scene, stack_params([params] * 3), n_steps=n_steps, dt=dt, state=starts,
        record_every=every, snapshot=sample, snapshot_every=every, allow_unstable=True,
        member_block=resolve_member_block("auto"))  # fmt: skip
    return dict(
        liquid=lq, rows=rows, m=m, rezone_s=rezone, particles=scene.n_particles,
        steps=n_steps, dt=float(dt), seed=seed, samples=samples,
        wall_s=time.perf_counter() - t0,
    )  # fmt: skip


def ratio(row) -> float:
    """max |Δv| of the 10⁻³ dx pair over that of the 10⁻⁴ dx pair (nan when both are 0)."""
    return row["dv"] / row["dv_small"] if row["dv_small"] > 0 else math.nan


def table_markdown(runs) -> str:
    """One row per case (``--json``'s ``runs``): the largest velocity difference of the
    10⁻³ dx pair at the first sample, at its smallest and at the last, with the ratio to the
    10⁻⁴ dx pair's at each, and the share of particles at the same position at the last."""
    cols = [
        "case", "H/dx", "m", "rezoning", "max \\|Δv\\| of the 10⁻³ dx pair [m/s]: first sample",
        "smallest", "last", "ratio to the 10⁻⁴ dx pair: first, smallest, last",
        "same position, last", "wall [s]",
    ]  # fmt: skip
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in sorted(runs, key=lambda r: (r["liquid"], r["rezone_s"] is None, r["rows"], r["m"])):
        rows = r["samples"]
        a, b = rows[0], rows[-1]
        low = min(rows, key=lambda q: q["dv"])
        rz = "none" if r["rezone_s"] is None else f"every {r['rezone_s']:g} s"
        at = lambda q: f"{q['dv']:.1e} (t = {q['t']:.1f} s)"
        lines.append(
            f"| {r['liquid']} ω/ω1 = {RATIOS[r['liquid']]:g} | {r['rows']} | {r['m']:g} | {rz} "
            f"| {at(a)} | {at(low)} | {at(b)} "
            f"| {ratio(a):.3g}, {ratio(low):.3g}, {ratio(b):.3g} "
            f"| {100 * b['same']:.0f} % | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--cases", default=CASES, help="liquid,H/dx,m,rezone [s or none][,t_end [s]];..."
    )
    ap.add_argument("--t-end", type=float, default=3.0, help="duration of a case naming none")
    ap.add_argument("--seed", type=int, default=0, help="the members' draw")
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(
            a.report, a.page, "start_memory", {"start_memory": table_markdown}, "studies"
        )
        return
    out = []
    for case in parse_cases(a.cases, a.t_end):
        print(f"{case}:", flush=True)
        out.append(one(*case, a.seed))
        if a.json:  # after each case, with the other cases the file holds
            save(a.json, docs_tables.meta("start_memory", argv, folder="studies", **vars(a)), out)
    print("\n" + table_markdown(out))


def save(path: str, meta: dict, runs: list[dict]) -> None:
    """``runs`` into the JSON ``path`` with ``meta``, after the runs of other cases that
    ``path`` already holds (a case: liquid, H/dx, m, rezoning)."""
    key = lambda r: (r["liquid"], r["rows"], r["m"], r["rezone_s"])
    ours = {key(r) for r in runs}
    kept = []
    if os.path.exists(path):
        with open(path) as f:
            kept = [r for r in json.load(f)["start_memory"] if key(r) not in ours]
    docs_tables.write_json(path, dict(meta, start_memory=kept + runs))


if __name__ == "__main__":
    main()
