"""Engine throughput: force evaluation, neighbour rebuild and the full step.

    python benchmarks/bench_engine.py            # the docs/benchmarks.md table (several minutes)
    python benchmarks/bench_engine.py --quick    # N = 2k only
    python benchmarks/bench_engine.py --terms    # only the cost of each optional term
    python benchmarks/bench_engine.py --first-step --json FILE   # only the time to first step
    python benchmarks/bench_engine.py --report FILE   # docs/benchmarks.md's tables from FILE
    python benchmarks/bench_engine.py --layouts --json FILE  # blocked pair loop against whole
    python benchmarks/bench_engine.py --profile --json FILE  # where the oil tank's step goes
    python benchmarks/bench_engine.py --targets --json FILE  # the targets, side by side
    python benchmarks/bench_engine.py --pairs --json FILE    # the pair kernel against XLA

Prints, for a dam-break column (walls on all four sides) of N ≈ 2k, 8k, 16k particles:
particle-evaluations/s and pair-interactions/s of one force evaluation (fluid pairs + ghost
bands + body force), the time of one forced neighbour rebuild, and for the 16.5k dam break the
full step (integrator, ghosts, amortised skin-triggered rebuilds) in particle-steps/s.
"per CPU-second" divides by the CPU time of this process (both cores count), the basis of
the peers' figures quoted in docs/benchmarks.md.

``--json FILE`` writes every figure of the tables with the command, XLA_FLAGS, jax version
and cores; ``--report FILE`` rewrites the tables of docs/benchmarks.md that the file holds
(marked regions, see docs_tables.py) without measuring anything.

Times are medians of repeated calls after compilation. This machine is shared: compare the
ratios within one run rather than absolute figures across runs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import docs_tables
import jax
import jax.numpy as jnp
import numpy as np

from sphjax import scenes
from sphjax.driver import simulate
from sphjax.forces import rates
from sphjax.integrate import prime, stable_dt
from sphjax.kernels import Kernel
from sphjax.neighbours import CAPACITY_MULTIPLIER, allocate, enlarged, rebuild
from sphjax.state import initial_state


def _median_time(fn, *args, repeat=7):
    """Median wall time of a call after compilation [s]."""
    jax.block_until_ready(fn(*args))  # compile
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _timed(fn, *args):
    """(result, wall seconds, CPU seconds of this process) of one call."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - w0, time.process_time() - c0


def _column(n_target, kernel, dtype):
    rows = int(round(np.sqrt(2 * n_target)))  # a × 2a column: rows × rows/2 particles
    rows += rows % 2
    return scenes.dam_break(rows=rows, kernel=kernel, dtype=dtype)


def _interacting_pairs(scene, x, idx):
    n = x.shape[0]
    xp = jnp.concatenate([x, jnp.full((1, 2), 1e4, x.dtype)])
    d = x[:, None, :] - xp[idx]
    r2 = jnp.sum(d * d, axis=-1)
    return int(jnp.sum((r2 < scene.support**2) & (idx < n)))


def _jaxmd_rebuild(scene, x):
    """Median time of a forced rebuild of jax-md's Dense list (cell list + distance prune)
    for the same scene and radius: the builder sphjax used before its own."""
    from jax_md import partition, space

    m = 2.0 * scene.cutoff
    box = np.array([scene.length + 2 * m, scene.height + 2 * m])
    fns = partition.neighbor_list(
        space.free()[0],
        box,
        r_cutoff=scene.cutoff,
        dr_threshold=0.0,
        capacity_multiplier=CAPACITY_MULTIPLIER,
        format=partition.NeighborListFormat.Dense,
    )
    nbrs = fns.allocate(x + m)
    return _median_time(jax.jit(lambda y, nb: nb.update(y).idx), x + m + 1e-6, nbrs, repeat=3)


def force_table(sizes, dtypes) -> list:
    """One force evaluation and one forced rebuild per size, kernel and dtype: the rows."""
    rows = []
    for n_target in sizes:
        for kernel in (Kernel.GAUSSIAN, Kernel.WENDLAND_C2):
            for dtype in dtypes:
                with jax.enable_x64(dtype == "float64"):
                    scene, params = _column(n_target, kernel, dtype)
                    s = initial_state(scene, params)
                    nb = allocate(scene, s.x)
                    f = jax.jit(
                        lambda x, v, d, nb, sc=scene, p=params: rates(sc, p, x, v, d, 0.0, nb)[:2]
                    )
                    t_f = _median_time(f, s.x, s.v, s.delta, nb)
                    g = jax.jit(lambda x, nb, sc=scene: rebuild(sc, x, nb).idx)
                    t_r = _median_time(g, s.x + 1e-6, nb, repeat=3)
                    pairs = _interacting_pairs(scene, s.x, nb.idx)
                    rows.append(
                        dict(n=scene.n_particles, kernel=kernel.value, dtype=dtype, pairs=pairs,
                             width=nb.idx.shape[1], force_s=t_f, rebuild_s=t_r,
                             jaxmd_rebuild_s=_jaxmd_rebuild(scene, s.x))
                    )  # fmt: skip
                    print(f"forces: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def force_markdown(rows) -> str:
    """The table of :func:`force_table`'s rows."""
    lines = [
        "| N | kernel | dtype | neighbours/particle | list width K | force eval [ms] "
        "| particle-evals/s | pair-interactions/s | rebuild [ms] | rebuild / eval "
        "| jax-md rebuild [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n, t_f, t_r, pairs = r["n"], r["force_s"], r["rebuild_s"], r["pairs"]
        lines.append(
            f"| {n} | {r['kernel']} | {r['dtype']} | {pairs / n:.1f} | {r['width']} "
            f"| {t_f * 1e3:.2f} | {n / t_f:.3g} | {pairs / t_f:.3g} "
            f"| {t_r * 1e3:.1f} | {t_r / t_f:.1f} | {r['jaxmd_rebuild_s'] * 1e3:.1f} |"
        )
    return "\n".join(lines)


def full_step(n_target, kernel, t_window=1.0, dtype="float32", skin=None, capacity=None):
    """Particle-steps/s of the whole dam-break step, rebuilds included, over T ∈ [0, t_window]
    (T = t √(2g/a)), with the step as used by `sphjax.run`."""
    with jax.enable_x64(dtype == "float64"):
        scene, params = _column(n_target, kernel, dtype)
        if skin is not None:
            scene = scene.replace(skin=skin)
        a = 0.05715
        t_end = t_window / np.sqrt(2 * 9.81 / a)
        dt = stable_dt(scene, params)
        n_steps = int(np.ceil(t_end / float(dt)))
        s = initial_state(scene, params)
        kw = {} if capacity is None else {"capacity_multiplier": capacity}
        nb = allocate(scene, s.x, **kw)
        s = prime(scene, params, s, nb)
        sim = jax.jit(lambda s, nb: simulate(scene, params, s, nb, n_steps=n_steps, dt=dt))
        k0, resized = nb.width, 0
        # The column's collapse packs particles closer than the lattice: as the run driver
        # does, a run whose list overflowed is repeated with a larger one (and the time of a
        # run that did not overflow is reported).
        while bool((out := jax.block_until_ready(sim(s, nb)))[1].overflowed):  # compile, run
            nb, resized = enlarged(scene, s.x, out[1]), resized + 1
        out, wall, cpu = _timed(sim, s, nb)
        row = dict(n=scene.n_particles, kernel=kernel.value, dtype=dtype, skin=scene.skin,
                   capacity=capacity or CAPACITY_MULTIPLIER, width_start=k0, width_run=nb.width,
                   reruns=resized, steps=n_steps, rebuilds=int(out[3]), wall_s=wall,
                   cpu_s=cpu)  # fmt: skip
        print(f"full step: {row}", file=sys.stderr, flush=True)
        return row


def full_step_markdown(rows) -> str:
    """The table of :func:`full_step`'s rows."""
    lines = [
        "| N | kernel | dtype | skin [dx] | capacity × | K at start → run (re-runs) | steps "
        "| rebuilds | wall [s] | particle-steps/s | per CPU-second |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        work = r["n"] * r["steps"]
        lines.append(
            f"| {r['n']} | {r['kernel']} | {r['dtype']} | {r['skin']} | {r['capacity']} "
            f"| {r['width_start']} → {r['width_run']} ({r['reruns']}) | {r['steps']} "
            f"| {r['rebuilds']} | {r['wall_s']:.2f} | {work / r['wall_s']:.3g} "
            f"| {work / r['cpu_s']:.3g} |"
        )
    return "\n".join(lines)


def _layout_cases(quick: bool):
    """(name, scene, params, state, nb, dt, n_steps) of the cases the layouts are compared on:
    the 16.5k dam break with both kernels (T ∈ [0, 0.3]), and the swaying tank (no-slip,
    ω/ω1 = 1.2, the defaults of ``sphjax run``: rezoning, δ-SPH for oil) of glycerine at
    H/dx = 9 and of oil at the paper's dx = 2 mm (H/dx = 30), from rest, over 0.05 periods."""
    from sphjax.rezone import with_rezoning
    from sphjax.sloshing import CaseOptions, build_case

    out = []
    for kernel in (Kernel.GAUSSIAN, Kernel.WENDLAND_C2):
        scene, params = _column(2000 if quick else 16500, kernel, "float32")
        dt = float(stable_dt(scene, params))
        n_steps = int(np.ceil(0.3 / np.sqrt(2 * 9.81 / 0.05715) / dt))
        out.append((f"dam break, {kernel.value}", scene, params, dt, n_steps))
    tanks = [("glycerine", dict(rows=9))] + ([] if quick else [("oil", dict(dx=0.002))])
    for liquid, size in tanks:
        case = build_case(CaseOptions(liquid=liquid, wall="no-slip", omega_ratio=1.2, **size))
        scene, params = case.scene, case.params
        dt = float(stable_dt(scene, params))
        scene = with_rezoning(scene, case.rezone_interval, dt)
        period = 2 * np.pi / float(params.omega)
        rows = round(0.06 / scene.dx)
        out.append((f"tank, {liquid}, H/dx = {rows}", scene, params, dt,
                    int(np.ceil(0.05 * period / dt))))  # fmt: skip
    cases = []
    for name, scene, params, dt, n_steps in out:
        s = initial_state(scene, params)
        nb = allocate(scene, s.x)
        cases.append((name, scene, params, prime(scene, params, s, nb), nb, dt, n_steps))
    return cases


@contextlib.contextmanager
def _rows(value):
    """``sphjax.blocks.ROWS`` set to ``value`` for what is traced inside (restored after)."""
    from sphjax import blocks

    default, blocks.ROWS = blocks.ROWS, value
    try:
        yield
    finally:
        blocks.ROWS = default


def layouts_table(rounds=2, quick=False):
    """The full step with the pair loop in blocks of ``sphjax.blocks.ROWS`` targets (the
    default) against the whole [n, K] arrays at once (``ROWS = 0``, the earlier layout): per
    case, each layout compiled once, then ``rounds`` interleaved timed runs; the rows hold
    every round's CPU seconds and the median of the per-round ratios."""
    from sphjax import blocks

    default = blocks.ROWS
    rows = []
    for name, scene, params, s, nb, dt, n_steps in _layout_cases(quick):
        sims = {}
        for layout in (default, 0):  # each traced with its own setting, then kept compiled
            sim = jax.jit(lambda s, nb, sc=scene, p=params, k=n_steps, d=dt: simulate(
                sc, p, s, nb, n_steps=k, dt=d))  # fmt: skip
            with _rows(layout):
                while bool((out := jax.block_until_ready(sim(s, nb)))[1].overflowed):
                    nb = enlarged(scene, s.x, out[1])
            sims[layout] = sim
        cpu = {layout: [] for layout in sims}
        for _ in range(rounds):
            for layout, sim in sims.items():
                out, _, c = _timed(sim, s, nb)
                cpu[layout].append(c)
        ratios = [w / b for b, w in zip(cpu[default], cpu[0], strict=True)]
        row = dict(case=name, n=scene.n_particles, kernel=scene.kernel.value,
                   width=nb.width, bands=sum(nb.band_capacity), steps=n_steps,
                   rebuilds=int(out[3]), rows=default, cpu_blocked_s=cpu[default],
                   cpu_whole_s=cpu[0], speedup=statistics.median(ratios))  # fmt: skip
        print(f"layouts: {row}", file=sys.stderr, flush=True)
        rows.append(row)
    return rows


def layouts_markdown(rows) -> str:
    """The table of :func:`layouts_table`'s rows."""
    lines = [
        "| case | N | list width K | ghost-band rows | steps | rebuilds "
        "| whole: particle-steps per CPU-second | blocks of 128: particle-steps per CPU-second "
        "| speed-up (median of rounds) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        work = r["n"] * r["steps"]
        whole, blocked = statistics.median(r["cpu_whole_s"]), statistics.median(r["cpu_blocked_s"])
        lines.append(
            f"| {r['case']} | {r['n']} | {r['width']} | {r['bands']} | {r['steps']} "
            f"| {r['rebuilds']} | {work / whole:.3g} | {work / blocked:.3g} "
            f"| **{r['speedup']:.2f}×** |"
        )
    return "\n".join(lines)


TARGETS = {"gaussian": 3.5, "wendland-c2": 2.5}  # full step against the whole layout
F64_TARGET = 2.0  # float64 at most this many times float32's cost
OIL_TARGET_H = 1.0  # the paper's oil case, 10 periods on one core


def _dam_break_sims(kernel, t_window):
    """(config name, jitted full step, state, list, n_steps, dtype, ROWS) of the 16.5k dam
    break over T ∈ [0, t_window] for the targets: the pair loop in blocks (the default) and
    whole (the comparison layout), float32, and in blocks in float64; each compiled with its
    own settings (and re-run with a longer list while the collapse overflows it)."""
    from sphjax import blocks

    out = []
    for name, dtype, layout in (("blocks", "float32", blocks.ROWS), ("whole", "float32", 0),
                                ("blocks, float64", "float64", blocks.ROWS)):  # fmt: skip
        with jax.enable_x64(dtype == "float64"), _rows(layout):
            scene, params = _column(16500, kernel, dtype)
            dt = stable_dt(scene, params)
            n_steps = int(np.ceil(t_window / np.sqrt(2 * 9.81 / 0.05715) / float(dt)))
            s = initial_state(scene, params)
            nb = allocate(scene, s.x)
            s = prime(scene, params, s, nb)
            sim = jax.jit(lambda s, nb, sc=scene, p=params, k=n_steps, d=dt: simulate(
                sc, p, s, nb, n_steps=k, dt=d))  # fmt: skip
            width0 = nb.width
            while bool((r := jax.block_until_ready(sim(s, nb)))[1].overflowed):
                nb = enlarged(scene, s.x, r[1])
            pairs = _interacting_pairs(scene, s.x, nb.idx)
        out.append(dict(config=name, sim=sim, state=s, nbrs=nb, steps=n_steps, dtype=dtype,
                        layout=layout, n=scene.n_particles, width_start=width0,
                        width=nb.width, neighbours=pairs / scene.n_particles))  # fmt: skip
    return out


def _checkpoint_state(scene, params, path):
    """(scene, primed state, list) of a checkpoint of the oil run at ``path``: the scene with
    the run's own rezoning interval in steps (its Δt)."""
    from sphjax.checkpoint import load
    from sphjax.io import read_checkpoint

    stored = read_checkpoint(path)
    meta = stored["meta"]
    scene = scene.replace(rezone_every=stored["scene"]["rezone_every"])
    ck = load(path, scene, params, meta["n_steps"], meta["record_every"], None)
    return scene, prime(scene, params, ck.state, ck.nbrs), ck.nbrs


def _median_ratio(a, b):
    """Median over rounds of a[i] / b[i]."""
    return statistics.median([x / y for x, y in zip(a, b, strict=True)])


def targets_table(rounds=2, t_window=1.0, oil_periods=0.2, state_path=None, quick=False):
    """The engine's targets measured in one run, one XLA thread assumed: the 16.5k dam
    break's full step (T ∈ [0, t_window]) per kernel in blocks, whole and in float64, timed
    in ``rounds`` interleaved rounds (ratios are medians of the rounds' ratios); and the
    paper's oil case (dx = 2 mm, Gaussian, no-slip, ω/ω1 = 1.2, the defaults of ``sphjax
    run``) timed over ``oil_periods`` from rest (or from the state of a checkpoint of that
    run, ``state_path``) and extrapolated to 10 periods. ``quick``: the dam break over
    T ∈ [0, 0.2], and glycerine's tank at H/dx = 9 in place of oil's."""
    from sphjax import blocks

    rows = []
    for kernel in (Kernel.GAUSSIAN, Kernel.WENDLAND_C2):
        sims = _dam_break_sims(kernel, 0.2 if quick else t_window)
        cpu = {c["config"]: [] for c in sims}
        for _ in range(rounds):
            for c in sims:
                with jax.enable_x64(c["dtype"] == "float64"), _rows(c["layout"]):
                    out, _, t = _timed(c["sim"], c["state"], c["nbrs"])
                cpu[c["config"]].append(t)
                c["rebuilds"] = int(out[3])
        for c in sims:
            own, f32 = cpu[c["config"]], c["dtype"] == "float32"
            rows.append(
                dict(
                    part="dam break", kernel=kernel.value, config=c["config"],
                    dtype=c["dtype"], rows=c["layout"], n=c["n"], steps=c["steps"],
                    rebuilds=c["rebuilds"], width_start=c["width_start"], width=c["width"],
                    neighbours=c["neighbours"], cpu_s=own,
                    particle_steps_per_cpu_s=c["n"] * c["steps"] / statistics.median(own),
                    speedup_vs_whole=_median_ratio(cpu["whole"], own) if f32 else None,
                    target_speedup=TARGETS[kernel.value] if c["config"] == "blocks" else None,
                    cost_vs_float32=None if f32 else _median_ratio(own, cpu["blocks"]),
                )
            )  # fmt: skip
            print(f"targets: {rows[-1]}", file=sys.stderr, flush=True)
    # the last tank: oil at dx = 2 mm (glycerine at H/dx = 9 with quick)
    case, scene, params, s, nb, dt, _ = [c for c in _layout_cases(quick) if "tank" in c[0]][-1]
    if state_path is not None:
        scene, s, nb = _checkpoint_state(scene, params, state_path)
    period = 2 * np.pi / float(params.omega)
    n_steps = int(np.ceil(oil_periods * period / dt))
    sim = jax.jit(lambda s, nb: simulate(scene, params, s, nb, n_steps=n_steps, dt=dt))
    while bool((r := jax.block_until_ready(sim(s, nb)))[1].overflowed):
        nb = enlarged(scene, s.x, r[1])
    out, wall, c = _timed(sim, s, nb)
    steps_10 = int(np.ceil(10 * period / dt))
    rows.append(dict(part="oil tank", case=case, kernel=scene.kernel.value, config="blocks",
                     dtype="float32", rows=blocks.ROWS, n=scene.n_particles, steps=n_steps,
                     periods=oil_periods, rebuilds=int(out[3]), width=nb.width,
                     state="checkpoint" if state_path else "from rest", t_start=float(s.t),
                     cpu_s=[c], wall_s=wall, particle_steps_per_cpu_s=scene.n_particles *
                     n_steps / c, steps_10_periods=steps_10,
                     hours_10_periods=c / n_steps * steps_10 / 3600,
                     target_hours=OIL_TARGET_H))  # fmt: skip
    print(f"targets: {rows[-1]}", file=sys.stderr, flush=True)
    print(f"{case}, 10 periods ({steps_10} steps) on one core, extrapolated "
          f"from {oil_periods:g} periods: {rows[-1]['hours_10_periods']:.2f} h "
          f"(aimed at <= {OIL_TARGET_H:g} h)", flush=True)  # fmt: skip
    return rows


def targets_markdown(rows) -> str:
    """The table of :func:`targets_table`'s rows."""
    lines = [
        "| case | kernel | layout | N | neighbours/particle | K at start → run | steps "
        "| rebuilds | particle-steps per CPU-second | against whole (aim) "
        f"| float64 against float32 (aim ≤ {F64_TARGET:g}×) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["part"] == "oil tank":
            continue
        sp = "" if r["speedup_vs_whole"] is None else f"{r['speedup_vs_whole']:.2f}×"
        if r["target_speedup"]:
            sp = f"**{sp}** (≥ {r['target_speedup']:g}×)"
        f64 = "" if r["cost_vs_float32"] is None else f"**{r['cost_vs_float32']:.2f}×**"
        lines.append(
            f"| {r['part']} | {r['kernel']} | {r['config']} | {r['n']} | {r['neighbours']:.1f} "
            f"| {r['width_start']} → {r['width']} | {r['steps']} | {r['rebuilds']} "
            f"| {r['particle_steps_per_cpu_s']:.3g} | {sp} | {f64} |"
        )
    for r in rows:
        if r["part"] == "oil tank":
            lines.append(
                f"\n{r['case']} (N = {r['n']}, {r['kernel']}, K = {r['width']}), "
                f"{r['periods']:g} periods {r['state']} ({r['steps']} steps, {r['rebuilds']} "
                f"rebuilds): {r['particle_steps_per_cpu_s']:.3g} particle-steps per "
                f"CPU-second, so 10 periods ({r['steps_10_periods']} steps) take "
                f"**{r['hours_10_periods']:.2f} h** of one core (aim ≤ {r['target_hours']:g} h)."
            )
    return "\n".join(lines)


def _cpu_per_call(fn, *args, repeat=10):
    """CPU seconds of one call after compilation (the least of three batches of ``repeat``)."""
    jax.block_until_ready(fn(*args))
    best = math.inf
    for _ in range(3):
        c0 = time.process_time()
        for _ in range(repeat):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.process_time() - c0) / repeat)
    return best


def profile_table(advance_steps=300, n_steps=200, state_path=None):
    """Where the oil tank's step goes (dx = 2 mm, no-slip, ω/ω1 = 1.2, the defaults of
    ``sphjax run``), after ``advance_steps`` steps from rest, or at the state of a checkpoint
    of that run (``state_path``, e.g. ``benchmarks/oil_runs.py``'s): CPU seconds of each part,
    compiled on its own, and of the whole step over ``n_steps`` steps."""
    from sphjax import blocks
    from sphjax.eos import pressure_over_rho0
    from sphjax.equations import Fields, pair_sums
    from sphjax.forces import padded_fields, take_fields
    from sphjax.motion import body_force

    ((_, scene, params, s, nb, dt, _),) = [c for c in _layout_cases(False) if "oil" in c[0]]
    sim = jax.jit(lambda s, nb, k: simulate(scene, params, s, nb, n_steps=k, dt=dt),
                  static_argnums=2)  # fmt: skip
    if state_path is None:
        s, nb, _, _ = sim(s, nb, advance_steps)
    else:
        scene, s, nb = _checkpoint_state(scene, params, state_path)
    x, v, d, t = s.x, s.v, s.delta, s.t
    n = x.shape[0]
    fp = jax.jit(lambda x, v, d: padded_fields(x, v, d, *(lambda p, i: (p * i * i, i))(
        pressure_over_rho0(d, params.c_s), 1.0 / (1.0 + d))))(x, v, d)  # fmt: skip
    f_body = body_force(scene, params, t)
    nowalls = scene.replace(walls=frozenset())

    def arithmetic(me, *b):  # the pair terms on fields gathered beforehand
        a = Fields(*(f[me][:, None] for f in fp))
        return pair_sums(scene, params, a, Fields(*b), f_body)

    gathered = jax.jit(lambda idx: take_fields(fp, idx))(nb.idx)
    me = jnp.arange(n)
    parts = {
        "force evaluation (fluid + ghost pairs, body force)": jax.jit(
            lambda x, v, d, nb: rates(scene, params, x, v, d, t, nb)[:2]),
        "fluid pairs only": jax.jit(
            lambda x, v, d, nb: rates(nowalls, params, x, v, d, t, nb)[:2]),
        "fluid pairs only, whole (ROWS = 0)": "whole",
        "fluid pairs: gathers of the 7 fields (summed per row)": jax.jit(lambda idx: (
            blocks.in_blocks(lambda i: tuple(jnp.sum(g, axis=1) for g in take_fields(fp, i)),
                             idx))),
        "fluid pairs: arithmetic on fields gathered beforehand (read from memory)": jax.jit(
            lambda *b: blocks.in_blocks(arithmetic, me, *b)),
        "neighbour rebuild": jax.jit(lambda x, nb: rebuild(scene, x, nb).idx),
    }  # fmt: skip
    args = {
        "fluid pairs: gathers of the 7 fields (summed per row)": (nb.idx,),
        "fluid pairs: arithmetic on fields gathered beforehand (read from memory)": tuple(gathered),
        "neighbour rebuild": (x + 1e-7, nb),
    }
    rows = []
    for name, fn in parts.items():
        if fn == "whole":
            fn = jax.jit(lambda x, v, d, nb: rates(nowalls, params, x, v, d, t, nb)[:2])
            with _rows(0):
                jax.block_until_ready(fn(x, v, d, nb))  # traced with ROWS = 0
        c = _cpu_per_call(fn, *args.get(name, (x, v, d, nb)))
        rows.append(dict(part=name, cpu_s=c))
        print(f"profile: {rows[-1]}", file=sys.stderr, flush=True)
    jax.block_until_ready(sim(s, nb, n_steps))
    c0 = time.process_time()
    out = jax.block_until_ready(sim(s, nb, n_steps))
    rows.append(dict(part="whole step (scan)", cpu_s=(time.process_time() - c0) / n_steps,
                     rebuilds_per_step=int(out[3]) / n_steps))  # fmt: skip
    slots = n * nb.width
    for r in rows:
        r.update(n=n, width=nb.width, bands=sum(nb.band_capacity), slots=slots,
                 time_s=float(s.t), state="checkpoint" if state_path else "from rest")  # fmt: skip
    return rows


def profile_markdown(rows) -> str:
    """The table of :func:`profile_table`'s rows."""
    r0 = rows[0]
    lines = [
        f"State: {r0['state']}, t = {r0['time_s']:.3f} s; N = {r0['n']}, K = {r0['width']} "
        f"({r0['slots']} fluid slots), ghost-band rows {r0['bands']}\n",
        "| part | CPU per call [ms] | per fluid slot [ns] |",
        "|---|---|---|",
    ]
    for r in rows:
        extra = ""
        if "rebuilds_per_step" in r:
            extra = f" ({r['rebuilds_per_step']:.3f} rebuilds per step)"
        lines.append(
            f"| {r['part']}{extra} | {r['cpu_s'] * 1e3:.2f} | {r['cpu_s'] / r['slots'] * 1e9:.1f} |"
        )
    return "\n".join(lines)


def terms_table(rows=15):
    """What each optional term costs in one force evaluation of the swaying tank (L = 1 m,
    H/dx = ``rows``): a scene without a term pays nothing for it."""
    from sphjax import Viscosity, Wall

    base, params = scenes.sloshing_tank(rows=rows)
    cases = [
        ("no viscosity, sway, 4 walls + corners", base.replace(viscosity=Viscosity.NONE)),
        ("artificial viscosity (α)", base.replace(viscosity=Viscosity.ARTIFICIAL)),
        ("Cleary viscosity (μ, the paper's)", base),
        ("Morris viscosity (μ)", base.replace(viscosity=Viscosity.MORRIS)),
        ("no viscosity, no sway", base.replace(viscosity=Viscosity.NONE, sway=False)),
        (
            "no viscosity, ghosts on the bottom only",
            base.replace(viscosity=Viscosity.NONE, walls=frozenset({Wall.BOTTOM})),
        ),
        ("no viscosity, no ghosts", base.replace(viscosity=Viscosity.NONE, walls=frozenset())),
    ]
    rows = []
    for name, scene in cases:
        s = initial_state(scene, params)
        nb = allocate(scene, s.x)
        f = jax.jit(lambda x, v, d, nb, sc=scene: rates(sc, params, x, v, d, 0.1, nb)[:2])
        t_f = _median_time(f, s.x, s.v, s.delta, nb, repeat=15)
        cost = f.lower(s.x, s.v, s.delta, nb).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        rows.append(dict(scene=name, force_s=t_f, flops=float(cost["flops"])))
    print(f"\n## Cost of each term: one force evaluation, swaying tank, N = {base.n_particles}\n")
    print(terms_markdown(rows))
    return rows


def terms_markdown(rows) -> str:
    """The table of :func:`terms_table`'s rows (relative to the first row)."""
    lines = ["| scene | force eval [ms] | relative | compiled flops |", "|---|---|---|---|"]
    for r in rows:
        rel = r["force_s"] / rows[0]["force_s"]
        lines.append(f"| {r['scene']} | {r['force_s'] * 1e3:.3f} | {rel:.2f} | {r['flops']:.3g} |")
    return "\n".join(lines)


FIRST_STEP = ["run", "--periods", "0.05", "--no-figures", "--json"]


def _child_cpu(cmd, env):
    """(completed process, CPU seconds of the child, wall seconds)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return out, cpu, wall


def first_step_table(repeat=2):
    """The default case's ``sphjax run --periods 0.05`` in fresh processes: with the
    persistent compilation cache off, cold (an empty directory) and warm (the directory the
    cold run filled), the pair kernel's build cached; and with both cold (the kernel built
    in the process, as on a fresh machine). Each row: CPU and wall seconds of the whole
    process, the seconds the run reports for compilation (tracing, lowering, XLA, or
    loading from the cache), and for comparison the CPU seconds of ``import sphjax`` alone.
    Medians of ``repeat``."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = dict(os.environ)
        imp = [_child_cpu([sys.executable, "-c", "import sphjax"], base)[1] for _ in range(repeat)]
        cases = [
            ("off", "off", False),
            ("cold", None, False),
            ("warm", os.path.join(tmp, "xla"), False),
            ("cold, kernel built", None, True),
        ]
        for name, where, build in cases:
            got = []
            for i in range(repeat):
                # the first cold run fills the directory the warm runs read, in place (a
                # directory moved elsewhere was found not to be read back)
                cache = where or os.path.join(tmp, "xla" if i == 0 and not build else f"{name}{i}")
                env = dict(base, SPHJAX_COMPILE_CACHE=cache)
                if build:  # an empty kernel cache: the process compiles _pairs.cc
                    env["SPHJAX_KERNEL_CACHE"] = os.path.join(tmp, f"kernels{i}")
                cmd = [sys.executable, "-m", "sphjax.cli", *FIRST_STEP,
                       "--output", os.path.join(tmp, f"{name}{i}.h5")]  # fmt: skip
                out, cpu, wall = _child_cpu(cmd, env)
                rep = json.loads(out.stdout)
                got.append((cpu, wall, rep["compile_time_s"], rep["wall_time_s"], rep["steps"]))
            med = [statistics.median(g[k] for g in got) for k in range(4)]
            rows.append(dict(cache=name, cpu_s=med[0], wall_s=med[1], compile_s=med[2],
                             run_wall_s=med[3], steps=got[0][4],
                             import_cpu_s=statistics.median(imp)))  # fmt: skip
    print("\n## Time to the first step: `sphjax run --periods 0.05` (default case)\n")
    print(first_step_markdown(rows))
    return rows


def first_step_markdown(rows) -> str:
    """The table of :func:`first_step_table`'s rows."""
    lines = [
        "| compilation cache | process CPU [s] | process wall [s] | compile [s] "
        "| run wall [s] | steps | `import sphjax` CPU [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['cache']} | {r['cpu_s']:.1f} | {r['wall_s']:.1f} | {r['compile_s']:.1f} "
            f"| {r['run_wall_s']:.1f} | {r['steps']} | {r['import_cpu_s']:.1f} |"
        )
    return "\n".join(lines)


RENDER = {
    "forces": force_markdown,
    "full_step": full_step_markdown,
    "skins": full_step_markdown,
    "first_step": first_step_markdown,
    "terms": terms_markdown,
    "layouts": layouts_markdown,
    "profile": profile_markdown,
    "targets": targets_markdown,
}


def _with_backend(backend, threads=None):
    """A context in which steps traced take the pair path ``backend`` (sphjax.pairs)."""
    from sphjax import pairs

    @contextlib.contextmanager
    def ctx():
        old = pairs.BACKEND, pairs.THREADS
        pairs.BACKEND = backend
        pairs.THREADS = old[1] if threads is None else threads
        try:
            yield
        finally:
            pairs.BACKEND, pairs.THREADS = old

    return ctx()


def pairs_table(rounds=2, t_window=0.3, quick=False, threads=1):
    """The compiled pair kernel against the XLA path, side by side in one process, in
    ``rounds`` interleaved rounds (medians of per-round ratios): on the 16.5k dam break
    (2k with ``quick``) per kernel, one force evaluation and the full step over
    T ∈ [0, t_window], float32 and float64; and the reverse-mode gradient of a short run
    against its forward run. ``threads``: the kernel's shares of XLA's thread pool."""
    rows = []
    n_target = 2000 if quick else 16500
    for kernel in (Kernel.GAUSSIAN, Kernel.WENDLAND_C2):
        for dtype in ("float32", "float64"):
            with jax.enable_x64(dtype == "float64"):
                scene, params = _column(n_target, kernel, dtype)
                dt = stable_dt(scene, params)
                n_steps = int(np.ceil(t_window / np.sqrt(2 * 9.81 / 0.05715) / float(dt)))
                s0 = initial_state(scene, params)
                nb0 = allocate(scene, s0.x)
                cases = {}
                for backend in ("kernel", "xla"):
                    with _with_backend(backend, threads):
                        f = jax.jit(lambda x, v, d, nb, sc=scene, p=params: rates(
                            sc, p, x, v, d, 0.0, nb)[:2])  # fmt: skip
                        s = prime(scene, params, s0, nb0)
                        sim = jax.jit(lambda s, nb, sc=scene, p=params, k=n_steps, d=dt:
                                      simulate(sc, p, s, nb, n_steps=k, dt=d))  # fmt: skip
                        nb = nb0
                        while bool((r := jax.block_until_ready(sim(s, nb)))[1].overflowed):
                            nb = enlarged(scene, s.x, r[1])
                        cases[backend] = dict(f=f, sim=sim, s=s, nb=nb, force=[], step=[])
                for _ in range(rounds):
                    for backend, c in cases.items():
                        with _with_backend(backend, threads):
                            c["force"].append(_cpu_per_call(c["f"], s0.x, s0.v, s0.delta, nb0))
                            out, _, cpu = _timed(c["sim"], c["s"], c["nb"])
                            c["step"].append(cpu)
                            c["rebuilds"] = int(out[3])
                k, x = cases["kernel"], cases["xla"]
                work = scene.n_particles * n_steps
                rows.append(dict(
                    part="dam break", kernel=kernel.value, dtype=dtype, n=scene.n_particles,
                    width=nb0.width, steps=n_steps, rebuilds=k["rebuilds"], threads=threads,
                    force_kernel_s=statistics.median(k["force"]),
                    force_xla_s=statistics.median(x["force"]),
                    force_speedup=_median_ratio(x["force"], k["force"]),
                    step_kernel_cpu_s=k["step"], step_xla_cpu_s=x["step"],
                    kernel_particle_steps_per_cpu_s=work / statistics.median(k["step"]),
                    xla_particle_steps_per_cpu_s=work / statistics.median(x["step"]),
                    step_speedup=_median_ratio(x["step"], k["step"]),
                ))  # fmt: skip
                print(f"pairs: {rows[-1]}", file=sys.stderr, flush=True)
    rows.append(_gradient_cost(rounds, threads))
    return rows


def _gradient_cost(rounds, threads, n_steps=400):
    """Reverse-mode gradient (checkpointed scan, sphjax's default remat) and forward mode (one
    jvp) of Σv² after ``n_steps`` of the rows-9 glycerine tank wrt μ, against the forward run,
    on each path; and the compiled memory of the reverse pass (XLA's analysis)."""
    scene, params = scenes.sloshing_tank(rows=9)
    s0 = initial_state(scene, params)
    nb = allocate(scene, s0.x)
    dt = 0.9 * float(stable_dt(scene, params))

    def loss(mu):
        p = params.replace(mu=mu)
        out = simulate(scene, p, prime(scene, p, s0, nb), nb, n_steps=n_steps, dt=dt)[0]
        return jnp.sum(out.v**2)

    mu = jnp.asarray(params.mu)
    fns = {}
    for backend in ("kernel", "xla"):
        with _with_backend(backend, threads):
            fwd, grad = jax.jit(loss), jax.jit(jax.grad(loss))
            jvp = jax.jit(lambda m: jax.jvp(loss, (m,), (jnp.ones_like(m),)))
            mem = grad.lower(mu).compile().memory_analysis()
            mib = (mem.temp_size_in_bytes + mem.argument_size_in_bytes
                   + mem.output_size_in_bytes) / 2**20  # fmt: skip
            jax.block_until_ready((fwd(mu), grad(mu), jvp(mu)))
            fns[backend] = dict(fwd=fwd, grad=grad, jvp=jvp, f=[], g=[], j=[], mib=mib)
    for _ in range(rounds):
        for backend, c in fns.items():
            with _with_backend(backend, threads):
                c["f"].append(_timed(c["fwd"], mu)[2])
                c["g"].append(_timed(c["grad"], mu)[2])
                c["j"].append(_timed(c["jvp"], mu)[2])
    k, x = fns["kernel"], fns["xla"]
    row = dict(part="gradient", n=scene.n_particles, steps=n_steps, threads=threads,
               forward_kernel_s=statistics.median(k["f"]), grad_kernel_s=statistics.median(k["g"]),
               forward_xla_s=statistics.median(x["f"]), grad_xla_s=statistics.median(x["g"]),
               jvp_kernel_s=statistics.median(k["j"]), jvp_xla_s=statistics.median(x["j"]),
               grad_over_forward_kernel=_median_ratio(k["g"], k["f"]),
               grad_over_forward_xla=_median_ratio(x["g"], x["f"]),
               jvp_over_forward_kernel=_median_ratio(k["j"], k["f"]),
               jvp_over_forward_xla=_median_ratio(x["j"], x["f"]),
               grad_speedup=_median_ratio(x["g"], k["g"]),
               grad_mib_kernel=k["mib"], grad_mib_xla=x["mib"])  # fmt: skip
    print(f"pairs: {row}", file=sys.stderr, flush=True)
    return row


def pairs_markdown(rows) -> str:
    """The table of :func:`pairs_table`'s rows."""
    lines = [
        "| case | kernel | dtype | N | K | threads | force eval: kernel / XLA [ms] | × "
        "| full step: kernel / XLA [particle-steps per CPU-s] | × |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["part"] != "dam break":
            continue
        lines.append(
            f"| dam break, {r['steps']} steps | {r['kernel']} | {r['dtype']} | {r['n']} "
            f"| {r['width']} | {r['threads']} | {r['force_kernel_s'] * 1e3:.2f} / "
            f"{r['force_xla_s'] * 1e3:.2f} | **{r['force_speedup']:.2f}×** "
            f"| {r['kernel_particle_steps_per_cpu_s']:.3g} / "
            f"{r['xla_particle_steps_per_cpu_s']:.3g} "
            f"| **{r['step_speedup']:.2f}×** |"
        )
    for r in rows:
        if r["part"] == "gradient":
            lines.append(_gradient_markdown(r))
    return "\n".join(lines)


def _gradient_markdown(r) -> str:
    """The gradient row of :func:`pairs_table` as a small table (older JSON: reverse only)."""
    lines = [
        f"\nGradients wrt μ through {r['steps']} steps of the rows-9 tank (N = {r['n']}), "
        "each over its own path's forward run:\n",
        "| path | forward run [s] | reverse (checkpointed) [s] | × forward | one jvp [s] "
        "| × forward | reverse pass, compiled [MiB] |",
        "|---|---|---|---|---|---|---|",
    ]
    for path, key in (("kernel", "kernel"), ("XLA", "xla")):
        jvp = (f"{r['jvp_' + key + '_s']:.2f} | {r['jvp_over_forward_' + key]:.1f}×"
               if "jvp_" + key + "_s" in r else "— | —")  # fmt: skip
        mib = f"{r['grad_mib_' + key]:.0f}" if "grad_mib_" + key in r else "—"
        lines.append(
            f"| {path} | {r['forward_' + key + '_s']:.2f} | {r['grad_' + key + '_s']:.2f} "
            f"| **{r['grad_over_forward_' + key]:.1f}×** | {jvp} | {mib} |"
        )
    lines.append(f"\nThe kernel's gradient is {r['grad_speedup']:.2f}× faster than the XLA "
                 "path's.")  # fmt: skip
    return "\n".join(lines)


RENDER["pairs"] = pairs_markdown


def report(path_json, page):
    """Rewrite the generated regions of ``page`` from the JSON: each region lies between
    ``<!-- bench_engine: NAME -->`` and ``<!-- /bench_engine -->`` lines (see docs_tables)."""
    docs_tables.report(path_json, page, "bench_engine", RENDER)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 2k only")
    ap.add_argument("--skins", action="store_true", help="also the skin/capacity study")
    ap.add_argument("--terms", action="store_true", help="only the cost of each optional term")
    ap.add_argument("--first-step", action="store_true", help="only the time to first step")
    ap.add_argument("--layouts", action="store_true", help="only blocked against whole pairs")
    ap.add_argument("--profile", action="store_true", help="only where the oil step's time goes")
    ap.add_argument(
        "--targets",
        action="store_true",
        help="only the targets: layouts and dtypes side by side, the oil case's hours",
    )
    ap.add_argument(
        "--pairs", action="store_true", help="only the pair kernel against the XLA path"
    )
    ap.add_argument("--threads", type=int, default=1, help="--pairs: the kernel's threads")
    ap.add_argument(
        "--state", default=None, help="--profile/--targets at this oil-run checkpoint's state"
    )
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--report", default=None, help="rewrite the docs' tables from this JSON")
    ap.add_argument("--page", default=os.path.join(docs_tables.DOCS, "benchmarks.md"))
    args = ap.parse_args()
    if args.report:
        report(args.report, args.page)
        return
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    if args.first_step:
        _write_json(args.json, args, first_step=first_step_table())
        return
    if args.terms:
        _write_json(args.json, args, terms=terms_table())
        return
    studies = {  # one study alone: (its table, its heading)
        "profile": (lambda: profile_table(state_path=args.state), "Where the oil tank's step goes"),
        "layouts": (lambda: layouts_table(quick=args.quick), "Full step: blocks against whole"),
        "pairs": (
            lambda: pairs_table(quick=args.quick, threads=args.threads),
            "The pair kernel against the XLA path",
        ),
        "targets": (
            lambda: targets_table(state_path=args.state, quick=args.quick),
            "Targets: full step by layout and dtype, and the oil case's 10 periods",
        ),
    }
    for name, (table, heading) in studies.items():
        if getattr(args, name):
            rows = table()
            print(f"\n## {heading}\n")
            print(RENDER[name](rows))
            _write_json(args.json, args, **{name: rows})
            return
    sizes = (2000,) if args.quick else (2000, 8000, 16500)
    cores = len(os.sched_getaffinity(0))
    forces = force_table(sizes, ("float32", "float64"))
    print(f"\n## One force evaluation ({cores} cores)\n")
    print(force_markdown(forces))
    full = [full_step(sizes[-1], kernel) for kernel in (Kernel.GAUSSIAN, Kernel.WENDLAND_C2)]
    print(
        "\n## Full step, dam break, T ∈ [0, 1] (default skin, rebuild when a particle moved "
        "skin/2)\n"
    )
    print(full_step_markdown(full))
    figures = dict(forces=forces, full_step=full)
    if args.skins:
        figures["skins"] = [
            full_step(n_target, kernel, skin=skin)
            for n_target in sizes[1:] or sizes
            for kernel in (Kernel.GAUSSIAN, Kernel.WENDLAND_C2)
            for skin in (0.3, 0.5, 0.75, 1.0)
        ]
        print("\n## Rebuild policy: skin and list capacity (dam break, T ∈ [0, 1])\n")
        print(full_step_markdown(figures["skins"]))
    _write_json(args.json, args, **figures)


def _write_json(path, args, **figures):
    """The figures with the command, arguments, XLA_FLAGS, jax version and cores they were
    measured with, written whole (nothing when ``path`` is None). A ``--state`` file is
    recorded by its name alone (``OUT/NAME``: where it lies is this machine's business)."""
    if path:
        given = dict(vars(args))
        argv = sys.argv[1:]
        if given.get("state"):
            named = "OUT/" + os.path.basename(given["state"])
            argv = [named if a == given["state"] else a for a in argv]
            given["state"] = named
        docs_tables.write_json(
            path, dict(docs_tables.meta("bench_engine", argv, **given), **figures)
        )


if __name__ == "__main__":
    main()
