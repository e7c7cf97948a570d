"""``sphjax sweep`` (paper Fig. 4: a frequency sweep as one vmapped program, sharded over the
devices) and ``sphjax plot`` (figures redrawn from any result file).

``sphjax sweep`` with no options is the default: glycerine, no-slip walls, H/dx = 6,
ω/ω1 ∈ {0.5, 0.75, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0}, 10 periods each (about 9 minutes on 2
cores; ``--rows 3`` about 2). It takes the options of
``sphjax run`` except ``--omega-ratio``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys

import jax

from . import __version__
from .config import ConfigError
from .devices import cpu_devices, split_cpu
from .figures import (
    loads_figure,
    loads_response_figure,
    response_figure,
    run_figures,
    structure_response_figure,
)
from .io import read_result
from .sloshing import CaseOptions, add_case_arguments, build_case, refuse
from .sweep import (
    DEFAULT_RATIOS,
    DURATIONS,
    MEMBER_STEPS,
    ProgressBar,
    device_mesh,
    is_sweep_file,
    read_sweep,
    run_sweep,
    summary,
    sweep_params,
    write_sweep,
)
from .tank import still_depth
from .theory import omega1

# H/dx of the default: 600 particles, the finest a 1 m tank accepts (H/dx a multiple of 3)
# whose default sweep ends within 10 min on 2 cores (9.1 min measured, docs/sweeps.md).
QUICK_ROWS = 6


def parse_floats(text: str | None, option: str):
    """A comma-separated list of numbers, or None when not given."""
    if text is None:
        return None
    try:
        vals = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"{option} {text!r}: give numbers, comma-separated") from None
    if not vals:
        raise ConfigError(f"{option}: give at least one value")
    return vals


def _add_member_lists(p) -> None:
    """The members' lists: the frequencies, and per member the amplitudes, viscosities and
    motion (one value for all, or one per ω/ω1)."""
    p.add_argument(
        "--omega-ratios",
        default=",".join(f"{r:g}" for r in DEFAULT_RATIOS),
        help="ω/ω1 of the members, comma-separated (default: %(default)s)",
    )
    p.add_argument(
        "--amplitudes",
        default=None,
        help="sway amplitude A [m] per member (one value for all, or one per ω/ω1); "
        "default --amplitude",
    )
    p.add_argument(
        "--mus",
        default=None,
        help="dynamic viscosity μ [Pa s] per member (one, or one per ω/ω1); default the "
        "liquid's. Each is checked against the stability limit (eqs. 7-8)",
    )
    p.add_argument(
        "--alphas",
        default=None,
        help="Monaghan α per member (one, or one per ω/ω1): artificial viscosity instead of μ",
    )
    p.add_argument(
        "--roll-degs",
        default=None,
        help="roll amplitude [degrees] per member (one, or one per ω/ω1; a repeated ω/ω1 "
        "sweeps the roll alone), about --pivot",
    )
    p.add_argument("--heave-amplitudes", default=None, help="heave amplitude [m] per member")
    p.add_argument(
        "--pivot-heights",
        default=None,
        help="the roll pivot's height above the floor [m] per member (x from --pivot)",
    )
    p.add_argument(
        "--mass-ratios",
        default=None,
        help="a tank on a structure: the liquid-to-structure mass ratio per member (0: the "
        "bare structure, without its damper; a repeated ω/ω1 sweeps μ alone)",
    )
    p.add_argument(
        "--tunings",
        default=None,
        help="a tank on a structure: the tuning ratio ω1/ω_s per member (a repeated ω/ω1 "
        "sweeps the tuning alone)",
    )


def _add_duration_arguments(p) -> None:
    """How long the members run, in steps and periods, and which periods the statistics take."""
    p.add_argument(
        "--duration",
        choices=DURATIONS,
        default="own",
        help="own: each member runs --periods of its own period (default); common: all run "
        "--periods periods of the slowest member and each member's statistic uses its last "
        "--periods own periods",
    )
    p.add_argument(
        "--member-steps",
        choices=MEMBER_STEPS,
        default="own",
        help="own: each member takes its own step count at its own stable Δt, a member done "
        "early costing nothing more on a CPU (default); common: all take the longest "
        "member's count, each with its Δt shrunk to fit its duration",
    )
    p.add_argument(
        "--steady-periods",
        type=int,
        default=None,
        help="the statistics over the last N whole periods (default: all --periods), leaving "
        "the start-up transient out",
    )


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="a frequency sweep (paper Fig. 4) as one vmapped program over all devices",
        description="Run the swaying tank for a batch of excitation frequencies (and "
        "optionally amplitudes, μ or α per member) in one compiled, vmapped program, sharded "
        "over all visible devices; write one HDF5 file and the Fig. 4 response curves.",
    )
    # The default is H/dx = QUICK_ROWS unless --preset, --rows or --dx say otherwise.
    add_case_arguments(p, omega_ratio=False, output="sphjax-out/sweep.h5", preset=None)
    p.set_defaults(periods=10.0)
    _add_member_lists(p)
    _add_duration_arguments(p)
    p.add_argument(
        "--records-per-period",
        type=int,
        default=100,
        help="probe records per period of the fastest member",
    )
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="shard the members over the first N devices (default: all visible devices; a "
        "CPU host is split into one device per core, at most one per member, unless "
        "XLA_FLAGS sets --xla_force_host_platform_device_count)",
    )
    p.add_argument(
        "--member-block",
        default="auto",
        help="members vmapped together on a device, the blocks one after another in the same "
        "program: a number, 'all' (the whole batch vmapped) or 'auto' (the default: 1 on a "
        "CPU, where vmap is slower than the members one after another; 'all' elsewhere)",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="several processes (hosts): call jax.distributed.initialize() first, so that the "
        "mesh spans every process's devices; each process gathers every chunk's outputs and "
        "process 0 writes the results. Give --coordinator, --num-processes and --process-id "
        "(or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID), or leave them to "
        "JAX's cluster detection (SLURM, Open MPI, ...)",
    )
    p.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (--distributed)")
    p.add_argument("--num-processes", type=int, default=None, help="(--distributed)")
    p.add_argument("--process-id", type=int, default=None, help="(--distributed)")
    p.set_defaults(func=cmd_sweep)

    q = sub.add_parser(
        "plot",
        help="redraw the figures of a result file (sphjax run or sphjax sweep output)",
    )
    q.add_argument("result", help="an HDF5 file written by sphjax run or sphjax sweep")
    q.add_argument(
        "--output",
        default=None,
        help="figure path prefix (default: the result path without .h5); writes "
        "PREFIX-response.png for a sweep, PREFIX-probes.png and PREFIX-vorticity.png for a run",
    )
    q.set_defaults(func=cmd_plot)


def _member_block(text: str):
    if text in ("auto", "all"):
        return None if text == "all" else "auto"
    try:
        m = int(text)
    except ValueError:
        m = 0
    if m < 1:
        raise ConfigError(f"--member-block {text} must be ≥ 1, 'all' or 'auto'")
    return m


@dataclasses.dataclass(frozen=True)
class SweepOptions:
    """The options of ``sphjax sweep``: the case's (``case.omega_ratio`` the first member's,
    H/dx = QUICK_ROWS unless --preset, --rows or --dx say otherwise), then the members' lists (None:
    not given), the duration, the records and the devices."""

    case: CaseOptions
    omega_ratios: tuple[float, ...]
    amplitudes: tuple[float, ...] | None
    mus: tuple[float, ...] | None
    alphas: tuple[float, ...] | None
    motion: dict  # rolls [rad], heaves [m], pivot_heights [m], mass_ratios, tunings: or None
    duration: str
    member_steps: str
    records_per_period: int
    devices: int | None
    member_block: int | str | None
    distributed: bool
    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    steady_periods: int | None = None

    @classmethod
    def from_args(cls, a) -> SweepOptions:
        def floats(text, option):
            vals = parse_floats(text, option)
            return None if vals is None else tuple(vals)

        ratios = floats(a.omega_ratios, "--omega-ratios")
        for r in ratios:
            if not (math.isfinite(r) and r > 0):
                raise ConfigError(f"--omega-ratios: {r} must be finite and > 0")
        amps, mus = floats(a.amplitudes, "--amplitudes"), floats(a.mus, "--mus")
        alphas = floats(a.alphas, "--alphas")
        if mus is not None and (alphas is not None or a.alpha is not None):
            raise ConfigError("--mus sets the physical viscosity: do not combine it with α")
        if a.devices is not None and a.devices < 1:
            raise ConfigError(f"--devices {a.devices} must be ≥ 1 (e.g. --devices 1)")
        if a.records_per_period < 4:
            raise ConfigError(
                f"--records-per-period {a.records_per_period} must be ≥ 4 (e.g. "
                "--records-per-period 100)"
            )
        if not (a.periods >= 1 and math.isfinite(a.periods)):
            raise ConfigError(
                f"--periods {a.periods} must be ≥ 1 and finite (the statistic is per period; "
                "e.g. --periods 10)"
            )
        motion = {"rolls": floats(a.roll_degs, "--roll-degs"),
                  "heaves": floats(a.heave_amplitudes, "--heave-amplitudes"),
                  "pivot_heights": floats(a.pivot_heights, "--pivot-heights"),
                  "mass_ratios": floats(a.mass_ratios, "--mass-ratios"),
                  "tunings": floats(a.tunings, "--tunings")}  # fmt: skip
        given = {"omega_ratio": ratios[0]}
        if motion["rolls"] is not None:  # the case rolls: as its first member
            given["roll_deg"] = motion["rolls"][0]
            motion["rolls"] = tuple(math.radians(v) for v in motion["rolls"])
        if motion["heaves"] is not None:
            given["heave_amplitude"] = motion["heaves"][0]
        on_structure = motion["mass_ratios"] is not None or motion["tunings"] is not None
        if on_structure and a.mass_ratio is None:  # the case is on a structure
            given["mass_ratio"] = max(motion["mass_ratios"] or [0.0]) or 0.01
        if a.preset is None and a.rows is None and a.dx is None:
            given["rows"] = QUICK_ROWS
        if alphas is not None and a.alpha is None:
            given["alpha"] = alphas[0]  # artificial viscosity; each member's α is set later
        return cls(
            CaseOptions.from_args(a, **given), ratios, amps, mus, alphas, motion, a.duration,
            a.member_steps, a.records_per_period, a.devices, _member_block(a.member_block),
            a.distributed, a.coordinator, a.num_processes, a.process_id, a.steady_periods,
        )  # fmt: skip


def _start_devices(o: SweepOptions) -> None:
    """Before the devices are listed: on one host, a CPU device per core
    (:func:`sphjax.devices.cpu_devices`); with ``--distributed``, the multi-process start."""
    given = [o.coordinator, o.num_processes, o.process_id]
    if not o.distributed:
        if any(v is not None for v in given):
            raise ConfigError("--coordinator, --num-processes and --process-id need --distributed")
        split_cpu(cpu_devices(len(o.omega_ratios), o.devices))
        return
    env = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
    for i, name in enumerate(env):
        if given[i] is None and os.environ.get(name):
            given[i] = os.environ[name] if i == 0 else int(os.environ[name])
    coordinator, n, pid = given
    if n is not None and (n < 1 or pid is None or not 0 <= pid < n):
        raise ConfigError(f"--process-id {pid} must be in 0..{n - 1} (--num-processes {n})")
    # CPU processes exchange the gathered outputs over gloo (XLA's CPU collectives).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=n, process_id=pid)


def cmd_sweep(a) -> int:
    o = SweepOptions.from_args(a)
    c = o.case
    _start_devices(o)
    # μ is the members' own: the case is built without the refusal, which the batch gets
    tc = build_case(dataclasses.replace(c, allow_unstable=True) if o.mus else c)
    scene, params = tc.scene, tc.params
    batch = sweep_params(
        scene, params, o.omega_ratios, amplitudes=o.amplitudes, mus=o.mus, alphas=o.alphas,
        **o.motion,
    )  # fmt: skip
    refuse(scene, batch, c)
    devices = jax.devices()
    if o.devices is not None:
        if o.devices > len(devices):
            raise ConfigError(f"--devices {o.devices}: only {len(devices)} visible")
        devices = devices[: o.devices]
    mesh = device_mesh(devices) if len(devices) > 1 else None
    lead = jax.process_index() == 0  # several processes: process 0 reports and writes
    bar = ProgressBar(len(o.omega_ratios), enabled=c.progress if lead else False)
    sw = run_sweep(
        scene,
        batch,
        c.probes,
        periods=c.periods,
        duration=o.duration,
        member_steps=o.member_steps,
        records_per_period=o.records_per_period,
        dt_factor=c.dt_factor,
        mesh=mesh,
        member_block=o.member_block,
        progress=bar,
        allow_unstable=c.allow_unstable,
        rezone_interval=tc.rezone_interval,
        steady_periods=o.steady_periods,
        probe_smoothing=c.probe_smoothing,
    )
    meta = {
        "case": getattr(a, "case_record", None),
        "sphjax_version": __version__,
        "liquid": c.liquid,
        "wall": c.wall,
        "start": scene.start.value,
        "omega1": omega1(c.length, c.depth),
        "dx": scene.dx,
        "particles": scene.n_particles,
        "viscosity": scene.viscosity.value,
        "rezone_interval": tc.rezone_interval,
        "devices": [str(d) for d in devices],
        "output": c.output,
    }
    if not lead:
        return 0
    _warn_blown(sw)
    write_sweep(c.output, scene, sw, meta=meta)
    figures = {} if c.no_figures else sweep_figures(c.output, os.path.splitext(c.output)[0])
    out = {**meta, **summary(sw), **figures}
    if c.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"{len(o.omega_ratios)} members × {sw.steps} steps on {sw.n_devices} device(s) in "
        f"{sw.wall_time:.1f} s ({sw.run_time:.1f} s without compile; {sw.n_rebuilds} list "
        f"rebuilds, {sw.n_retries} chunk re-runs after overflow) → {c.output}"
    )
    head = "  ω/ω1   " + "".join(f"{xp * 100:>5g} cm [mm]   " for xp in sw.probes)
    print(head + "|F_x| [N/m]  E_d [J/m]")
    for i, r in enumerate(sw.omega_ratio):
        cells = "".join(
            f"{sw.mean[i, j] * 1e3:7.2f} ± {sw.std[i, j] * 1e3:5.2f}  "
            for j in range(len(sw.probes))
        )
        loads = f"{sw.loads['force_x'][i]:10.3g}  {sw.loads['tank_work'][i]:9.3g}"
        print(f"  {r:5.3g}  {cells}{loads}")
    if figures:
        print(f"  figures: {', '.join(figures.values())}")
    return 0


def _warn_blown(sw) -> None:
    """A line on stderr per member held after a blow-up (the others ran to their end)."""
    for i, message in sorted(sw.blown.items()):
        print(f"sphjax: warning: ω/ω1 = {sw.omega_ratio[i]:.3g} {message}; its statistics are "
              "NaN, the other members are complete (a smaller --dx, --delta-sph 0.1 or a "
              "smaller --dt-factor may carry it through)", file=sys.stderr)  # fmt: skip


def sweep_figures(path, base) -> dict:
    """The figures of the sweep file ``path``, beside ``base``: the Fig. 4 response curves
    (``figure``), the loads' (``loads_figure``) and, on a structure, its response
    (``structure_figure``); those the file has data for."""
    data = read_sweep(path)
    response_figure(data, base + "-response.png")
    out = {
        "figure": base + "-response.png",
        "loads_figure": loads_response_figure(data, base + "-loads.png"),
        "structure_figure": structure_response_figure(data, base + "-structure.png"),
    }
    return {k: v for k, v in out.items() if v}


def cmd_plot(a) -> int:
    if not os.path.exists(a.result):
        raise ConfigError(f"{a.result}: no such file")
    base = a.output or os.path.splitext(a.result)[0]
    try:
        sweep = is_sweep_file(a.result)
    except OSError as e:
        raise ConfigError(f"{a.result}: not an HDF5 file ({e})") from None
    try:
        if sweep:
            written = list(sweep_figures(a.result, base).values())
        else:
            written = _plot_run(a.result, base)
    except ValueError as e:  # another format version, or not a sphjax file
        raise ConfigError(str(e)) from None
    for w in written:
        print(w)
    return 0


def _plot_run(path, base):
    res = read_result(path)
    rec, snaps, meta, scene = res["records"], res["snapshots"], res["meta"], res["scene"]
    if not rec or "elevation" not in rec or not snaps:
        raise ValueError(f"{path}: no probe records or snapshots to plot (a checkpoint?)")
    liquid = meta.get("liquid", "?")
    wall = meta.get("wall", scene.get("wall_condition", "?"))
    probes = tuple(float(x) for x in rec["probe_x"])
    title = f"{liquid}, {wall}, ω/ω1 = {meta.get('omega_ratio', '?')}"
    written = run_figures(base + ".h5", scene["length"], still_depth(scene), rec["t"],
                          rec["elevation"], probes, snaps, title=title)  # fmt: skip
    if "force" in rec:  # results written before the loads were recorded have none
        written.append(loads_figure(base + ".h5", rec["t"], rec, title=title))
    return written
