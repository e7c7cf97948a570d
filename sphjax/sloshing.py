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
import numpy as np

from . import scenes
from .case_file import add_case_file_arguments
from .checks import RefusedValue, UnstableResolution, below_eq7, check_run
from .config import ConfigError, Params, Scene, Start, Viscosity
from .damper import add_structure_arguments, ground_motion, structure_options
from .driver import SimulationError, batch_size, chunk_bound, run
from .energy import TERMS as ENERGY_TERMS
from .energy import budget_closure
from .fields import bottom_profile, vorticity
from .kernels import Kernel
from .loads import check_sensors
from .probes import check_probes
from .rezone import with_rezoning
from .series import harmonic_series, parse_harmonics, read_motion_csv
from .tank import TankLoads, excitation_period, period_stats, plan_case, still_depth
from .theory import LIQUIDS, liquid, omega1

__all__ = [
    "add_case_arguments",
    "CaseOptions",
    "TankCase",
    "build_case",
    "case_from_args",
    "run_case",
    "CaseRun",
    "probe_summary",
]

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
# docs/speed-accuracy.md, "Presets"). "accurate" is the default of ``sphjax run`` (3 periods
# in about 4 minutes of one core), "balanced" of ``sphjax calibrate``; ``sphjax sweep`` has a
# quicker default of its own.
PRESETS = {
    "fast": dict(rows=6, kernel="wendland-c2", sound_speed_factor=20.0, dt_factor=1.0),
    "balanced": dict(rows=9, kernel="gaussian", sound_speed_factor=20.0, dt_factor=1.0),
    "accurate": dict(rows=12, kernel="gaussian", sound_speed_factor=20.0, dt_factor=1.0),
}


def add_motion_arguments(p):
    """The tank's motion (sphjax.motion): sway, heave and roll at the excitation ω."""
    p.add_argument(
        "--amplitude", type=float, default=None,
        help="sway amplitude A [m] (default 0.03; 0: no sway, with --roll-deg or "
        "--heave-amplitude; on a structure the ground's, default 0)",
    )  # fmt: skip
    p.add_argument(
        "--motion-file", default=None, metavar="CSV",
        help="the tank's motion as a time series instead of the harmonic sway: columns t [s] "
        "and any of x, y [m], roll_deg (or the accelerations ax, ay [m/s²], roll_acc_deg); "
        "rolled about --pivot",
    )  # fmt: skip
    p.add_argument(
        "--harmonics", default=None, metavar="DOF:A@RATIO[@PHASE],...",
        help="the motion as a sum of harmonics instead of the single sway: terms DOF:A@RATIO "
        "or DOF:A@RATIO@PHASE_DEG, DOF x or y [m] or roll_deg [°], RATIO = ω/ω1 (e.g. "
        "x:0.01@1.0,x:0.003@2.1@90); rolled about --pivot",
    )  # fmt: skip
    p.add_argument("--heave-amplitude", type=float, default=0.0, help="heave amplitude [m]")
    p.add_argument(
        "--roll-deg", type=float, default=0.0,
        help="roll amplitude [degrees], counter-clockwise positive, about --pivot",
    )  # fmt: skip
    p.add_argument(
        "--pivot", type=str, default=None, metavar="X,Y",
        help="the roll's pivot [m] from the floor's left end (default: the tank's centre; a "
        "ship's tank: a point below the floor, y < 0)",
    )  # fmt: skip
    p.add_argument(
        "--phase-deg", type=str, default="0,0,0", metavar="SWAY,HEAVE,ROLL",
        help="phases [degrees] of sway, heave and roll, each q = Q sin(ωt + φ)",
    )  # fmt: skip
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


def parse_numbers(text: str | None, option: str, n: int, example: str):
    """``n`` comma-separated finite numbers of ``option``, or None for None."""
    if text is None:
        return None
    try:
        vals = tuple(float(s) for s in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{option} {text!r}: give {n} numbers, comma-separated (e.g. "
                          f"{option} {example})")  # fmt: skip
    return vals


def _add_model_arguments(p):
    """The model's options: kernel, sound speed, time step, viscosity and stabilisers."""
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


def _add_output_arguments(p, output: str):
    """What a run records and writes: probes, sensors, the output file and the display."""
    p.add_argument(
        "--probes",
        type=str,
        default=",".join(map(str, DEFAULT_PROBES)),
        help="probe distances from the left wall [m], comma-separated",
    )
    p.add_argument(
        "--probe-smoothing",
        type=float,
        default=None,
        metavar="L",
        help="the probes' smoothing length [m] (default: h; longer: less particle noise, a "
        "wave smoothed over about 2L)",
    )
    p.add_argument(
        "--sensors",
        nargs="*",
        default=(),
        metavar="X,Y",
        help="wall pressure sensors [m] in the tank's frame, e.g. 0,0.01 (left wall, 1 cm up) "
        "0.5,0 (mid floor); recorded with the loads",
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
    p.add_argument(
        "--json",
        action="store_true",
        help="print a machine-readable summary on stdout (the progress stays on stderr)",
    )
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress display (it is drawn on stderr, on a terminal only)",
    )


def add_case_arguments(
    p,
    *,
    omega_ratio: bool = True,
    output: str = "sphjax-out/run.h5",
    preset: str | None = "balanced",
):
    """The tank-case options shared by the commands (``--omega-ratio`` unless a command
    brings its own frequencies; ``preset``: the command's default resolution, None for a
    command that picks its own)."""
    p.add_argument("--liquid", choices=sorted(LIQUIDS), default="glycerine")
    p.add_argument("--wall", choices=["free-slip", "no-slip", "no-slip-takeda"], default="no-slip")
    if omega_ratio:
        p.add_argument("--omega-ratio", type=float, default=1.2, help="ω/ω1 (ω1 from the depth)")
    p.add_argument("--depth", type=float, default=0.06, help="still depth H [m]")
    p.add_argument("--length", type=float, default=1.0, help="tank length L [m]")
    p.add_argument("--tank-height", type=float, default=0.3, help="tank height [m]")
    add_case_file_arguments(p)
    add_motion_arguments(p)
    add_structure_arguments(p)
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=preset,
        help="resolution, kernel and sound speed by their measured speed/accuracy trade "
        "(docs/speed-accuracy.md" + (f"; default: {preset}" if preset else "") + "); explicit "
        "--rows/--kernel/--sound-speed-factor/--dt-factor win",
    )
    p.add_argument(
        "--rows",
        type=int,
        default=None,
        help="particle rows in the depth, H/dx (L/dx must be whole; default: the preset's)",
    )
    p.add_argument("--dx", type=float, default=None, help="particle spacing [m] (overrides --rows)")
    _add_model_arguments(p)
    _add_output_arguments(p, output)


def resolve_output(path: str, name: str = "run.h5") -> str:
    """``--output`` resolved before any compute: a directory (existing, or written with a
    trailing slash) gets the command's file ``name`` inside it; a path that cannot be written
    is refused."""
    if path.endswith(os.sep) or os.path.isdir(path):
        path = os.path.join(path, name)
    if os.path.isdir(path):
        raise ConfigError(f"--output {path} is a directory: give a file path")
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):  # created when the result is written
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError(f"--output {path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--output {path}: {parent} is not writable")
    return path


def parse_probes(text: str) -> tuple[float, ...]:
    try:
        probes = tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ConfigError(f"--probes {text!r}: give distances in m, comma-separated") from None
    if not probes:
        raise ConfigError("--probes: give at least one probe distance [m]")
    return probes


@dataclasses.dataclass(frozen=True)
class CaseOptions:
    """The tank-case options of a command, read once from the command line
    (:meth:`from_args`): the preset filled in where an option was not given, ``output``
    resolved, ``probes`` parsed. ``periods`` and ``probes`` are None where the command takes
    them from elsewhere (``sphjax calibrate``: from its reference); ``omega`` [rad/s] and
    ``mu`` [Pa s] override ω/ω1 and the liquid's μ where a command has them."""

    liquid: str = "glycerine"
    wall: str = "no-slip"
    omega_ratio: float = 1.2
    depth: float = 0.06
    length: float = 1.0
    tank_height: float = 0.3
    amplitude: float | None = None  # None: 0.03 m, or 0 on a structure
    heave_amplitude: float = 0.0
    roll_deg: float = 0.0
    pivot: str | None = None
    phase_deg: str = "0,0,0"
    motion_file: str | None = None
    harmonics: str | None = None  # a sum of harmonic terms (sphjax.series.parse_harmonics)
    mass_ratio: float | None = None  # a structure under the tank (sphjax.damper)
    structure_frequency: float | None = None
    tuning: float | None = None
    structure_damping: float = 0.01
    structure_force: float = 0.0
    ground_motion: str | None = None
    rows: int | None = None
    dx: float | None = None
    periods: float | None = 3.0
    start: str = Start.TANK_REST.value
    ramp_periods: float = 2.0
    kernel: str = "gaussian"
    sound_speed_factor: float = 20.0
    dt_factor: float = 1.0
    alpha: float | None = None
    delta_sph: float | str | None = "auto"
    shifting: float | None = None
    rezone_interval: float | str | None = "auto"
    probes: tuple[float, ...] | None = DEFAULT_PROBES
    sensors: tuple = ()
    probe_smoothing: float | None = None
    allow_unstable: bool = False
    output: str | None = None
    no_figures: bool = False
    json: bool = False
    quiet: bool = False
    omega: float | None = None
    mu: float | None = None

    @classmethod
    def from_args(cls, a, **given) -> CaseOptions:
        """The options of the namespace ``a`` (``given``: values that replace its own before
        the preset fills in the rest); ``a`` is left as it is."""
        names = [f.name for f in dataclasses.fields(cls)]
        raw = {k: getattr(a, k) for k in names if hasattr(a, k)}
        raw.update(given)
        preset = PRESETS[getattr(a, "preset", None) or "balanced"]
        for key, value in preset.items():
            if raw.get(key) is None:
                raw[key] = value
        if isinstance(raw.get("probes"), str):
            raw["probes"] = parse_probes(raw["probes"])
        raw["sensors"] = tuple(
            s if isinstance(s, tuple) else parse_numbers(s, "--sensors", 2, "0,0.01")
            for s in raw.get("sensors") or ()
        )
        if raw.get("output") is not None:
            raw["output"] = resolve_output(raw["output"], getattr(a, "output_name", "run.h5"))
        return cls(**raw)

    @property
    def progress(self) -> bool | None:
        """The progress display's ``enabled``: off with ``--quiet``, else on a terminal;
        ``--json`` leaves it on, on stderr, its summary going to stdout."""
        return False if self.quiet else None

    def checkpoint(self, given: str | None, resume: bool, ext: str, what="checkpoint") -> str:
        """The command's ``what``: ``given`` (--checkpoint), else OUTPUT with
        -checkpoint.``ext``; refused under --resume when it does not exist."""
        ck = given or os.path.splitext(self.output)[0] + "-checkpoint." + ext
        if resume and not os.path.exists(ck):
            raise ConfigError(f"--resume: no {what} {ck} (give --checkpoint PATH)")
        return ck


@dataclasses.dataclass(frozen=True)
class TankCase:
    """The case the options describe: ``scene`` and ``params``, and the stabilisers the
    options' "auto" resolved to: ``rezone_interval`` [s] and ``delta_sph`` (None: off)."""

    options: CaseOptions
    scene: Scene
    params: Params
    rezone_interval: float | None
    delta_sph: float | None


def _must(ok: bool, option: str, value, need: str, example) -> None:
    """Refuse ``option value`` unless ``ok``, naming what it must be and a value to use."""
    if not ok:
        raise ConfigError(f"{option} {value} must be {need} (e.g. {option} {example})")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _checked_spacing(o: CaseOptions) -> float:
    """dx [m] of the options, refused unless it divides the depth whole and the depth leaves
    room in the tank."""
    if o.dx is None:
        rows = PRESETS["balanced"]["rows"]
        _must(o.rows >= 1, "--rows", o.rows, "≥ 1 (particle rows in the depth)", rows)
        dx = o.depth / o.rows
    else:
        dx = o.dx
    if not (_finite(dx) and dx > 0 and _finite(o.depth) and o.depth > 0):
        raise ConfigError(
            f"--dx {dx} and --depth {o.depth} must be finite and > 0 [m] (e.g. --depth 0.06 "
            f"--rows {PRESETS['balanced']['rows']})"
        )
    _must(_finite(o.length) and o.length > 0, "--length", o.length, "finite and > 0 [m]", 1.0)
    rows = o.depth / dx
    if abs(rows - round(rows)) > 1e-6 * rows:
        raise ConfigError(
            f"--dx {dx} does not divide the depth {o.depth} m into whole rows "
            f"(e.g. --rows {max(1, round(rows))})"
        )
    if not o.depth < o.tank_height:
        raise ConfigError(
            f"--depth {o.depth} m fills the tank (--tank-height {o.tank_height} m): give "
            f"--tank-height ≥ {2 * o.depth:g}"
        )
    return dx


def _check_motion_options(o: CaseOptions, amplitude: float) -> None:
    """The excitation's options: frequency, amplitudes and the roll angle."""
    _must(
        _finite(o.omega_ratio) and o.omega_ratio > 0, "--omega-ratio", o.omega_ratio,
        "finite and > 0", 1.2,
    )  # fmt: skip
    _must(_finite(amplitude) and amplitude >= 0, "--amplitude", amplitude, "≥ 0 [m]", 0.03)
    _must(_finite(o.heave_amplitude) and o.heave_amplitude >= 0, "--heave-amplitude",
          o.heave_amplitude, "≥ 0 [m]", 0.005)  # fmt: skip
    _must(_finite(o.roll_deg) and 0 <= o.roll_deg < 90, "--roll-deg", o.roll_deg,
          "in [0, 90) degrees", 4)  # fmt: skip


def _with_motion_file(scene: Scene, params: Params, o: CaseOptions):
    """The case driven by ``--motion-file`` (:func:`sphjax.series.read_motion_csv`) or
    ``--harmonics`` (:func:`sphjax.series.harmonic_series`) instead of the harmonic motion:
    the DOFs the series gives, its spline coefficients."""
    given = "--motion-file" if o.harmonics is None else "--harmonics"
    if o.roll_deg or o.heave_amplitude:
        raise ConfigError(
            f"{given} replaces the harmonic motion: leave out --roll-deg and "
            "--heave-amplitude (give the roll and heave as its terms)"
        )
    if o.harmonics is not None and o.motion_file is not None:
        raise ConfigError("give --harmonics or --motion-file, not both")
    if o.harmonics is None:
        series = read_motion_csv(o.motion_file)
    else:
        w1 = omega1(o.length, o.depth)
        t_end = (o.periods or 1.0) * 2 * math.pi / (o.omega_ratio * w1)
        series = harmonic_series(parse_harmonics(o.harmonics), w1, t_end)
    return series.drive(scene, params)


def build_case(o: CaseOptions) -> TankCase:
    """The tank case of the options; refuses, before any compute, every option that cannot
    give a run (naming the option, its value and one that works) and a resolution that
    cannot be stable for the liquid (:func:`refuse`) unless ``allow_unstable``. Resolves
    ``rezone_interval``/``delta_sph`` "auto" to the paper's 0.1 s rezoning and δ-SPH 0.1
    below eq. 7's bound, else off."""
    liq = liquid(o.liquid)
    dx = _checked_spacing(o)
    structure = structure_options(o, o.length, o.depth)
    amplitude = o.amplitude if o.amplitude is not None else (0.0 if structure else 0.03)
    _check_motion_options(o, amplitude)
    if o.ground_motion is not None and (amplitude or o.motion_file):
        raise ConfigError(
            "--ground-motion is the ground's motion: leave out --amplitude and --motion-file"
        )
    pivot = parse_numbers(o.pivot, "--pivot", 2, "0.5,0.15")
    phase = np.radians(parse_numbers(o.phase_deg, "--phase-deg", 3, "0,0,90"))
    if o.periods is not None:
        _must(_finite(o.periods) and o.periods > 0, "--periods", o.periods, "finite and > 0", 3)
    _must(_finite(o.ramp_periods) and o.ramp_periods > 0, "--ramp-periods", o.ramp_periods,
          "finite and > 0", 2)  # fmt: skip
    _must(
        _finite(o.sound_speed_factor) and o.sound_speed_factor > 0, "--sound-speed-factor",
        o.sound_speed_factor, "finite and > 0", 20,
    )  # fmt: skip
    _must(0 < o.dt_factor <= 1, "--dt-factor", o.dt_factor, "in (0, 1] (1 = the stable step)", 1)
    scene, params = scenes.sloshing_tank(
        length=o.length,
        depth=o.depth,
        height=o.tank_height,
        dx=dx,
        rho0=liq.rho,
        mu=liq.mu,
        amplitude=amplitude,
        omega_ratio=o.omega_ratio,
        wall_condition=o.wall,
        kernel=Kernel(o.kernel),
        start=Start(o.start),
        ramp_periods=o.ramp_periods,
        heave=o.heave_amplitude,
        roll=math.radians(o.roll_deg),
        phase=tuple(phase),
        pivot=pivot,
        **structure,
    )
    if o.motion_file is not None or o.harmonics is not None:
        scene, params = _with_motion_file(scene, params, o)
    if o.ground_motion is not None:
        scene, params = ground_motion(scene, params, o.ground_motion)
    params = params.replace(
        c_s=o.sound_speed_factor * math.sqrt(float(-params.gravity[1]) * o.depth)
    )
    if o.shifting is not None:
        _must(_finite(o.shifting) and o.shifting > 0, "--shifting", o.shifting, "> 0", 2)
        scene = scene.replace(shifting=True)
        params = params.replace(shift=o.shifting)
    if o.alpha is not None:
        scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
        try:  # the parameters' own check (finite, ≥ 0), named by the option
            params = params.replace(alpha=o.alpha)
        except ConfigError as e:
            raise ConfigError(f"--alpha {o.alpha:g}: {e}; give e.g. --alpha 0.1") from None
    refuse(scene, params, o)
    below = below_eq7(scene, params)

    def resolved(value, auto):  # "auto" → ``auto`` below eq. 7's bound; "off"/None → None
        if value == "auto":
            return auto if below else None
        return None if value in (None, "off") else value

    rezone = resolved(o.rezone_interval, PAPER_REZONE_INTERVAL)
    delta = resolved(o.delta_sph, AUTO_DELTA_SPH)
    if delta is not None:
        scene = scene.replace(density_diffusion=True)
        params = params.replace(diffusion=delta)
    return TankCase(o, scene, params, rezone, delta)


# The options a refused parameter comes from, with a value to suggest.
_OPTION_OF = {
    "alpha": ("--alpha", 0.1),
    "amplitude": ("--amplitude", 0.03),
    "omega": ("--omega-ratio", 1.2),
    "heave": ("--heave-amplitude", 0.005),
    "roll": ("--roll-deg", 4),
    "mu": ("--mu", 0.934),
}


def refuse(scene: Scene, params: Params, o: CaseOptions) -> None:
    """The library's refusal (:func:`sphjax.checks.check_run`: eq. 7 with the run's own
    sound speed, and the values no run can use) in the options' words: the spacing to use
    as ``--rows``, the option to change."""
    try:
        check_run(scene, params, allow_unstable=o.allow_unstable)
    except UnstableResolution as e:
        rows = stable_rows(o.depth, o.length, e.dx_max)
        other = ""
        if scene.kernel is not Kernel.GAUSSIAN:
            other = ", or --kernel gaussian (the paper's, stable down to α = 0.01)"
        raise ConfigError(
            f"{o.liquid} at H = {o.depth} m: {e.reason}. Use --rows {rows} (dx = "
            f"{o.depth / rows:.4g} m) or finer{other}, or --alpha for artificial viscosity, "
            "or --allow-unstable with a stabiliser (--rezone-interval, --delta-sph)"
        ) from None
    except RefusedValue as e:
        if e.field not in _OPTION_OF or np.ndim(e.value) != 0:
            raise
        option, example = _OPTION_OF[e.field]
        value = float(e.value)
        if e.field == "omega":  # ω is --omega where the command has it, else from ω/ω1
            option, example = ("--omega", 2.0) if o.omega is not None else (option, example)
            value = o.omega if o.omega is not None else o.omega_ratio
        if e.field == "roll":
            value = o.roll_deg
        raise ConfigError(f"{option} {value:g}: {e.reason}; give e.g. {option} {example}") from None


def case_from_args(a, omega_ratio: float | None = None) -> tuple[Scene, Params]:
    """(scene, params) of the tank case the command-line options ``a`` describe
    (:func:`build_case` of :meth:`CaseOptions.from_args`; ``omega_ratio`` replaces the
    options' own)."""
    given = {} if omega_ratio is None else {"omega_ratio": omega_ratio}
    case = build_case(CaseOptions.from_args(a, **given))
    return case.scene, case.params


@dataclasses.dataclass
class CaseRun:
    """What :func:`run_case` returns (numpy; a batch has a leading member axis).

    t [(B,) T] record times [s]; eta [(B,) T, P] elevation above the still level [m] at
    ``probes`` [P] (distance from the left wall [m]); loads: the series of
    :class:`sphjax.tank.TankLoads` (force [(B,) T, 2], moment, pressure [(B,) T, S],
    pressure_norm, and the sensors' points sensor_xy [S, 2]); period [(B,)] excitation period [s];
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
    loads: dict = dataclasses.field(default_factory=dict)

    def records(self) -> dict:
        """The record series as ``sphjax run`` writes them: t, elevation, probe_x, and the
        loads (force, moment, and with sensors pressure, pressure_norm, sensor_xy)."""
        return {"t": self.t, "elevation": self.eta, "probe_x": np.asarray(self.probes),
                **self.loads}  # fmt: skip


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
    sensors=(),
    probe_smoothing: float | None = None,
) -> CaseRun:
    """Run the swaying tank for ``periods`` excitation periods (each member of a batch its own
    periods, in the same number of steps) recording the elevation at ``probes`` and
    ``snapshots`` state snapshots with vorticity; Δt is ``dt_factor`` (≤ 1) times the stable
    step (:func:`sphjax.integrate.stable_dt`). ``rezone_interval`` [s]: rezone onto the
    lattice this often (:mod:`sphjax.rezone`). ``sensors``: (x, y) points of the tank frame
    [m] where the wall pressure is recorded, besides the loads. ``probe_smoothing``: the
    probes' smoothing length ℓ [m] (default h: :mod:`sphjax.probes`). ``checkpoint``/``resume``: as
    :func:`sphjax.run` (a checkpoint after every snapshot). A blow-up raises
    :class:`sphjax.SimulationError` with ``.case``, the :class:`CaseRun` up to it."""
    probes = tuple(float(p) for p in probes)
    check_probes(scene, probes, probe_smoothing)
    if snapshots < 1:
        raise ConfigError(f"snapshots={snapshots} must be ≥ 1")
    n_steps, dt, record_every = plan_case(scene, params, periods, records_per_period, dt_factor)
    scene = with_rezoning(scene, rezone_interval, dt)
    n_records = n_steps // record_every
    seg = math.ceil(n_records / snapshots) * record_every
    b = batch_size(params)
    sensors = tuple((float(x), float(y)) for x, y in sensors)
    check_sensors(scene, sensors)
    observe = TankLoads(probes, sensors, probe_smoothing)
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
        return _case(scene, params, probes, sensors, run(scene, params, **kw))
    except SimulationError as e:  # keep what was recorded before, as a CaseRun too
        e.case = None if e.result is None else _case(scene, params, probes, sensors, e.result)
        raise


def profile_heights(scene: Scene):
    """Heights above the bottom [m] of the snapshot's velocity profile at mid-tank: 40
    points from dx/4 to half the still depth."""
    return np.linspace(0.25 * scene.dx, 0.5 * still_depth(scene), 40)


@functools.lru_cache(maxsize=32)
def _fields_fn(scene: Scene, batched: bool):
    """Compiled snapshot fields of a scene (vorticity, mid-tank bottom velocity profile),
    one per scene and batching."""
    heights = profile_heights(scene)

    def fields(s, nb):
        u = bottom_profile(scene, s.x, s.v, 0.5 * scene.length, heights)
        return vorticity(scene, s.x, s.v, nb), u

    return jax.jit(jax.vmap(fields) if batched else fields)


LOAD_RECORDS = ("force", "moment", "pressure", "pressure_norm", "structure")


def _case(scene, params, probes, sensors, res) -> CaseRun:
    depth = still_depth(scene)
    records = res.records or {"t": np.zeros((0,)), "depth": np.zeros((0, len(probes)))}
    loads = {k: records[k] for k in (*LOAD_RECORDS, *ENERGY_TERMS) if k in records}
    if sensors:
        loads["sensor_xy"] = np.asarray(sensors)
    return CaseRun(
        t=records["t"],
        eta=records["depth"] - depth,
        probes=probes,
        period=excitation_period(params),
        snapshots=res.snapshots,
        steps=res.n_steps,
        dt=res.dt,
        wall_time=res.wall_time,
        result=res,
        loads=loads,
    )


def load_summary(t, loads: dict, period: float, sway=None) -> dict:
    """The loads' per-period maxima (mean ± std over whole periods, as the probes'; None when
    the record is shorter than a period) of |F_x| [N/m] (the base shear), |M| [N m/m] and,
    per sensor, the pressure [Pa]; the mean F_y (the liquid's weight, −ρ0 g L H at rest); and
    the energy budget of each whole period (:func:`sphjax.energy.budget_closure`: the
    dissipated energy, the tank's work E_d, the closure error). ``sway``: (A [m], ω
    [rad/s], the liquid's mass M [kg/m]) of a harmonic sway, for which each period also
    gets the equivalent viscous damping c_eq = E_d / (π ω A²) [N s/m²] (the dashpot that
    would dissipate E_d at this motion) and ζ_eq = c_eq / (2 M ω), relative to the whole
    liquid's mass."""

    stats = lambda series: period_stats(t, series, period)  # noqa: E731
    if "force" not in loads:
        return {}
    f = np.asarray(loads["force"])
    out = {"force_x_abs": stats(np.abs(f[:, 0])), "moment_abs": stats(np.abs(loads["moment"])),
           "force_y_mean": float(np.mean(f[:, 1])) if len(f) else None}  # fmt: skip
    if "pressure" in loads:
        out["pressure"] = {f"{x:g},{y:g}": stats(np.asarray(loads["pressure"])[:, j])
                           for j, (x, y) in enumerate(loads["sensor_xy"])}  # fmt: skip
    if "tank_power" in loads:
        out["energy"] = budget_closure(t, loads, float(period))
        if sway is not None:
            amp, w, mass = sway
            for row in out["energy"]:
                row["c_eq"] = row["tank_work"] / (math.pi * w * amp * amp)
                row["zeta_eq"] = row["c_eq"] / (2.0 * mass * w)
    return out


def probe_summary(t, eta, period: float, probes) -> dict:
    """Per probe (keyed by its distance from the wall in m): the per-period maxima of the
    elevation, their mean and standard deviation (the paper's statistic, §VI-B; None when
    the record is shorter than one period) and the largest elevation of the record."""
    return {f"{xp:g}": period_stats(t, eta[:, j], period) for j, xp in enumerate(probes)}
