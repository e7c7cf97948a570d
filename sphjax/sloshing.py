"""The paper's swaying-tank case as users run it: command-line options, the step and record
plan, wave probes and snapshots, for one parameter set or a batch (a sweep).

Used by ``sphjax run`` and the other commands that simulate the tank; the Python entry point
is :func:`run_case`.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from .checks import UnstableResolution, below_eq7, check_run
from .config import ConfigError, Params, Scene, Start, Viscosity
from .kernels import Kernel
from .theory import LIQUIDS, liquid

__all__ = ["add_case_arguments", "case_from_args", "run_case", "CaseRun", "probe_summary"]

DEFAULT_PROBES = (0.01, 0.05, 0.5)  # distance from the left wall [m] (paper §VI-B)
PAPER_REZONE_INTERVAL = 0.1  # [s] the paper's rezoning of its oil runs (§IV-B, §VI-C)
AUTO_DELTA_SPH = 0.1  # δ-SPH coefficient added below eq. 7's bound (docs/model-notes.md)


def _auto_option(example: str):
    """An option's type that takes "auto", "off" or a positive number."""

    def parse(text: str):
        if text in ("auto", "off"):
            return text
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{text!r} is not > 0, auto or off ({example})")
        return value

    return parse


def stable_rows(depth: float, length: float, dx_max: float) -> int:
    """The fewest rows H/dx with dx ≤ ``dx_max`` that also divide the length whole (the
    spacing a refusal suggests is one the command accepts)."""
    first = max(1, math.ceil(depth / dx_max - 1e-9))
    for rows in range(first, first + 10_000):
        if abs(length * rows / depth - round(length * rows / depth)) <= 1e-6 * length * rows:
            return rows
    return first  # no whole L/dx nearby: the depth's rows alone


# Named by their measured trade (benchmarks/convergence.py; errors and costs in
# docs/speed-accuracy.md, "Presets"). "balanced" is the default of every command.
PRESETS = {
    "fast": dict(rows=6, kernel="wendland-c2", sound_speed_factor=20.0, dt_factor=1.0),
    "balanced": dict(rows=9, kernel="gaussian", sound_speed_factor=20.0, dt_factor=1.0),
    "accurate": dict(rows=12, kernel="gaussian", sound_speed_factor=20.0, dt_factor=1.0),
}


def add_case_arguments(p, *, omega_ratio: bool = True, output: str = "sphjax-out/run.h5"):
    """The tank-case options shared by the commands (``--omega-ratio`` unless a command
    brings its own frequencies)."""
    p.add_argument("--liquid", choices=sorted(LIQUIDS), default="glycerine")
    p.add_argument("--wall", choices=["free-slip", "no-slip", "no-slip-takeda"], default="no-slip")
    if omega_ratio:
        p.add_argument("--omega-ratio", type=float, default=1.2, help="ω/ω1 (ω1 from the depth)")
    p.add_argument("--depth", type=float, default=0.06, help="still depth H [m]")
    p.add_argument("--length", type=float, default=1.0, help="tank length L [m]")
    p.add_argument("--tank-height", type=float, default=0.3, help="tank height [m]")
    p.add_argument("--amplitude", type=float, default=0.03, help="sway amplitude A [m]")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="balanced",
        help="resolution, kernel and sound speed by their measured speed/accuracy trade "
        "(docs/speed-accuracy.md); explicit --rows/--kernel/--sound-speed-factor/--dt-factor win",
    )
    p.add_argument(
        "--rows",
        type=int,
        default=None,
        help="particle rows in the depth, H/dx (L/dx must be whole; default: the preset's)",
    )
    p.add_argument("--dx", type=float, default=None, help="particle spacing [m] (overrides --rows)")
    p.add_argument("--periods", type=float, default=3.0, help="duration in excitation periods")
    p.add_argument(
        "--start",
        choices=[m.value for m in Start],
        default="tank-rest",
        help="tank-rest: liquid at rest relative to the tank (default); lab-rest: at "
        "rest in the laboratory (uniform -Aω in the tank frame); ramp: amplitude "
        "ramped smoothly from 0 over --ramp-periods",
    )
    p.add_argument(
        "--ramp-periods",
        type=float,
        default=2.0,
        help="with --start ramp: ramp duration in excitation periods",
    )
    p.add_argument("--kernel", choices=[k.value for k in Kernel], default=None)
    p.add_argument(
        "--sound-speed-factor",
        type=float,
        default=None,
        help="numerical sound speed c_s = F √(gH) (default 20: ten times the expected "
        "maximum velocity 2√(gH), the paper's choice); lower is faster and more compressible",
    )
    p.add_argument(
        "--dt-factor",
        type=float,
        default=None,
        help="time step as a fraction (0, 1] of the stable step (acoustic, viscous, force)",
    )
    p.add_argument(
        "--alpha",
        type=float,
        default=None,
        help="use Monaghan artificial viscosity with this α instead of the liquid's μ",
    )
    p.add_argument(
        "--delta-sph",
        type=_auto_option("typically 0.1"),
        default="auto",
        metavar="DELTA|auto|off",
        help="δ-SPH density diffusion with this coefficient; auto (default): "
        f"{AUTO_DELTA_SPH:g} with the rezoning of --rezone-interval auto (below eq. 7's bound: "
        "a thin run-up jet rattles against the wall without it), else off",
    )
    p.add_argument(
        "--shifting",
        type=float,
        default=None,
        metavar="A",
        help="add particle shifting, D = A h |v| Δt (typically 2)",
    )
    p.add_argument(
        "--rezone-interval",
        type=_auto_option("the paper rezones oil every 0.1 s"),
        default="auto",
        metavar="SECONDS|auto|off",
        help="rezone the particles onto the lattice this often, keeping the volume; auto "
        f"(default): every {PAPER_REZONE_INTERVAL:g} s, the paper's method, when the viscosity "
        "is below eq. 7's bound (oil at the paper's dx), else never",
    )
    p.add_argument(
        "--probes",
        type=str,
        default=",".join(map(str, DEFAULT_PROBES)),
        help="probe distances from the left wall [m], comma-separated",
    )
    p.add_argument(
        "--allow-unstable",
        action="store_true",
        help="run even if the resolution cannot be stable for this liquid",
    )
    p.add_argument(
        "--output",
        default=output,
        help=f"HDF5 result file (a directory: DIR/{os.path.basename(output)})",
    )
    p.set_defaults(output_name=os.path.basename(output))
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


def check_output(a) -> None:
    """Resolve ``--output`` before any compute: a directory (existing, or written with a
    trailing slash) gets the command's file name inside it; a path that cannot be written is
    refused."""
    path = a.output
    if path.endswith(os.sep) or os.path.isdir(path):
        path = os.path.join(path, getattr(a, "output_name", "run.h5"))
    if os.path.isdir(path):
        raise ConfigError(f"--output {path} is a directory: give a file path")
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):  # created when the result is written
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError(f"--output {path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--output {path}: {parent} is not writable")
    a.output = path


def parse_probes(text: str) -> tuple[float, ...]:
    try:
        probes = tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ConfigError(f"--probes {text!r}: give distances in m, comma-separated") from None
    if not probes:
        raise ConfigError("--probes: give at least one probe distance [m]")
    return probes


def case_from_args(a, omega_ratio: float | None = None) -> tuple[Scene, Params]:
    """(scene, params) of the tank case the options describe; refuses, before any compute,
    a resolution that cannot be stable for the liquid (:func:`sphjax.checks.check_run`, with
    the spacing to use as ``--rows``) unless ``--allow-unstable``. Resolves
    ``--rezone-interval auto`` to the paper's 0.1 s below eq. 7's bound, else off."""
    from . import scenes

    if getattr(a, "output", None) is not None:
        check_output(a)
    for key, value in PRESETS[getattr(a, "preset", None) or "balanced"].items():
        if getattr(a, key, None) is None:
            setattr(a, key, value)
    omega_ratio = a.omega_ratio if omega_ratio is None else omega_ratio
    liq = liquid(a.liquid)
    if a.dx is None and not a.rows >= 1:
        raise ConfigError(f"--rows {a.rows} must be ≥ 1 (particle rows in the depth)")
    dx = a.dx if a.dx is not None else a.depth / a.rows
    if not (math.isfinite(dx) and dx > 0 and math.isfinite(a.depth) and a.depth > 0):
        raise ConfigError(f"--dx {dx} and --depth {a.depth} must be finite and > 0 [m]")
    rows = a.depth / dx
    if abs(rows - round(rows)) > 1e-6 * rows:
        raise ConfigError(f"--dx {dx} does not divide the depth {a.depth} m into whole rows")
    if a.depth >= a.tank_height:
        raise ConfigError(f"--depth {a.depth} m fills the tank (height {a.tank_height} m)")
    finite = all(math.isfinite(v) for v in (omega_ratio, a.amplitude, a.periods))
    if not finite or omega_ratio <= 0 or a.amplitude < 0 or a.periods <= 0:
        raise ConfigError(
            f"--omega-ratio {omega_ratio}, --periods {a.periods} must be finite and > 0 and "
            f"--amplitude {a.amplitude} finite and ≥ 0 (e.g. --periods 3)"
        )
    if not a.ramp_periods > 0:
        raise ConfigError(f"--ramp-periods {a.ramp_periods} must be > 0")
    if not a.sound_speed_factor > 0:
        raise ConfigError(f"--sound-speed-factor {a.sound_speed_factor} must be > 0")
    if not 0 < a.dt_factor <= 1:
        raise ConfigError(f"--dt-factor {a.dt_factor} must be in (0, 1] (1 = the stable step)")
    scene, params = scenes.sloshing_tank(
        length=a.length,
        depth=a.depth,
        height=a.tank_height,
        dx=dx,
        rho0=liq.rho,
        mu=liq.mu,
        amplitude=a.amplitude,
        omega_ratio=omega_ratio,
        wall_condition=a.wall,
        kernel=Kernel(a.kernel),
        start=Start(a.start),
        ramp_periods=a.ramp_periods,
    )
    params = params.replace(
        c_s=a.sound_speed_factor * math.sqrt(float(-params.gravity[1]) * a.depth)
    )
    if a.shifting is not None:
        if not a.shifting > 0:
            raise ConfigError(f"--shifting {a.shifting} must be > 0 (typically 2)")
        scene = scene.replace(shifting=True)
        params = params.replace(shift=a.shifting)
    if a.alpha is not None:
        if a.alpha < 0:
            raise ConfigError(f"--alpha {a.alpha} must be ≥ 0")
        scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
        params = params.replace(alpha=a.alpha)
    try:  # the library's refusal (eq. 7 with the run's own c_s), in the options' words
        check_run(scene, params, allow_unstable=a.allow_unstable)
    except UnstableResolution as e:
        rows = stable_rows(a.depth, a.length, e.dx_max)
        other = ""
        if scene.kernel is not Kernel.GAUSSIAN:
            other = ", or --kernel gaussian (the paper's, stable down to α = 0.01)"
        raise ConfigError(
            f"{a.liquid} at H = {a.depth} m: {e.reason}. Use --rows {rows} (dx = "
            f"{a.depth / rows:.4g} m) or finer{other}, or --alpha for artificial viscosity, "
            "or --allow-unstable with a stabiliser (--rezone-interval, --delta-sph)"
        ) from None
    below = below_eq7(scene, params)

    def resolved(value, auto):  # "auto" → ``auto`` below eq. 7's bound; "off"/None → None
        if value == "auto":
            return auto if below else None
        return None if value in (None, "off") else value

    a.rezone_interval = resolved(getattr(a, "rezone_interval", None), PAPER_REZONE_INTERVAL)
    a.delta_sph = resolved(getattr(a, "delta_sph", None), AUTO_DELTA_SPH)
    if a.delta_sph is not None:
        scene = scene.replace(density_diffusion=True)
        params = params.replace(diffusion=a.delta_sph)
    return scene, params


@dataclasses.dataclass
class CaseRun:
    """What :func:`run_case` returns (numpy; a batch has a leading member axis).

    t [(B,) T] record times [s]; eta [(B,) T, P] elevation above the still level [m] at
    ``probes`` [P] (distance from the left wall [m]); period [(B,)] excitation period [s];
    snapshots: dict of t [S(, B)], x, v, delta, vort [S, (B,) n, ...]; steps, dt [(B,)],
    wall_time [s]; result: the :class:`sphjax.RunResult`.
    """

    t: np.ndarray
    eta: np.ndarray
    probes: tuple
    period: np.ndarray
    snapshots: dict
    steps: int
    dt: np.ndarray
    wall_time: float
    result: object


def plan(
    scene: Scene,
    params: Params,
    periods: float,
    records_per_period: int = 100,
    dt_factor: float = 1.0,
):
    """(n_steps, dt[(B,)], record_every) for ``periods`` excitation periods of each member:
    all members take the same number of steps, each with its own Δt within ``dt_factor``
    times its stable step, and record ``records_per_period`` times per own period."""
    from .run import choose_dt

    period = 2 * np.pi / np.asarray(jax.device_get(params.omega), dtype=np.float64)
    t_end = periods * period
    n_steps, _ = choose_dt(scene, params, t_end=t_end, dt_factor=dt_factor)
    record_every = max(1, round(n_steps / (periods * records_per_period)))
    n_steps = math.ceil(n_steps / record_every) * record_every
    return n_steps, t_end / n_steps, record_every


def run_case(
    scene: Scene,
    params: Params,
    probes=DEFAULT_PROBES,
    *,
    periods: float = 3.0,
    snapshots: int = 6,
    records_per_period: int = 100,
    dt_factor: float = 1.0,
    rezone_interval: float | None = None,
    progress=None,
    checkpoint=None,
    resume=None,
    allow_unstable: bool = False,
) -> CaseRun:
    """Run the swaying tank for ``periods`` excitation periods (each member of a batch its own
    periods, in the same number of steps) recording the elevation at ``probes`` and
    ``snapshots`` state snapshots with vorticity; Δt is ``dt_factor`` (≤ 1) times the stable
    step (:func:`sphjax.integrate.stable_dt`). ``rezone_interval`` [s]: rezone onto the
    lattice this often (:mod:`sphjax.rezone`). ``checkpoint``/``resume``: as
    :func:`sphjax.run` (a checkpoint after every snapshot). A blow-up raises
    :class:`sphjax.SimulationError` with ``.case``, the :class:`CaseRun` up to it."""
    from .probes import check_probes
    from .rezone import with_rezoning
    from .run import SimulationError, batch_size, chunk_bound, run

    probes = tuple(float(p) for p in probes)
    check_probes(scene, probes)
    if snapshots < 1:
        raise ConfigError(f"snapshots={snapshots} must be ≥ 1")
    n_steps, dt, record_every = plan(scene, params, periods, records_per_period, dt_factor)
    scene = with_rezoning(scene, rezone_interval, dt)
    n_records = n_steps // record_every
    seg = math.ceil(n_records / snapshots) * record_every
    b = batch_size(params)
    observe = _Depths(probes)
    fields_fn = _fields_fn(scene, b is not None)

    def snapshot(s, nb):
        w, u = fields_fn(s, nb)
        return {"t": s.t, "x": s.x, "v": s.v, "delta": s.delta, "vort": w, "profile_u": u}

    kw = dict(
        n_steps=n_steps,
        dt=dt,
        observe=observe,
        record_every=record_every,
        chunk_steps=min(seg, chunk_bound(scene.n_particles, record_every, b)),
        snapshot_every=seg,
        progress=progress,
        checkpoint=checkpoint,
        resume=resume,
        snapshot=snapshot,
        allow_unstable=allow_unstable,
    )
    try:
        return _case(scene, params, probes, run(scene, params, **kw))
    except SimulationError as e:  # keep what was recorded before, as a CaseRun too
        e.case = _case(scene, params, probes, e.result) if e.result is not None else None
        raise


def profile_heights(scene: Scene):
    """Heights above the bottom [m] of the snapshot's velocity profile at mid-tank: 40
    points from dx/4 to half the still depth."""
    depth = float(scene.fluid[0].y1 - scene.fluid[0].y0)
    return np.linspace(0.25 * scene.dx, 0.5 * depth, 40)


@dataclasses.dataclass(frozen=True)
class _Depths:
    """The observable of :func:`run_case`: the column depth at the probes. A value (hashable,
    equal for equal probes), so that the driver's compiled scan, keyed by its observable,
    serves every run of a scene with these probes."""

    probes: tuple[float, ...]

    def __call__(self, scene, params, s):
        from .probes import depth_at

        return {"depth": depth_at(scene, s.x, jnp.asarray(self.probes, s.x.dtype))}


@functools.lru_cache(maxsize=32)
def _fields_fn(scene: Scene, batched: bool):
    """Compiled snapshot fields of a scene (vorticity, mid-tank bottom velocity profile),
    one per scene and batching."""
    from .fields import bottom_profile, vorticity

    heights = profile_heights(scene)

    def fields(s, nb):
        u = bottom_profile(scene, s.x, s.v, 0.5 * scene.length, heights)
        return vorticity(scene, s.x, s.v, nb), u

    return jax.jit(jax.vmap(fields) if batched else fields)


def _case(scene, params, probes, res) -> CaseRun:
    depth = float(scene.fluid[0].y1 - scene.fluid[0].y0)
    records = res.records or {"t": np.zeros((0,)), "depth": np.zeros((0, len(probes)))}
    return CaseRun(
        t=records["t"],
        eta=records["depth"] - depth,
        probes=probes,
        period=2 * np.pi / np.asarray(jax.device_get(params.omega), dtype=np.float64),
        snapshots=res.snapshots,
        steps=res.n_steps,
        dt=res.dt,
        wall_time=res.wall_time,
        result=res,
    )


def probe_summary(t, eta, period: float, probes) -> dict:
    """Per probe (keyed by its distance from the wall in m): the per-period maxima of the
    elevation, their mean and standard deviation (the paper's statistic, §VI-B)."""
    from .probes import period_maxima

    out = {}
    for j, xp in enumerate(probes):
        maxima, mean, std = period_maxima(t, eta[:, j], float(period))
        out[f"{xp:g}"] = {
            "per_period_max": [float(m) for m in maxima],
            "mean": float(mean),
            "std": float(std),
        }
    return out
