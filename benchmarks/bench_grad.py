"""Cost of gradients through whole runs: time of a gradient over a forward run, and the
memory of reverse mode against the number of steps for each checkpoint policy.

Memory is XLA's own accounting of the compiled program (``jitted.lower(...).compile()
.memory_analysis()``: temporaries + arguments + outputs), so it is measured without running
the 10⁵-step programs; times are medians of runs after compilation.

    python benchmarks/bench_grad.py --quick     # ~2 min: 10³-3·10³ steps, small tank only
    python benchmarks/bench_grad.py             # ~10 min: 10³-10⁵ steps, and the CLI case
    python benchmarks/bench_grad.py --memory-only    # the memory table alone (runs nothing)
    python benchmarks/bench_grad.py --json docs/grad.json
    python benchmarks/bench_grad.py --report docs/grad.json    # docs/gradient-checks.md's tables

``--json FILE`` writes every figure of the tables (with the command, XLA_FLAGS and jax
version); ``--report FILE`` rewrites the tables of ``docs/gradient-checks.md`` that the file holds,
running nothing.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import docs_tables
import jax
import jax.numpy as jnp
import numpy as np

from sphjax import scenes
from sphjax.grad import Objective
from sphjax.integrate import stable_dt
from sphjax.probes import depth_at

PROBES = (0.0, 0.05)
PAGE = os.path.join(docs_tables.DOCS, "gradient-checks.md")


def observe(scene, params, state):
    return {"depth": depth_at(scene, state.x, jnp.asarray(PROBES, state.x.dtype))}


def make_loss(depth):
    def loss(records):
        return jnp.mean((records["depth"] - depth) ** 2) * 1e6

    return loss


def small():
    """The 80-particle glycerine tank of the transform tests (0.1 m × 0.02 m, 4 rows)."""
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.003
    )
    return scene, params, 0.02


def cli_default():
    """`sphjax run`'s default case: glycerine, 1 m × 0.06 m, 9 rows (1350 particles)."""
    scene, params = scenes.sloshing_tank(rows=9)
    return scene, params, 0.06


def memory_mb(fn, *args) -> float:
    ma = jax.jit(fn).lower(*args).compile().memory_analysis()
    if ma is None:
        return float("nan")
    total = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    return total / 2**20


def objective(case, n_steps, remat, record_every, names=("mu", "omega")):
    scene, params, depth = case
    return Objective(
        scene,
        params,
        make_loss(depth),
        names=names,
        n_steps=n_steps,
        observe=observe,
        record_every=record_every,
        remat=remat,
    )


def interleaved(fns: dict, rounds: int) -> dict:
    """Median over ``rounds`` of each function's time divided by the first's, timed in turn
    within each round (the machine's drift cancels); also the first's median time [s]."""
    for f, x in fns.values():
        jax.block_until_ready(f(x))  # compile
    ratios = {k: [] for k in fns}
    base = []
    for _ in range(rounds):
        ts = {}
        for k, (f, x) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(x))
            ts[k] = time.perf_counter() - t0
        first = next(iter(ts.values()))
        base.append(first)
        for k in fns:
            ratios[k].append(ts[k] / first)
    out = {k: float(np.median(r)) for k, r in ratios.items()}
    out["seconds"] = float(np.median(base))
    return out


def _steps_label(n: int) -> str:
    """1000 → 10³, 3000 → 3·10³."""
    e = int(math.floor(math.log10(n)))
    m = n / 10**e
    sup = str(e).translate(str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹"))
    return (f"{m:g}·" if m != 1 else "") + f"10{sup}"


def _mib(v: float) -> str:
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}"


def memory_table(case, steps_list, policies, record_every) -> dict:
    """XLA's compiled memory of the reverse pass for each policy and number of steps."""
    mib = {str(p): [] for p in policies}
    for n in steps_list:
        for p in policies:
            ob = objective(case, n, p, record_every)
            v = ob.vector()
            grad = jax.value_and_grad(lambda x, ob=ob: ob.fn(x)[0])
            mib[str(p)].append(memory_mb(grad, v))
        print(f"memory, {n} steps: done", file=sys.stderr, flush=True)
    return dict(particles=case[0].n_particles, steps=list(steps_list), mib=mib)


def memory_markdown(entry: dict) -> str:
    """The memory table: a row per policy, a column per number of steps."""
    steps = entry["steps"]
    head = [f"reverse-mode memory [MiB], {entry['particles']} particles"]
    head += [_steps_label(n) + (" steps" if i == 0 else "") for i, n in enumerate(steps)]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---|" * len(steps)]
    for p, vals in entry["mib"].items():
        lines.append(f"| remat={p} | " + " | ".join(_mib(v) for v in vals) + " |")
    return "\n".join(lines)


TIMED = (
    ("nested", "reverse, remat=nested"),
    ("steps", "reverse, remat=steps"),
    ("3", "reverse, remat=3"),
    ("jvp1", "forward mode, 1 parameter (μ)"),
    ("jvp2", "forward mode, 2 parameters (μ, ω)"),
)


def time_column(case, n, record_every, label, rounds=5) -> dict:
    """Each gradient's time over the forward run's, for one case and number of steps."""
    ob = objective(case, n, "nested", record_every)
    one = objective(case, n, "nested", record_every, names=("mu",))
    fns = {"forward": (ob._value, ob.vector())}
    fns["nested"] = (ob._vg, ob.vector())
    for p in ("steps", 3):
        o = objective(case, n, p, record_every)
        fns[str(p)] = (o._vg, o.vector())
    fns["jvp1"] = (one._fwd, one.vector())
    fns["jvp2"] = (ob._fwd, ob.vector())
    r = interleaved(fns, rounds)
    print(f"times, {label}: done", file=sys.stderr, flush=True)
    return dict(
        label=label,
        particles=case[0].n_particles,
        steps=n,
        rounds=rounds,
        forward_s=r["seconds"],
        ratios={k: r[k] for k, _ in TIMED},
    )


def time_markdown(columns: list) -> str:
    """The time table: a row per gradient, a column per case (time over the forward run's)."""
    head = ["gradient time / forward time"] + [c["label"] for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---|" * len(columns)]
    lines.append(
        "| forward run [s] | " + " | ".join(f"{c['forward_s']:.3g}" for c in columns) + " |"
    )
    for k, name in TIMED:
        lines.append(f"| {name} | " + " | ".join(f"{c['ratios'][k]:.2f}×" for c in columns) + " |")
    return "\n".join(lines)


def cli_memory_markdown(entry: dict) -> str:
    lines = [
        f"| policy | compiled memory, {entry['steps']} steps (10 periods) [MiB] |",
        "|---|---|",
    ]
    lines += [f"| remat={p} | {v:.0f} |" for p, v in entry["mib"].items()]
    return "\n".join(lines)


RENDER = {"memory": memory_markdown, "times": time_markdown, "cli_memory": cli_memory_markdown}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--memory-only",
        action="store_true",
        help="only the small tank's memory table (XLA's analysis: nothing is run, and the "
        "figures do not depend on the machine's load)",
    )
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(a.report, a.page, "bench_grad", RENDER)
        return
    out = {}
    case = small()
    print(
        f"jax {jax.__version__}; small tank: {case[0].n_particles} particles, dt = "
        f"{0.9 * float(stable_dt(case[0], case[1])):.3g} s"
    )
    if a.quick:
        out["memory"] = memory_table(case, [1000, 3000], ["none", "nested"], 10)
    else:
        out["memory"] = memory_table(
            case, [1000, 10_000, 100_000], ["none", "steps", "nested", 3], 10
        )
    print("\n" + memory_markdown(out["memory"]) + "\n", flush=True)
    if not a.memory_only:
        columns = []
        for n in [1000] if a.quick else [1000, 10_000]:
            label = f"{case[0].n_particles} particles, {_steps_label(n)} steps"
            columns.append(time_column(case, n, 10, label))
        if not a.quick:
            columns += cli_case(out)
        out["times"] = columns
        print(time_markdown(columns), flush=True)
    if a.json:
        docs_tables.write_json(a.json, dict(docs_tables.meta("bench_grad", argv, **vars(a)), **out))


def cli_case(out: dict) -> list:
    """The CLI default case, 10 periods: memory compiled at full length (into ``out``), time
    per step measured on 500 steps and extrapolated; returns its time column."""
    scene, params, depth = big = cli_default()
    period = 2 * math.pi / float(params.omega)
    dt = 0.9 * float(stable_dt(scene, params))
    n10 = int(math.ceil(10 * period / dt))
    rec = max(1, round(period / 100 / dt))
    n10 = int(math.ceil(n10 / rec)) * rec
    print(
        f"\nCLI default case: {scene.n_particles} particles, glycerine, dt = {dt:.3g} s "
        f"(acoustic limit), 10 periods = {10 * period:.2f} s = {n10} steps, record every {rec}"
    )
    mib = {}
    for p in ("nested", 3):
        ob = objective(big, n10, p, rec)
        grad = jax.value_and_grad(lambda x, ob=ob: ob.fn(x)[0])
        mib[str(p)] = memory_mb(grad, ob.vector())
    out["cli_memory"] = dict(particles=scene.n_particles, steps=n10, mib=mib)
    print("\n" + cli_memory_markdown(out["cli_memory"]) + "\n", flush=True)
    col = time_column(big, 500, 100, f"{scene.n_particles} (CLI case), 500 steps")
    hours = col["forward_s"] / 500 * n10 / 3600
    col["extrapolated_10_periods_h"] = dict(
        forward=hours, nested=col["ratios"]["nested"] * hours, jvp1=col["ratios"]["jvp1"] * hours
    )
    print(
        f"extrapolated to 10 periods ({n10} steps): forward {hours:.1f} h, reverse (nested) "
        f"{col['ratios']['nested'] * hours:.1f} h, forward mode (1 parameter) "
        f"{col['ratios']['jvp1'] * hours:.1f} h"
    )
    return [col]


if __name__ == "__main__":
    main()
