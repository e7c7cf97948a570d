"""Cost of gradients through whole runs: time of a gradient over a forward run, and the
memory of reverse mode against the number of steps for each checkpoint policy.

Memory is XLA's own accounting of the compiled program (``jitted.lower(...).compile()
.memory_analysis()``: temporaries + arguments + outputs), so it is measured without running
the 10⁵-step programs; times are medians of runs after compilation.

    python benchmarks/bench_grad.py --quick     # ~2 min: 10³-3·10³ steps, small tank only
    python benchmarks/bench_grad.py             # ~10 min: 10³-10⁵ steps, and the CLI case
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import scenes
from sphjax.grad import Objective
from sphjax.integrate import stable_dt
from sphjax.probes import depth_at

PROBES = (0.0, 0.05)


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


def memory_table(case, steps_list, policies, record_every):
    print("\nReverse-mode memory (XLA compiled memory analysis) [MiB]:\n")
    print("| steps | " + " | ".join(f"remat={p}" for p in policies) + " |")
    print("|---|" + "---|" * len(policies))
    for n in steps_list:
        row = []
        for p in policies:
            ob = objective(case, n, p, record_every)
            v = ob.vector()
            grad = jax.value_and_grad(lambda x, ob=ob: ob.fn(x)[0])
            row.append(f"{memory_mb(grad, v):.1f}")
        print(f"| {n} | " + " | ".join(row) + " |", flush=True)


def time_table(case, steps_list, record_every, label, rounds=5):
    print(
        f"\nTimes, {label} (float32; each a median over {rounds} rounds, over the forward run's "
        "time in the same round):\n"
    )
    print(
        "| steps | forward [s] | reverse nested | reverse steps | reverse 3 levels | "
        "forward mode, 1 parameter | forward mode, 2 parameters |"
    )
    print("|---|---|---|---|---|---|---|")
    for n in steps_list:
        ob = objective(case, n, "nested", record_every)
        one = objective(case, n, "nested", record_every, names=("mu",))
        fns = {"forward": (ob._value, ob.vector())}
        fns["nested"] = (ob._vg, ob.vector())
        for p in ("steps", 3):
            o = objective(case, n, p, record_every)
            fns[p] = (o._vg, o.vector())
        fns["jvp1"] = (one._fwd, one.vector())
        fns["jvp2"] = (ob._fwd, ob.vector())
        r = interleaved(fns, rounds)
        cells = " | ".join(f"{r[k]:.2f}×" for k in ("nested", "steps", 3, "jvp1", "jvp2"))
        print(f"| {n} | {r['seconds']:.3g} | {cells} |", flush=True)
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    case = small()
    print(
        f"small tank: {case[0].n_particles} particles, dt = "
        f"{0.9 * float(stable_dt(case[0], case[1])):.3g} s"
    )
    if a.quick:
        memory_table(case, [1000, 3000], ["none", "nested"], 10)
        time_table(case, [1000], 10, "small tank")
        return
    memory_table(case, [1000, 10_000, 100_000], ["none", "steps", "nested", 3], 10)
    time_table(case, [1000, 10_000], 10, "small tank")

    # The CLI default case, 10 periods: memory compiled at full length, time per step
    # measured on 500 steps and extrapolated.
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
    print("\n| policy | compiled memory, 10 periods [MiB] |\n|---|---|")
    for p in ("nested", 3):
        ob = objective(big, n10, p, rec)
        grad = jax.value_and_grad(lambda x, ob=ob: ob.fn(x)[0])
        print(f"| {p} | {memory_mb(grad, ob.vector()):.0f} |", flush=True)
    r = time_table(big, [500], 100, "CLI default case, 500 steps")
    hours = r["seconds"] / 500 * n10 / 3600
    print(
        f"\nextrapolated to 10 periods ({n10} steps): forward {hours:.1f} h, reverse (nested) "
        f"{r['nested'] * hours:.1f} h, forward mode (1 parameter) {r['jvp1'] * hours:.1f} h"
    )


if __name__ == "__main__":
    main()
