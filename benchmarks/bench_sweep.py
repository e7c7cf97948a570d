"""Sweep throughput: a batch of B members in one program against B runs one after another.

    python benchmarks/bench_sweep.py            # the docs/sweeps.md table (N ≈ 150, 1350, 15000)
    python benchmarks/bench_sweep.py --quick    # B = 1 and 8 only (4 at N = 15000)
    python benchmarks/bench_sweep.py --quick --cpu-time   # CPU seconds: a shared machine
    python benchmarks/bench_sweep.py --quick --cpu-time --json docs/sweep-batch.json
    python benchmarks/bench_sweep.py --report docs/sweep-batch.json   # docs/sweeps.md's tables
    python benchmarks/bench_sweep.py --responses --json docs/sweep-responses.json
                                                # the default sweep and --preset fast, timed

``--responses`` runs ``sphjax sweep --json`` as a user would (the default, then ``--preset
fast``), each in a child process timed by its wall and CPU seconds, and tabulates the mean
per-period maximum at 5 cm per member and where it peaks (``--responses-from A.json,B.json``
tabulates earlier ``sphjax sweep --json`` outputs instead; ``--sweep-args`` replaces the
option sets, ';'-separated).

``--json FILE`` writes every figure of the tables with the command, XLA_FLAGS and jax
version; ``--report FILE`` rewrites the tables of docs/sweeps.md that the file holds,
measuring nothing.

For the swaying glycerine tank (no-slip, Gaussian kernel) at a given size, members at
ω/ω1 spread over 0.5-2.0, each with the same Δt (the stable step of the batch), from rest:

- "sequential": one member's compiled chunk, timed for members 0 and B−1 and multiplied by
  B (the members cost the same per step; only ω differs);
- "vmap": all B members vmapped in one program (``sphjax.run``'s batch, one rebuild decision
  for the batch);
- "blocks of m": the members vmapped in blocks of m, the blocks one after another inside the
  same program (``run(member_block=m)``: each block its own rebuild decision);
- "2 devices": the batch sharded over two host devices (``--xla_force_host_platform_
  device_count=2``, in a child process) against the same batch on one of them.

Throughput is particle-steps per wall-second (B × N × steps / time), medians of repeats after
compilation. Memory per member is XLA's estimate for the compiled chunk (arguments, outputs
and temporaries) divided by B. The machine is shared: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import docs_tables

PAGE = os.path.join(docs_tables.DOCS, "sweeps.md")
SIZES = {150: 3, 1350: 9, 15000: 30}  # N -> H/dx of the 1 m × 6 cm tank


def _setup(rows, b, steps):
    import jax
    import jax.numpy as jnp
    import numpy as np

    import sphjax as sj
    from sphjax import scenes
    from sphjax.neighbours import allocate
    from sphjax.scan import prime_jit
    from sphjax.state import initial_state
    from sphjax.sweep import sweep_params

    scene, params = scenes.sloshing_tank(rows=rows)
    ratios = np.linspace(0.5, 2.0, b) if b > 1 else np.array([1.1])
    batch = sweep_params(scene, params, ratios)
    dt = float(np.min(np.asarray(sj.stable_dt(scene, batch))))
    state = jax.vmap(lambda p: initial_state(scene, p))(batch)
    nb1 = allocate(scene, state.x[0])
    nb = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), nb1)
    state, nb = prime_jit(scene, batch, state, nb, True)
    return scene, batch, state, nb, nb1, jnp.full((b,), dt, batch.dtype), steps


CLOCK = {"clock": time.perf_counter}  # wall, or this process's CPU time (--cpu-time)


def _median(fn, repeat):
    import jax

    out = jax.block_until_ready(fn())  # compile and run once
    clock = CLOCK["clock"]
    ts = []
    for _ in range(repeat):
        t0 = clock()
        out = jax.block_until_ready(fn())
        ts.append(clock() - t0)
    return statistics.median(ts), out


def _memory(jitted, *args, **kw) -> float:
    try:
        m = jitted.lower(*args, **kw).compile().memory_analysis()
        return float(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)
    except Exception:  # noqa: BLE001 (not every backend reports it)
        return float("nan")


def single_time(scene, batch, state, nb1, dt, steps, repeat, i):
    import jax

    from sphjax.scan import prime_jit, simulate_jit

    p = jax.tree.map(lambda a: a[i], batch)
    s = jax.tree.map(lambda a: a[i], state)
    s, n = prime_jit(scene, p, s, nb1, False)
    kw = dict(n_steps=steps, dt=dt[i], observe=None, record_every=steps, batched=False)
    t, out = _median(lambda: simulate_jit(scene, p, s, n, **kw), repeat)
    return t, int(out[3]), _memory(simulate_jit, scene, p, s, n, **kw)


def batch_time(scene, batch, state, nb, dt, steps, repeat, mesh=None, block=None):
    from sphjax.scan import simulate_jit, simulate_members

    kw = dict(n_steps=steps, dt=dt, observe=None, record_every=steps, batched=True)
    if mesh is None and block is None:
        fn, extra = simulate_jit, {}
    else:
        fn, extra = simulate_members, dict(mesh=mesh, block=block)
    t, out = _median(lambda: fn(scene, batch, state, nb, **kw, **extra), repeat)
    return t, int(out[3]), _memory(fn, scene, batch, state, nb, **kw, **extra)


def size_table(n_target, batches, steps, repeat, blocks):
    """The rows of one size (particle-steps per second of each layout) and one member's
    time per step."""
    rows = SIZES[n_target]
    out = []
    per_step = None
    for b in batches:
        scene, batch, state, nb, nb1, dt, k = _setup(rows, b, steps)
        n = scene.n_particles
        t0, r0, mem1 = single_time(scene, batch, state, nb1, dt, k, repeat, 0)
        t1, r1, _ = single_time(scene, batch, state, nb1, dt, k, repeat, b - 1)
        t_seq = b * 0.5 * (t0 + t1)
        per_step = per_step or 0.5 * (t0 + t1) / k
        t_vm, r_vm, mem_b = batch_time(scene, batch, state, nb, dt, k, repeat)
        work = b * n * k
        timed = {}
        for m in blocks:
            if b >= 4 and m < b and b % m == 0:  # blocks timed for the larger batches
                t_m, _, _ = batch_time(scene, batch, state, nb, dt, k, repeat, block=m)
                timed[str(m)] = work / t_m
        out.append(
            dict(n=n, rows=rows, b=b, steps=k, sequential=work / t_seq, vmap=work / t_vm,
                 blocks=timed, rebuilds_sequential=(r0 + r1) / 2, rebuilds_vmap=r_vm,
                 memory_sequential_mb=mem1 / 1e6, memory_vmap_mb=mem_b / b / 1e6)
        )  # fmt: skip
        print(f"N = {n}, B = {b}: done", file=sys.stderr, flush=True)
    return out, (n, per_step)


def batch_markdown(entry: dict) -> str:
    """The table of :func:`size_table`'s rows over the sizes (``--json``'s ``batch``
    entry): throughput of each layout over the sequential one's."""
    blocks = entry["blocks"]
    lines = [
        "| N | B | steps | sequential [particle-steps/s] | vmap / sequential | "
        + " | ".join(f"blocks of {m} / sequential" for m in blocks)
        + " | rebuilds seq / vmap | memory per member, seq / vmap [MB] |",
        "|" + "---|" * (7 + len(blocks)),
    ]
    for r in entry["rows"]:
        seq = r["sequential"]
        cells = [
            f"{r['blocks'][str(m)] / seq:.2f}" if str(m) in r["blocks"] else "" for m in blocks
        ]
        lines.append(
            f"| {r['n']} | {r['b']} | {r['steps']} | {seq:.3g} | {r['vmap'] / seq:.2f} | "
            + " | ".join(cells)
            + f" | {r['rebuilds_sequential']:.0f} / {r['rebuilds_vmap']} "
            f"| {r['memory_sequential_mb']:.2f} / {r['memory_vmap_mb']:.2f} |"
        )
    return "\n".join(lines)


def overhead_line(points):
    """What a batch could share at best: the fixed cost per step (a + b N fitted to one
    member's step time at each size). A batch of B saves at most (B − 1) a per B steps."""
    import numpy as np

    if len(points) < 2:
        return
    n, t = np.array(points, dtype=float).T
    slope, fixed = np.polyfit(n, t, 1)
    print(
        "\none member's step, fitted as a + b N over N = "
        + ", ".join(f"{int(v)}" for v in n)
        + f": a = {fixed * 1e6:.0f} µs per step, b = {slope * 1e9:.0f} ns per particle-step"
    )
    for ni, ti in points:
        bound = ti / (fixed / 8 + slope * ni)  # 8 members sharing a, nothing else
        print(
            f"  N = {ni}: a is {100 * fixed / ti:.0f} % of a step; a batch of 8 at best "
            f"{bound:.2f}× sequential"
        )


def sharded_child(sizes, b, steps, repeat):
    """Run in a process with two host devices: one device against both, same batch, in the
    CPU default layout (blocks of one member) and vmapped."""
    import jax

    from sphjax.sweep import device_mesh

    assert len(jax.devices()) == 2, jax.devices()
    out = []
    for n_target in sizes:
        scene, batch, state, nb, _, dt, k = _setup(SIZES[n_target], b, steps)
        n = scene.n_particles
        for block, layout in ((1, "blocks of 1"), (None, "vmap")):
            t1, _, _ = batch_time(scene, batch, state, nb, dt, k, repeat, block=block)
            t2, _, _ = batch_time(
                scene, batch, state, nb, dt, k, repeat, mesh=device_mesh(), block=block
            )
            work = b * n * k
            out.append(dict(n=n, b=b, steps=k, layout=layout, one=work / t1, two=work / t2))
    print("RESULT " + json.dumps(out))


def sharded_table(sizes, b, steps, repeat):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    cmd = [sys.executable, __file__, "--child", ",".join(map(str, sizes))]
    cmd += ["--child-batch", str(b), "--steps", str(steps), "--repeat", str(repeat)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode or not line:
        print(proc.stderr[-2000:])
        return None
    entry = dict(xla_flags=env["XLA_FLAGS"], rows=json.loads(line[0][7:]))
    print(f"\n### Two host devices (2 cores), batch of {b}, particle-steps/s (always wall)\n")
    print(sharded_markdown(entry))
    return entry


def sharded_markdown(entry) -> str:
    """The table of :func:`sharded_table` (``--json``'s ``sharded`` entry, measured in a
    child process with its own XLA_FLAGS)."""
    lines = [
        "| N | B | steps | layout | one device | two devices | two / one |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in entry["rows"]:
        lines.append(
            f"| {r['n']} | {r['b']} | {r['steps']} | {r['layout']} | {r['one']:.3g} "
            f"| {r['two']:.3g} | {r['two'] / r['one']:.2f} |"
        )
    return "\n".join(lines)


def _response_row(out: dict, args: str, timing: dict | None) -> dict:
    """One sweep's row: what it ran, its time and its 5 cm response per member."""
    members = out["members"]
    at5 = [m["probes"]["0.05"]["mean"] for m in members]
    ratios = [round(m["omega_ratio"], 4) for m in members]
    return dict(
        args=args, dx=out["dx"], particles=out["particles"], steps=out["steps"],
        member_steps=sum(m.get("steps", out["steps"]) for m in members),
        devices=len(out["devices"]), wall_s=(timing or {}).get("wall_s", out["wall_time_s"]),
        cpu_s=(timing or {}).get("cpu_s"), omega_ratios=ratios, eta5_mean=at5,
        eta5_std=[m["probes"]["0.05"]["std"] for m in members], peak=ratios[at5.index(max(at5))],
        retries=out["n_retries"], timing=timing,
    )  # fmt: skip


def responses(sets: list[str]) -> dict:
    """Run ``sphjax sweep --json`` with each option set in a child process, timed."""
    import resource
    import shlex
    import tempfile

    rows = []
    for opts in sets:
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "sphjax.cli", "sweep", *shlex.split(opts), "--json",
                   "--no-figures", "--output", os.path.join(tmp, "sweep.h5")]  # fmt: skip
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        row = _response_row(json.loads(proc.stdout), opts, dict(wall_s=wall, cpu_s=cpu))
        print(f"sphjax sweep {opts}: peak at {row['peak']:g}, {wall:.0f} s wall", flush=True)
        rows.append(row)
    return dict(rows=rows)


def responses_markdown(entry: dict) -> str:
    rows = entry["rows"]
    ratios = rows[0]["omega_ratios"]
    lines = [
        "| `sphjax sweep` | H/dx | N | steps (longest) | member-steps | devices | wall [min] | "
        "CPU [min] | " + " | ".join(f"{r:g}" for r in ratios) + " | peak |",
        "|---|---|---|---|---|---|---|---|" + "---|" * len(ratios) + "---|",
    ]  # fmt: skip
    for r in rows:
        cells = []
        for v, sd in zip(r["eta5_mean"], r["eta5_std"], strict=True):
            cell = f"{v * 1e3:.1f} ± {sd * 1e3:.1f}"
            cells.append(f"**{cell}**" if v == max(r["eta5_mean"]) else cell)
        cpu = f"{r['cpu_s'] / 60:.1f}" if r.get("cpu_s") else "-"
        lines.append(
            f"| {r['args'] or '(default)'} | {0.06 / r['dx']:.0f} | {r['particles']} | "
            f"{r['steps']} | {r.get('member_steps', '-')} | {r['devices']} | "
            f"{r['wall_s'] / 60:.1f} | {cpu} | "
            + " | ".join(cells) + f" | **{r['peak']:g}** |"
        )  # fmt: skip
    return "\n".join(lines)


RENDER = {"batch": batch_markdown, "sharded": sharded_markdown, "responses": responses_markdown}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="B = 1 and 8 (4 at N = 15000) only")
    ap.add_argument("--steps", type=int, default=None, help="steps per timed chunk")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-sharding", action="store_true", help="skip the two-device table")
    ap.add_argument("--sharding-only", action="store_true", help="only the two-device table")
    ap.add_argument(
        "--cpu-time",
        action="store_true",
        help="time by this process's CPU seconds (both cores count) instead of wall seconds: "
        "steadier on a shared machine",
    )
    ap.add_argument("--responses", action="store_true", help="time `sphjax sweep` runs")
    ap.add_argument("--sweep-args", default=";--preset fast", help="--responses: option sets")
    ap.add_argument(
        "--responses-from", default=None, help="--responses: earlier `sphjax sweep --json` files"
    )
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-batch", type=int, default=8, help=argparse.SUPPRESS)
    docs_tables.add_arguments(ap, PAGE)
    args = ap.parse_args()
    if args.report:
        docs_tables.report(args.report, args.page, "bench_sweep", RENDER)
        return
    if args.responses:
        if args.responses_from:
            rows = []
            for path in args.responses_from.split(","):
                with open(path) as f:
                    out = json.load(f)
                rows.append(_response_row(out, out.get("args", ""), out.get("process_time")))
            entry = dict(rows=rows)
        else:
            entry = responses(args.sweep_args.split(";"))
        print(responses_markdown(entry))
        if args.json:
            meta = docs_tables.meta("bench_sweep", **vars(args))
            docs_tables.write_json(args.json, dict(meta, responses=entry))
        return
    if args.cpu_time:
        CLOCK["clock"] = time.process_time
    if args.child:
        sizes = [int(s) for s in args.child.split(",")]
        sharded_child(sizes, args.child_batch, args.steps, args.repeat)
        return
    import jax

    print(f"jax {jax.__version__}, devices {jax.devices()}, {os.cpu_count()} CPUs")
    if args.quick:
        plan = [
            (150, (1, 8), args.steps or 600),
            (1350, (1, 8), args.steps or 200),
            (15000, (1, 4), args.steps or 40),
        ]
        big = [150, 1350]
    else:
        plan = [
            (150, (1, 2, 4, 8, 16), args.steps or 600),
            (1350, (1, 2, 4, 8, 16), args.steps or 200),
            (15000, (1, 4), args.steps or 60),
        ]
        big = [150, 1350]
    out = {}
    if not args.sharding_only:
        clock = "CPU" if CLOCK["clock"] is time.process_time else "wall"
        batch = dict(clock=clock, blocks=[1, 2], rows=[])
        points = []
        for n_target, batches, steps in plan:
            rows, point = size_table(n_target, batches, steps, args.repeat, blocks=(1, 2))
            batch["rows"] += rows
            points.append(point)
        print(f"\n### A batch against its members one after another, particle-steps/s ({clock})\n")
        print(batch_markdown(batch))
        overhead_line(points)
        out["batch"] = batch
    if not args.no_sharding:
        out["sharded"] = sharded_table(big, 8, 200, args.repeat)
    if args.json:
        docs_tables.write_json(
            args.json, dict(docs_tables.meta("bench_sweep", **vars(args)), **out)
        )


if __name__ == "__main__":
    main()
