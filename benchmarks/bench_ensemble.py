"""Cost of one ensemble gradient over a whole record, by layout, against one forward run.

The calibration's estimate (:class:`sphjax.ensemble.EnsembleObjective`, "perturbation"):
M pairs of runs at θ·e^(±σξ), 2M systems advanced together. They can be vmapped together
(``member_block=None``) or advanced one after another inside the program
(``member_block=1``: each its own rebuilds and single-system gathers), and shared over
devices (``--devices N``: one CPU device per core, set before JAX starts). The runs advance
in chunks (``EnsembleObjective.chunk_steps``; one here, by default); a layout in chunks of
an eighth of the record (``--chunk-steps``) gives the cost of the chunks' boundaries. The
case is the calibration studies' tank: glycerine, no-slip, ω/ω1 = 1.0, H/dx = 3, half a
period by default (``--periods``; over a whole record, 10, one forward run cost 2.5× as
much per step, as the sloshing grows).

    python benchmarks/bench_ensemble.py                      # one device, vmapped and blocks
    python benchmarks/bench_ensemble.py --devices 2          # and over two CPU devices
    python benchmarks/bench_ensemble.py --json docs/ensemble-layouts.json
    python benchmarks/bench_ensemble.py --devices 2 --periods 10 --layout "2 devices, blocks of 1"
    python benchmarks/bench_ensemble.py --report docs/ensemble-layouts.json
    python benchmarks/bench_ensemble.py --devices 2 --joint 2 --json docs/ensemble-joint.json

``--joint R``: one joint estimate over R references (ω/ω1 = 1.0, 1.1, ..., their runs one
batch, :class:`sphjax.joint.JointObjective`) against the R single-reference estimates it
sums, each alone, the same members per reference.

Every layout is timed in turn within each round (the machine's drift cancels), after its
compilation; reported are medians of the wall and CPU seconds of one gradient estimate, the
ratio to the vmapped layout, and the cost against one forward run of one system.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import docs_tables

PAGE = os.path.join(docs_tables.DOCS, "gradient-checks.md")


def _devices_first(argv) -> None:
    """``--devices N``: N CPU devices, asked for before JAX starts."""
    if "--devices" in argv:
        n = int(argv[argv.index("--devices") + 1])
        from sphjax.devices import split_cpu

        split_cpu(n)


def measure(a) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sphjax import scenes
    from sphjax.driver import run
    from sphjax.ensemble import EnsembleObjective, ensemble_mesh
    from sphjax.probes import depth_at
    from sphjax.tank import still_depth

    scene, params = scenes.sloshing_tank(rows=a.rows, omega_ratio=1.0)
    period = 2 * math.pi / float(params.omega)
    px = (0.01, 0.05, 0.5)
    depth = still_depth(scene)

    def observe(sc, p, s):
        return {"depth": depth_at(sc, s.x, jnp.asarray(px, s.x.dtype))}

    def loss(records):
        return jnp.mean((records["depth"] - depth) ** 2) * 1e4

    kw = dict(names=("mu",), t_end=a.periods * period, observe=observe, record_every=50,
              members=a.members)  # fmt: skip
    layouts = {"vmapped": dict(member_block=None), "blocks of 1": dict(member_block=1)}
    if len(jax.devices()) > 1:
        mesh = ensemble_mesh(2 * a.members)
        layouts[f"{mesh.size} devices, blocks of 1"] = dict(member_block=1, mesh=mesh)
        layouts[f"{mesh.size} devices, vmapped"] = dict(member_block=None, mesh=mesh)
    if a.layout:  # one layout only (a whole record's cost, without the slower ones)
        if a.layout not in layouts:
            sys.exit(f"--layout {a.layout!r}: one of {', '.join(map(repr, layouts))}")
        layouts = {a.layout: layouts[a.layout]}
    objs = {k: EnsembleObjective(scene, params, loss, **kw, **v) for k, v in layouts.items()}
    first = next(iter(objs.values()))
    n_steps, dt = first.n_steps, first.dt
    if not a.layout:
        # the cost of the chunks' boundaries (host checks, records fetched): the runs in
        # chunks of an eighth of the record, where the layouts above use chunk_bound's
        k = a.chunk_steps or max(50, n_steps // 8 // 50 * 50)
        objs[f"blocks of 1, chunks of {k} steps"] = EnsembleObjective(
            scene, params, loss, member_block=1, chunk_steps=k, **kw
        )

    def forward():
        r = run(scene, params, n_steps=n_steps, dt=dt, observe=observe, record_every=50,
                chunk_steps=n_steps)  # fmt: skip
        return r.records["depth"]

    fns = {"one forward run": forward}
    fns.update({k: (lambda o=o: o.value_and_grad()) for k, o in objs.items()})
    values = {}
    for k, f in fns.items():  # compile
        out = f()
        if k != "one forward run":
            values[k] = [out[0], out[1]["mu"]]
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(a.rounds):
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(f())
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    med = lambda v: float(np.median(v))  # noqa: E731
    fwd = med(wall["one forward run"])
    rows = []
    for k in objs:
        rows.append(dict(layout=k, wall_s=med(wall[k]), cpu_s=med(cpu[k]),
                         speedup=med(wall[next(iter(objs))]) / med(wall[k]),
                         forward_runs=med(wall[k]) / fwd, loss=values[k][0],
                         grad_mu=values[k][1]))  # fmt: skip
    return dict(particles=scene.n_particles, steps=n_steps, members=a.members,
                runs=2 * a.members, periods=a.periods, forward_wall_s=fwd,
                forward_cpu_s=med(cpu["one forward run"]), rounds=a.rounds, rows=rows)  # fmt: skip


def measure_joint(a) -> dict:
    """One joint estimate (value and gradient) over ``a.joint`` references against their
    single-reference estimates, timed in turn within each round."""
    import jax
    import numpy as np

    from sphjax import scenes
    from sphjax.fit import FitOptions, FitPlan
    from sphjax.joint import JointObjective, JointPlan, JointReference
    from sphjax.reference import Reference

    scene, params = scenes.sloshing_tank(rows=a.rows, omega_ratio=1.0)
    w1 = float(params.omega)  # the tank made at ω/ω1 = 1
    px = np.asarray([0.01, 0.05, 0.5])
    t_end = a.periods * 2 * math.pi / w1
    t = np.linspace(0, t_end, 201)[1:]
    entries = []
    for r in range(a.joint):  # references of a standing wave's shape (the cost needs no more)
        ratio = 1.0 + 0.1 * r
        eta = 1e-3 * np.sin(ratio * w1 * t)[:, None] * np.cos(np.pi * px)[None]
        ref = Reference(f"<series ω/ω1={ratio:g}>", "series", t, eta, px,
                        tuple(f"{x:g}" for x in px))  # fmt: skip
        entries.append(JointReference(ref, omega_ratio=ratio))
    options = FitOptions(names=("mu",), iterations=1, estimator="perturbation",
                         members=a.members)  # fmt: skip
    plan = JointPlan.make(scene, params, entries, options)
    fns = {"joint": JointObjective(plan).evaluate}
    for r, (e, pl) in enumerate(zip(entries, plan.plans, strict=True)):
        own = FitPlan.make(pl.scene, pl.params, e.reference, pl.options, plan.record_every)
        fns[f"reference {r} alone"] = own.objective(*own.loss()).evaluate
    for f in fns.values():  # compile
        f()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(a.rounds):
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(f().value)
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    med = lambda v: float(np.median(v))  # noqa: E731
    singles = [k for k in fns if k != "joint"]
    rows = [dict(what=k, wall_s=med(wall[k]), cpu_s=med(cpu[k])) for k in fns]
    rows.append(dict(what="the references alone, summed", wall_s=sum(med(wall[k]) for k in singles),
                     cpu_s=sum(med(cpu[k]) for k in singles)))  # fmt: skip
    return dict(particles=scene.n_particles, references=a.joint, members=a.members,
                steps=[pl.n_steps for pl in plan.plans], periods=a.periods, rounds=a.rounds,
                devices=len(jax.devices()), rows=rows,
                joint_over_summed=rows[0]["wall_s"] / rows[-1]["wall_s"])  # fmt: skip


def joint_markdown(entry) -> str:
    caption = (
        f"One joint estimate over {entry['references']} references against each alone: "
        f"{entry['particles']} particles, {entry['periods']:g} periods "
        f"({', '.join(map(str, entry['steps']))} steps), {entry['members']} pairs of runs per "
        f"reference, {entry['devices']} CPU device(s); medians of {entry['rounds']} rounds. "
        f"The joint estimate costs **{entry['joint_over_summed']:.2f}×** the summed singles."
    )
    rows = [(r["what"], f"{r['wall_s']:.2f}", f"{r['cpu_s']:.2f}") for r in entry["rows"]]
    return docs_tables.markdown_table(caption, ["estimate", "wall [s]", "CPU [s]"], rows)


def markdown(entry) -> str:
    caption = (
        f"{entry['particles']} particles, {entry['steps']} steps, {entry['members']} pairs "
        f"({entry['runs']} runs) per estimate; one forward run {entry['forward_wall_s']:.2f} s "
        f"wall; medians of {entry['rounds']} rounds."
    )
    columns = ["layout", "wall [s]", "CPU [s]", f"speed against {entry['rows'][0]['layout']}",
               "forward runs per estimate", "⟨L⟩", "d⟨L⟩/dμ"]  # fmt: skip
    rows = [(r["layout"], f"{r['wall_s']:.2f}", f"{r['cpu_s']:.2f}", f"{r['speedup']:.2f}×",
             f"{r['forward_runs']:.1f}", f"{r['loss']:.6g}", f"{r['grad_mu']:.6g}")
            for r in entry["rows"]]  # fmt: skip
    return docs_tables.markdown_table(caption, columns, rows)


# the layouts compared, and one layout's cost over a whole record (--layout)
RENDER = {"ensemble_layouts": markdown, "ensemble_record": markdown,
          "ensemble_joint": joint_markdown}  # fmt: skip


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=3)
    ap.add_argument("--periods", type=float, default=0.5)
    ap.add_argument("--members", type=int, default=4, help="pairs of runs per estimate")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--chunk-steps",
        type=int,
        default=0,
        help="the chunked layout's chunk [steps] (default: an eighth of the run)",
    )
    ap.add_argument("--devices", type=int, default=1, help="CPU devices (set before JAX starts)")
    ap.add_argument("--layout", default="", help="time this layout only, e.g. '2 devices, "
                    "blocks of 1' (calibrate's on two CPU devices)")  # fmt: skip
    ap.add_argument(
        "--joint", type=int, default=0, help="R ≥ 2: a joint estimate over R references"
    )
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    if not a.report:
        _devices_first(argv)
    # the table a run measures
    name = "ensemble_joint" if a.joint else "ensemble_record" if a.layout else "ensemble_layouts"
    render = RENDER if a.report else {name: RENDER[name]}
    docs_tables.report_or_measure("bench_ensemble", a, argv, render,
                                  measure_joint if a.joint else measure)  # fmt: skip


if __name__ == "__main__":
    main()
