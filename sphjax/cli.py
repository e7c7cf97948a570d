"""The ``sphjax`` command. ``sphjax run`` simulates the paper's swaying tank.

The default is small: glycerine, no-slip walls, ω/ω1 = 1.2, H/dx = 12 (the accurate preset),
3 periods (about 4 minutes of one CPU core). Other subcommands register themselves from
``COMMAND_MODULES``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

from . import __version__, cli_calibrate, cli_sweep, compile_cache
from .animate import animate, frames_note
from .case_file import COMMANDS as CASE_COMMANDS
from .case_file import case_of, expand, write_case
from .config import ConfigError, Start
from .damper import structure_summary
from .devices import xla_flags_problem
from .driver import SimulationError
from .fields import displacement_thickness, slips
from .figures import loads_figure, run_figures
from .io import write_result
from .progress import Progress
from .sloshing import (
    CaseOptions,
    add_case_arguments,
    build_case,
    load_summary,
    probe_summary,
    profile_heights,
    run_case,
)
from .theory import (
    LIQUIDS,
    blasius_thickness,
    max_stable_dx,
    min_particles,
    omega1,
    reynolds,
    weber,
)
from .vtk import export_result

# Subcommands living in their own modules: each has register(subparsers), which adds its
# parser and sets ``func`` (args -> exit code).
COMMAND_MODULES = (cli_calibrate, cli_sweep)


def _parser():
    p = argparse.ArgumentParser(prog="sphjax", description="Viscous sloshing with WCSPH in JAX")
    p.add_argument("--version", action="version", version=f"sphjax {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("theory", help="the paper's closed forms: Table I, ω1, stability, Blasius")
    t.add_argument("--depth", type=float, default=0.06, help="still depth H [m]")
    t.add_argument("--length", type=float, default=1.0, help="tank length L [m]")
    t.add_argument("--json", action="store_true", help="print a machine-readable summary")
    t.set_defaults(func=cmd_theory)
    r = sub.add_parser("run", help="simulate the swaying tank of the paper")
    add_case_arguments(r, preset="accurate")
    r.add_argument("--snapshots", type=int, default=6, help="number of state snapshots")
    r.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint file, written after every chunk (default: OUTPUT with "
        "-checkpoint.h5; removed once the result is written)",
    )
    r.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run from its checkpoint (same options)",
    )
    r.add_argument(
        "--vtk",
        action="store_true",
        help="also write the snapshots for ParaView beside OUTPUT: STEM.pvd (the collection, "
        "with the times) and STEM-vtk/STEM-NNNN.vtu (see sphjax export)",
    )
    r.set_defaults(func=cmd_run)
    e = sub.add_parser(
        "export",
        help="write a run result's snapshots for ParaView (.vtu files and a .pvd collection)",
    )
    e.add_argument("result", help="an HDF5 file written by sphjax run")
    e.add_argument(
        "--out",
        default=None,
        help="directory for STEM.pvd and STEM-vtk/ (default: the result's directory)",
    )
    e.set_defaults(func=cmd_export)
    m = sub.add_parser(
        "animate",
        help="animate a run result: particles coloured by a field beside the probe series",
    )
    m.add_argument("result", help="an HDF5 file written by sphjax run")
    m.add_argument("--field", choices=("vorticity", "pressure"), default="vorticity")
    m.add_argument(
        "--out",
        default=None,
        help="FILE.gif (default: the result path without .h5 plus -FIELD.gif) or FILE.mp4 "
        "(needs ffmpeg)",
    )
    m.add_argument("--fps", type=float, default=4.0, help="frames (snapshots) per second")
    m.set_defaults(func=cmd_animate)
    for module in COMMAND_MODULES:
        module.register(sub)
    return p


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """The options of ``sphjax run``: the case's, then the snapshots, the checkpoint file
    (resolved beside the output), ``resume`` and ``vtk``."""

    case: CaseOptions
    snapshots: int
    checkpoint: str
    resume: bool
    vtk: bool

    @classmethod
    def from_args(cls, a) -> RunOptions:
        case = CaseOptions.from_args(a)
        if not a.snapshots >= 1:
            raise ConfigError(f"--snapshots {a.snapshots} must be ≥ 1 (e.g. --snapshots 6)")
        ck = case.checkpoint(a.checkpoint, a.resume, "h5")
        return cls(case, a.snapshots, ck, a.resume, a.vtk)


def probe_lines(probes: dict) -> list[str]:
    """The text summary of :func:`sphjax.sloshing.probe_summary`: per probe the mean ± std
    of the per-period maxima, or the record's largest elevation when it is shorter than
    one period (no per-period statistic)."""
    lines = []
    for k, v in probes.items():
        if v["mean"] is None:
            lines.append(
                f"  probe {k} m: max elevation {v['max'] * 1e3:.2f} mm (shorter than one period)"
            )
        else:
            lines.append(
                f"  probe {k} m: per-period max elevation {v['mean'] * 1e3:.2f} ± "
                f"{v['std'] * 1e3:.2f} mm"
            )
    return lines


def _sway(scene, params, c):
    """(A, ω, M) of a harmonic sway alone (:func:`load_summary`'s equivalent damping)."""
    if not scene.sway or scene.roll or scene.heave or scene.motion_samples or scene.structure:
        return None
    mass = float(params.rho0) * c.length * c.depth
    return float(params.amplitude), float(params.omega), mass


def _run_summary(c, o, scene, params, case, snaps) -> dict:
    """The summary of ``sphjax run`` (printed by --json; its meta in the HDF5)."""
    t, eta, probes = case.t, case.eta, c.probes
    return {
        "sphjax_version": __version__,
        "liquid": c.liquid,
        "wall": c.wall,
        "omega_ratio": c.omega_ratio,
        "start": scene.start.value,
        "omega1": omega1(c.length, c.depth),
        "dx": scene.dx,
        "kernel": scene.kernel.value,
        "c_s": float(params.c_s),
        "particles": scene.n_particles,
        "steps": case.steps,
        "dt": float(case.dt),
        "wall_time_s": case.wall_time,
        "compile_time_s": case.result.compile_time,
        # work repeated by overflow re-runs and blow-up location, and the chunk bound
        "rerun_steps": case.result.rerun_steps,
        "rerun_share": case.result.rerun_share,
        "longest_chunk_steps": case.result.longest_chunk,
        "t_end": float(t[-1]),
        "resumed": bool(o.resume),
        "output": c.output,
        "probes": probe_summary(t, eta, case.period, probes),
        "loads": load_summary(t, case.loads, case.period, _sway(scene, params, c)),
        **_structure_summary(scene, params, t, case),
        "displacement_thickness_mid_tank": [
            None if not np.isfinite(d) else float(d) for d in snaps["displacement_thickness"]
        ],
    }


def _structure_summary(scene, params, t, case) -> dict:
    """The structure's summary under "structure", when the tank rides one; else nothing."""
    if not scene.structure:
        return {}
    return {"structure": structure_summary(scene, params, t, case.loads["structure"], case.period)}


def _write_until(output, scene, params, e: SimulationError, ck: str) -> None:
    """A run that blew up: what it recorded before, written to ``output``; raises the error
    again, naming the file (and the checkpoint, if one was kept)."""
    r = e.case
    meta = {"error": str(e), "steps": r.steps, "sphjax_version": __version__,
            "rerun_steps": r.result.rerun_steps, "rerun_share": r.result.rerun_share,
            "longest_chunk_steps": r.result.longest_chunk}  # fmt: skip
    write_result(output, scene, params, records=r.records(), snapshots=r.snapshots, meta=meta)
    raise SimulationError(
        f"{e}\n  written: {output} (the run up to step {r.steps})"
        + (f"; checkpoint: {ck}" if os.path.exists(ck) else "")
    ) from None


def cmd_run(a) -> int:
    o = RunOptions.from_args(a)
    c = o.case
    case_ = build_case(c)
    scene, params, probes, ck = case_.scene, case_.params, c.probes, o.checkpoint
    progress = Progress("run", enabled=c.progress)

    try:
        case = run_case(
            scene,
            params,
            probes,
            periods=c.periods,
            snapshots=o.snapshots,
            dt_factor=c.dt_factor,
            rezone_interval=case_.rezone_interval,
            progress=progress,
            checkpoint=ck,
            resume=ck if o.resume else None,
            allow_unstable=c.allow_unstable,
            sensors=c.sensors,
            probe_smoothing=c.probe_smoothing,
        )
    except SimulationError as e:
        progress.close()
        if e.case is not None and e.case.steps > 0:
            _write_until(c.output, scene, params, e, ck)
        raise
    progress.close()
    t, eta, snaps = case.t, case.eta, dict(case.snapshots)
    snaps["profile_y"] = profile_heights(scene)
    slip = slips(scene)
    snaps["displacement_thickness"] = np.asarray(
        [displacement_thickness(snaps["profile_y"], u, slip=slip) for u in snaps["profile_u"]]
    )
    summary = _run_summary(c, o, scene, params, case, snaps)
    if scene.start is Start.RAMP:
        summary["ramp_periods"] = scene.ramp_periods
    write_result(
        c.output,
        scene,
        params,
        records=case.records(),
        snapshots=snaps,
        meta={
            **{k: v for k, v in summary.items() if k not in ("probes", "loads")},
            "case": getattr(a, "case_record", None),
        },
    )
    os.remove(ck)
    if not c.no_figures:
        title = f"{c.liquid}, {c.wall}, ω/ω1 = {c.omega_ratio}"
        run_figures(c.output, scene.length, c.depth, t, eta, probes, snaps, title=title)
        loads_figure(c.output, t, case.loads, title=title)
    if o.vtk:
        summary["vtk"] = export_result(c.output)[-1]
    if c.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{case.steps} steps in {case.wall_time:.1f} s → {c.output}")
        if o.vtk:
            print(f"  ParaView: {summary['vtk']}")
        print("\n".join(probe_lines(summary["probes"])))
        if scene.structure:
            print(structure_line(summary["structure"]))
    return 0


def structure_line(s: dict) -> str:
    """The text summary of :func:`sphjax.damper.structure_summary`."""
    d, a = s["displacement"], s["acceleration"]
    if d["mean"] is None:
        return f"  structure: max |X| {d['max'] * 1e3:.2f} mm (shorter than one period)"
    line = (f"  structure: per-period max |X| {d['mean'] * 1e3:.2f} ± {d['std'] * 1e3:.2f} mm, "
            f"|acceleration| {a['mean']:.3g} ± {a['std']:.2g} m/s²")  # fmt: skip
    if "amplification" in s:
        line += f", amplification {s['amplification']:.3g}"
    return line


def cmd_export(a) -> int:
    """The snapshots of a run result as ParaView files; prints the collection's path."""
    written = export_result(a.result, a.out)
    print(f"{len(written) - 1} snapshots → {written[-1]}")
    return 0


def cmd_animate(a) -> int:
    """One frame per snapshot; prints the animation's path."""
    print(animate(a.result, a.field, a.out, fps=a.fps))
    note = frames_note(a.result)
    if note:
        print(f"note: {note}", file=sys.stderr)
    return 0


def cmd_theory(a) -> int:
    """Table I (Re, We), ω1 (eq. 1), the stability limit (eqs. 7-8) and Blasius (eq. 9)."""
    if a.depth <= 0 or a.length <= 0:
        raise ConfigError("--depth and --length must be > 0 [m]")
    w1 = omega1(a.length, a.depth)
    out = {
        "depth": a.depth,
        "length": a.length,
        "omega1": w1,
        "T1": 2 * math.pi / w1,
        "liquids": {},
    }
    for name, liq in LIQUIDS.items():
        re = reynolds(a.depth, liq.nu)
        out["liquids"][name] = {
            "rho": liq.rho,
            "mu": liq.mu,
            "nu": liq.nu,
            "sigma": liq.sigma,
            "Re": re,
            "We": weber(a.depth, liq.rho, liq.sigma),
            "max_stable_dx": max_stable_dx(a.depth, re),
            "min_particles": min_particles(a.length, a.depth, re),
            "blasius_at_H": blasius_thickness(a.depth, a.depth, re),
            "blasius_at_L": blasius_thickness(a.length, a.depth, re),
        }
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"L = {a.length} m, H = {a.depth} m: ω1 = {w1:.4f} rad/s, T1 = {out['T1']:.4f} s")
    print(
        f"{'liquid':<10} {'Re':>9} {'We':>6} {'dx_max [mm]':>12} {'min particles':>14} "
        f"{'δ(H) [mm]':>10} {'δ(L) [mm]':>10}"
    )
    for name, v in out["liquids"].items():
        print(
            f"{name:<10} {v['Re']:>9.0f} {v['We']:>6.0f} {v['max_stable_dx'] * 1e3:>12.3g} "
            f"{v['min_particles']:>14.3g} {v['blasius_at_H'] * 1e3:>10.3g} "
            f"{v['blasius_at_L'] * 1e3:>10.3g}"
        )
    return 0


def main(argv=None) -> int:
    parser = _parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        a = parser.parse_args(expand(parser, argv))  # a case file's options, then argv's
    except ConfigError as e:
        print(f"sphjax: error: {e}", file=sys.stderr)
        return 2
    if a.command in CASE_COMMANDS:  # the case that runs: kept by the result, and saved
        if a.case is not None:  # a positional argument that is not a .toml case file
            print(f"sphjax: error: {a.case}: a case file is named *.toml", file=sys.stderr)
            return 2
        a.case_record = case_of(parser, a.command, a)
        if a.save_case:
            write_case(a.save_case, a.case_record, a.command)
    compile_cache.enable()  # $SPHJAX_COMPILE_CACHE=off disables it
    try:
        problem = xla_flags_problem()  # before JAX starts its backend, which reads them
        if problem:
            raise ConfigError(problem)
        return a.func(a)
    except ConfigError as e:
        print(f"sphjax: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"sphjax: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
