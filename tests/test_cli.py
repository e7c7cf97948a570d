"""`sphjax run` as a user meets it (tiny sizes)."""

import dataclasses
import importlib
import json
import re

import h5py
import numpy as np
import pytest

from sphjax import __version__, cli_calibrate
from sphjax.calibration import FitResult
from sphjax.checks import UnstableResolution, check_run
from sphjax.cli import _parser, main, probe_lines
from sphjax.config import ConfigError
from sphjax.io import read_result
from sphjax.kernels import Kernel
from sphjax.sloshing import (
    PRESETS,
    CaseOptions,
    build_case,
    case_from_args,
    probe_summary,
    resolve_output,
)


def test_run_writes_hdf5_json_and_figures(tmp_path, capsys):
    """1.5 periods of the default tank (L = 1 m, 3 rows of dx = 2 cm: H = 6 cm, glycerine,
    ω = 1.2 ω1) with 2 snapshots. ω1 = √(g k tanh kH), k = π/L, is 2.396 rad/s, so the run
    ends at 1.5 · 2π/(1.2 ω1) = 3.278 s, the step count times Δt. The summary is that of
    the written records: each probe's largest elevation, and its one whole period's maximum,
    that of the records in (0, T] alone (the mid-tank probe rises higher in the half period
    after it). The mid-tank probe sits at the first mode's node: in the first period it
    rises under a tenth of what the wall probes do (measured: 1.5 mm against 23 mm)."""
    out = tmp_path / "r.h5"
    rc = main(
        [
            "run",
            "--rows",
            "3",
            "--periods",
            "1.5",
            "--snapshots",
            "2",
            "--output",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sphjax_version"] == __version__
    omega1 = np.sqrt(9.81 * np.pi * np.tanh(np.pi * 0.06))
    assert summary["omega1"] == pytest.approx(omega1, rel=1e-6)
    period = 2 * np.pi / (1.2 * omega1)
    t_end = 1.5 * period
    assert t_end == pytest.approx(3.2778, rel=1e-4)
    assert summary["t_end"] == pytest.approx(t_end, rel=1e-6)
    assert summary["steps"] * summary["dt"] == pytest.approx(t_end, rel=1e-6)
    res = read_result(out)
    assert res["sphjax_version"] == __version__
    assert res["scene"]["wall_condition"] == "no-slip"
    assert float(res["params"]["mu"]) == pytest.approx(0.934)
    assert float(res["params"]["omega"]) == pytest.approx(1.2 * omega1, rel=1e-6)
    rec, snaps = res["records"], res["snapshots"]
    t, eta = np.asarray(rec["t"], np.float64), np.asarray(rec["elevation"], np.float64)
    np.testing.assert_allclose(np.diff(t), t[0], rtol=1e-4)  # evenly, from the first step
    assert t[-1] == pytest.approx(t_end, rel=1e-6)
    np.testing.assert_allclose(snaps["t"], [t_end / 2, t_end], rtol=1e-6)
    n = 50 * 3
    assert snaps["x"].shape == (2, n, 2)
    assert snaps["profile_u"].shape == (2, 40)  # mid-tank bottom profile
    np.testing.assert_allclose(
        summary["displacement_thickness_mid_tank"], snaps["displacement_thickness"], rtol=1e-6
    )
    # Elevation starts at the still level: the probe reads exactly H on the lattice.
    assert np.all(np.abs(eta[0]) < 2e-3)
    np.testing.assert_allclose(rec["probe_x"], [0.01, 0.05, 0.5])
    first = t <= period * (1 + 1e-6)
    for j, key in enumerate(("0.01", "0.05", "0.5")):
        probe = summary["probes"][key]
        assert probe["max"] == pytest.approx(eta[:, j].max(), rel=1e-6)
        assert probe["per_period_max"] == [pytest.approx(eta[first, j].max(), rel=1e-6)]
        assert probe["mean"] == probe["per_period_max"][0] and probe["std"] == 0.0
    wall = eta[first, :2].max(axis=0)
    assert np.all(wall > 0.01) and eta[first, 2].max() < 0.1 * wall.min()
    assert summary["probes"]["0.5"]["max"] > 2 * summary["probes"]["0.5"]["per_period_max"][0]
    assert (tmp_path / "r-probes.png").stat().st_size > 0
    assert (tmp_path / "r-vorticity.png").stat().st_size > 0


def test_a_rolling_tank_writes_its_loads_and_wall_pressures(tmp_path, capsys):
    """``--roll-deg 4 --amplitude 0 --sensors ...``: the run records the liquid's force and
    moment on the tank and the pressure at each sensor, in the HDF5 and the summary, and
    draws them; at the start the force's vertical part is the liquid's weight."""
    out = tmp_path / "r.h5"
    argv = [
        "run",
        "--rows",
        "3",
        "--periods",
        "0.25",
        "--snapshots",
        "2",
        "--roll-deg",
        "4",
        "--amplitude",
        "0",
        "--sensors",
        "0,0.01",
        "0.5,0",
        "--output",
        str(out),
        "--json",
    ]
    assert main(argv) == 0  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["loads"]["pressure"]) == {"0,0.01", "0.5,0"}
    rec = read_result(out)["records"]
    t = rec["t"].shape[0]
    assert rec["force"].shape == (t, 2) and rec["moment"].shape == (t,)
    assert rec["pressure"].shape == (t, 2) and rec["sensor_xy"].shape == (2, 2)
    weight = 1261.0 * 9.81 * 1.0 * 0.06
    assert abs(rec["force"][0, 1] + weight) <= 0.05 * weight, rec["force"][0]
    assert (tmp_path / "r-loads.png").stat().st_size > 0
    assert main(["run", "--rows", "3", "--sensors", "0,0.5", "--output", str(out)]) == 2
    assert "pressure sensor at (0, 0.5) m lies outside the tank" in capsys.readouterr().err


def test_unstable_resolution_is_refused_with_a_spacing_the_command_accepts(capsys):
    """Oil at H/dx = 3 is refused (eq. 7 by more than its margin) naming --rows N, and
    --rows N is accepted: the smallest whole number of rows that also divides the length."""
    rc = main(["run", "--liquid", "oil", "--rows", "3", "--output", "/nonexistent/x.h5"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "eq. 7" in err and "--allow-unstable" in err
    rows = int(re.search(r"Use --rows (\d+)", err).group(1))
    assert rows == 18  # oil: dx ≤ 2 × 1.96 mm, and L/dx whole (17 rows would not be)
    scene, _ = case_from_args(_parser().parse_args(["run", "--liquid", "oil", "--rows", str(rows)]))
    assert scene.dx == pytest.approx(0.06 / rows)
    with pytest.raises(ConfigError, match="cannot be stable"):
        case_from_args(_parser().parse_args(["run", "--liquid", "oil", "--rows", str(rows - 3)]))


def test_the_papers_oil_case_runs_as_typed():
    """`sphjax run --liquid oil --dx 0.002` is accepted as typed, with the paper's method:
    the Gaussian kernel, rezoning every 0.1 s and δ-SPH 0.1 (the viscosity is 2 % below
    eq. 7's bound); glycerine at the default resolution gets neither."""

    def case(*args):
        return build_case(CaseOptions.from_args(_parser().parse_args(["run", *args])))

    c = case("--liquid", "oil", "--dx", "0.002")
    scene, params = c.scene, c.params
    assert scene.kernel is Kernel.GAUSSIAN and c.rezone_interval == 0.1
    assert scene.density_diffusion and float(params.diffusion) == pytest.approx(0.1)
    assert scene.n_particles == 15_000
    c = case()
    assert c.rezone_interval is None and not c.scene.density_diffusion
    c = case("--liquid", "oil", "--dx", "2e-3", "--rezone-interval", "off")
    assert c.rezone_interval is None


def test_options_are_read_once_and_the_namespace_is_left_as_it_is(tmp_path):
    """The options object is frozen, and reading it (presets, output) changes nothing in
    the parsed namespace."""
    a = _parser().parse_args(["run", "--output", str(tmp_path)])
    before = dict(vars(a))
    o = CaseOptions.from_args(a)
    build_case(o)
    assert vars(a) == before
    assert o.rows == PRESETS["accurate"]["rows"] and o.output == str(tmp_path / "run.h5")
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.rows = 3


def test_probe_outside_tank_is_refused(capsys):
    rc = main(["run", "--rows", "3", "--probes", "0.01,1.5", "--output", "/nonexistent/x.h5"])
    assert rc == 2
    assert "outside the tank" in capsys.readouterr().err


def test_result_of_another_format_version_is_refused(tmp_path):
    p = tmp_path / "old.h5"
    with h5py.File(p, "w") as f:
        f.attrs["format_version"] = 999
    with pytest.raises(ValueError, match="format version"):
        read_result(p)


TINY = ["run", "--rows", "3", "--periods", "0.3", "--snapshots", "3", "--no-figures", "--json"]


def test_resume_after_an_interruption_equals_the_uninterrupted_run(tmp_path, monkeypatch, capsys):
    run_mod = importlib.import_module("sphjax.driver")

    ref_out = tmp_path / "ref.h5"
    assert main(TINY + ["--output", str(ref_out)]) == 0
    ref = read_result(ref_out)
    out = tmp_path / "r.h5"
    saves = []
    real_save = run_mod._save_checkpoint

    def save_then_stop(*args, **kwargs):
        real_save(*args, **kwargs)
        saves.append(1)
        if len(saves) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(run_mod, "_save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        main(TINY + ["--output", str(out)])
    assert not out.exists() and (tmp_path / "r-checkpoint.h5").exists()
    monkeypatch.setattr(run_mod, "_save_checkpoint", real_save)
    capsys.readouterr()
    assert main(TINY + ["--output", str(out), "--resume"]) == 0
    assert json.loads(capsys.readouterr().out)["resumed"] is True
    res = read_result(out)
    for group in ("records", "snapshots"):
        for k, v in ref[group].items():
            np.testing.assert_array_equal(res[group][k], v, err_msg=f"{group}/{k}")
    assert not (tmp_path / "r-checkpoint.h5").exists()  # removed once the result is written


def test_resume_without_a_checkpoint_is_refused(tmp_path, capsys):
    assert main(TINY + ["--output", str(tmp_path / "r.h5"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_blow_up_is_reported_and_what_ran_before_is_written(tmp_path, monkeypatch, capsys):
    """The CLI path of a blow-up (its detection is tested in test_run.py): a failure in the
    third chunk is reported with exit code 3 and the first two chunks are written."""
    run_mod = importlib.import_module("sphjax.driver")

    calls = []
    real = run_mod._diagnose

    def fail_third(scene, state, when, b):
        calls.append(1)
        return "blow-up: injected " + when if len(calls) == 3 else real(scene, state, when, b)

    monkeypatch.setattr(run_mod, "_diagnose", fail_third)
    out = tmp_path / "r.h5"
    assert main(TINY + ["--output", str(out)]) == 3
    err = capsys.readouterr().err
    assert "blow-up: injected between steps" in err and str(out) in err
    res = read_result(out)
    assert "blow-up" in res["meta"]["error"]
    n = res["meta"]["steps"]
    assert n > 0 and res["snapshots"]["x"].shape[0] == 2
    # Records and snapshots both end at the end of the last good chunk.
    assert res["records"]["t"][-1] == pytest.approx(float(res["snapshots"]["t"][-1]))


def test_presets_set_resolution_and_kernel_and_explicit_options_win():
    for name, preset in PRESETS.items():
        scene, params = case_from_args(_parser().parse_args(["run", "--preset", name]))
        assert scene.kernel.value == preset["kernel"]
        assert scene.dx == pytest.approx(0.06 / preset["rows"])
        assert float(params.c_s) == pytest.approx(
            preset["sound_speed_factor"] * (9.81 * 0.06) ** 0.5
        )
    a = _parser().parse_args(["run", "--preset", "fast", "--rows", "3", "--kernel", "gaussian"])
    scene, _ = case_from_args(a)
    assert (scene.dx, scene.kernel.value) == (pytest.approx(0.02), "gaussian")
    default, _ = case_from_args(_parser().parse_args(["run"]))
    assert default.dx == pytest.approx(0.06 / PRESETS["accurate"]["rows"])
    fit, _ = case_from_args(_parser().parse_args(["calibrate", "--reference", "r.csv"]))
    assert fit.dx == pytest.approx(0.06 / PRESETS["balanced"]["rows"])


def test_output_directory_gets_the_file_name_and_a_file_parent_is_refused(tmp_path, capsys):
    """`--output DIR` writes DIR/run.h5 (a user's natural guess); a path under a file is
    refused before any compute."""
    a = _parser().parse_args(["run", "--output", str(tmp_path)])
    assert CaseOptions.from_args(a).output == str(tmp_path / "run.h5")
    assert resolve_output(str(tmp_path), "run.h5") == str(tmp_path / "run.h5")
    a = _parser().parse_args(["sweep", "--output", str(tmp_path / "new") + "/"])
    assert CaseOptions.from_args(a).output == str(tmp_path / "new" / "sweep.h5")
    assert not (tmp_path / "new").exists()  # nothing is created before the run
    (tmp_path / "f").write_text("")
    rc = main(["run", "--rows", "3", "--output", str(tmp_path / "f" / "x.h5")])
    assert rc == 2
    assert "is a file, not a directory" in capsys.readouterr().err


# ---- bad input: each refused before any compute, naming the option, its value and a fix ----

REF_ARGS = ["--reference-probes", "W=0.0", "--length", "0.1", "--depth", "0.02"]
REF_ARGS += ["--tank-height", "0.05", "--rows", "4", "--amplitude", "0.004", "--alpha", "0.2"]


@pytest.mark.parametrize(
    "argv, says",
    [
        (
            ["run", "--rows", "0"],
            "--rows 0 must be ≥ 1 (particle rows in the depth) (e.g. --rows 9)",
        ),
        (
            ["run", "--periods", "inf"],
            "--periods inf must be finite and > 0 (e.g. --periods 3)",
        ),
        (
            ["run", "--periods", "0"],
            "--periods 0.0 must be finite and > 0 (e.g. --periods 3)",
        ),
        (
            ["run", "--alpha", "0"],
            "--alpha 0: alpha=0.0: artificial viscosity needs α > 0; give e.g. --alpha 0.1",
        ),
        (
            ["run", "--alpha=-1"],
            "--alpha -1: alpha=-1 must be finite and ≥ 0; give e.g. --alpha 0.1",
        ),
        (
            ["run", "--amplitude", "0"],
            "--amplitude 0: amplitude=0.0: a swaying scene needs amplitude > 0; give e.g. "
            "--amplitude 0.03",
        ),
        (
            ["run", "--omega-ratio", "nan"],
            "--omega-ratio nan must be finite and > 0 (e.g. --omega-ratio 1.2)",
        ),
        (
            ["run", "--snapshots", "0"],
            "--snapshots 0 must be ≥ 1 (e.g. --snapshots 6)",
        ),
        (
            ["run", "--depth", "0.3"],
            "--depth 0.3 m fills the tank (--tank-height 0.3 m): give --tank-height ≥ 0.6",
        ),
        (
            ["sweep", "--periods", "inf"],
            "--periods inf must be ≥ 1 and finite (the statistic is per period; e.g. --periods 10)",
        ),
        (
            ["sweep", "--rows", "0"],
            "--rows 0 must be ≥ 1",
        ),
        (
            ["sweep", "--mus", "0.0001"],
            "Use --rows",
        ),
        (
            ["sweep", "--alpha", "0"],
            "--alpha 0: alpha=0.0",
        ),
        (
            ["calibrate", "--probes", "0.05", *REF_ARGS],
            "--probes 0.05: sphjax calibrate takes its probes from the reference's columns; "
            "drop --probes",
        ),
        (
            ["calibrate", "--periods", "2", *REF_ARGS],
            "--periods 2.0: sphjax calibrate runs as long as the reference; drop --periods "
            "(give the duration as --t-end SECONDS)",
        ),
        (
            ["calibrate", "--records-per-period", "0", *REF_ARGS],
            "--records-per-period 0 must be ≥ 1 (e.g. --records-per-period 100)",
        ),
        (
            ["calibrate", "--iterations", "0", *REF_ARGS],
            "--iterations 0 must be ≥ 1 (e.g. --iterations 30)",
        ),
        (
            ["calibrate", "--mu", "0", *REF_ARGS],
            "--mu 0.0 must be finite and > 0 [Pa s]",
        ),
        (
            ["calibrate", *REF_ARGS, "--rows", "0"],
            "--rows 0 must be ≥ 1",
        ),
        (
            ["calibrate", *REF_ARGS, "--estimator", "perturbation", "--devices", "3"],
            "--devices 3 does not divide the ensemble's 8 runs: use --devices 2 or --devices 4",
        ),
        (
            ["calibrate", *REF_ARGS, "--iterations", "6", "--average-last", "7"],
            "--average-last 7 must be from 0 to --iterations 6 (e.g. --average-last 2)",
        ),
        (
            ["calibrate", *REF_ARGS, "--ensemble-loss", "mean", "--estimator", "tangent"],
            "--ensemble-loss mean needs the perturbation estimator, not --estimator tangent: "
            "give --estimator perturbation",
        ),
        (
            [
                "calibrate",
                *REF_ARGS,
                "--ensemble-loss",
                "mean",
                "--fit",
                "mu,alpha",
                "--estimator",
                "perturbation",
                "--devices",
                "3",
            ],
            "--devices 3 does not divide the ensemble's 16 runs",
        ),  # fmt: skip
        (
            ["calibrate", *REF_ARGS, "--resume"],
            "--resume: no fit checkpoint",
        ),
        (
            ["calibrate", *REF_ARGS, "--devices", "0"],
            "--devices 0 must be ≥ 1 (e.g. --devices 1)",
        ),
    ],
)
def test_bad_input_is_refused_by_option_value_and_fix(argv, says, tmp_path, capsys):
    ref = tmp_path / "ref.csv"
    ref.write_text("t,W\n0.02,0.0005\n0.04,0.001\n0.06,0.0015\n")
    if argv[0] == "calibrate":
        argv = [*argv, "--reference", str(ref)]
    assert main([*argv, "--output", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err
    assert says in err, err
    assert "Traceback" not in err and not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("factor", [10.0, 20.0, 40.0])
@pytest.mark.parametrize("rows", [9, 12, 18, 30])
def test_the_command_refuses_exactly_what_the_library_refuses(factor, rows):
    """One stability refusal: the command's is the library's (eq. 7 with the run's own
    c_s = F √(gH)), so that --sound-speed-factor 10 lets oil run at a spacing the default 20
    refuses, and 40 refuses one it accepts."""
    argv = ["run", "--liquid", "oil", "--rows", str(rows), "--sound-speed-factor", str(factor)]
    a = _parser().parse_args(argv)
    scene, params = case_from_args(_parser().parse_args([*argv, "--allow-unstable"]))
    try:
        check_run(scene, params)
        library = True
    except UnstableResolution:
        library = False
    try:
        case_from_args(a)
        command = True
    except ConfigError as e:
        assert "cannot be stable" in str(e) and "Use --rows" in str(e)
        command = False
    assert command == library
    if (factor, rows) in ((10.0, 9), (20.0, 18)):
        assert command  # the spacing each sound speed accepts
    if (factor, rows) in ((20.0, 9), (40.0, 18)):
        assert not command


def test_a_run_shorter_than_a_period_reports_no_nan():
    """Shorter than one period: no per-period statistic (None in the JSON, which stays
    strict JSON) and the text names the record's largest elevation instead of nan ± nan."""
    t = np.linspace(0.01, 0.5, 50)
    eta = np.stack([1e-3 * np.sin(t), 2e-3 * np.sin(t)], axis=1)
    short = probe_summary(t, eta, 2.0, (0.01, 0.5))
    json.dumps(short, allow_nan=False)
    assert short["0.01"]["mean"] is None and short["0.01"]["per_period_max"] == []
    lines = probe_lines(short)
    assert not any("nan" in line for line in lines), lines
    assert lines[1] == f"  probe 0.5 m: max elevation {eta[:, 1].max() * 1e3:.2f} mm " + (
        "(shorter than one period)"
    )
    long = probe_summary(t, eta, 0.2, (0.01, 0.5))
    assert len(long["0.01"]["per_period_max"]) == 2
    assert "per-period max elevation" in probe_lines(long)[0]


@pytest.mark.parametrize("quiet", [False, True])
def test_calibrate_json_keeps_the_iteration_lines_on_stderr_unless_quiet(
    quiet, tmp_path, capsys, monkeypatch
):
    """--json puts the summary on stdout and leaves the progress (one line per iteration)
    on stderr; only --quiet silences it. The fit itself is replaced by one that reports two
    iterations, so that only the command is tested."""

    def fake_calibrate(scene, params, ref, *, names, iterations, log, **kw):
        history = [{"iteration": i, "loss": 1.0 / (i + 1), names[0]: 0.2} for i in range(3)]
        for entry in history[:2]:
            log(entry)
        n = len(ref.t)
        return FitResult(
            names=names, values={names[0]: 0.2}, initial={names[0]: 0.2}, history=history,
            loss=0.3, rms=1e-4, reference=ref, t=ref.t, fitted=np.zeros((n, 1)),
            first=np.zeros((n, 1)), period=1.0, fit_from=0.0, wall_time=0.1, dt=1e-4,
            n_steps=10,
        )  # fmt: skip

    monkeypatch.setattr(cli_calibrate, "calibrate", fake_calibrate)
    ref = tmp_path / "ref.csv"
    ref.write_text("t,W\n0.02,0.0005\n0.04,0.001\n0.06,0.0015\n")
    argv = ["calibrate", "--reference", str(ref), *REF_ARGS, "--iterations", "2", "--json"]
    argv += ["--no-figures", "--output", str(tmp_path / "fit.h5")] + (["--quiet"] if quiet else [])
    assert main(argv) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["iterations"] == 2
    lines = [line for line in out.err.splitlines() if "iter" in line]
    assert len(lines) == (0 if quiet else 2), out.err


def test_the_commands_start_without_matplotlib():
    # matplotlib costs about a second of import; the figures import it when they draw, so a
    # command's time to its first step does not carry it
    import subprocess
    import sys

    code = "import sys, sphjax.cli, sphjax.cli_sweep, sphjax.cli_calibrate; " \
        "print('matplotlib' in sys.modules)"  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    "flags, named",
    [
        (
            "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1 "
            "--xla_force_host_platform_device_count=2",
            "ignores every flag after 'intra_op_parallelism_threads=1'",
        ),
        ("intra_op_parallelism_threads=1 --xla_cpu_multi_thread_eigen=false", "file of flags"),
    ],
)
def test_xla_flags_that_xla_would_not_read_are_refused_before_any_run(
    flags, named, monkeypatch, capsys
):
    """XLA reads XLA_FLAGS up to the first word without '--' and drops the rest silently (a
    device count there gave one CPU device where two were asked for); the command refuses
    it, naming the flags and the order that works. The common form with that word last
    runs."""
    from sphjax.devices import xla_flags_problem

    monkeypatch.setenv("XLA_FLAGS", flags)
    rc = main(["run", "--rows", "3", "--periods", "0.05", "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 2 and named in err, err
    fixed = ("--xla_cpu_multi_thread_eigen=false --xla_force_host_platform_device_count=2 "
             "intra_op_parallelism_threads=1")  # fmt: skip
    assert (f'XLA_FLAGS="{fixed}"' in err) == ("device_count" in flags)
    assert xla_flags_problem(flags) in err
    for good in (fixed, "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1", ""):
        assert xla_flags_problem(good) is None
