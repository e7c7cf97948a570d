"""`sphjax run` as a user meets it (tiny sizes)."""

import importlib
import json

import h5py
import numpy as np
import pytest

from sphjax import __version__
from sphjax.cli import _parser, main
from sphjax.config import ConfigError
from sphjax.io import read_result


def test_run_writes_hdf5_json_and_figures(tmp_path, capsys):
    out = tmp_path / "r.h5"
    rc = main(
        [
            "run",
            "--rows",
            "3",
            "--periods",
            "0.25",
            "--snapshots",
            "2",
            "--output",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] > 0 and summary["sphjax_version"] == __version__
    assert set(summary["probes"]) == {"0.01", "0.05", "0.5"}
    res = read_result(out)
    assert res["sphjax_version"] == __version__
    assert res["scene"]["wall_condition"] == "no-slip"
    assert float(res["params"]["mu"]) == pytest.approx(0.934)
    n = 50 * 3
    assert res["snapshots"]["x"].shape == (2, n, 2)
    assert res["snapshots"]["profile_u"].shape == (2, 40)  # mid-tank bottom profile
    assert res["snapshots"]["displacement_thickness"].shape == (2,)
    # Elevation starts at the still level: the probe reads exactly H on the lattice.
    assert np.all(np.abs(res["records"]["elevation"][0]) < 2e-3)
    assert (tmp_path / "r-probes.png").stat().st_size > 0
    assert (tmp_path / "r-vorticity.png").stat().st_size > 0


def test_unstable_resolution_is_refused_with_a_spacing_the_command_accepts(capsys):
    """Oil at H/dx = 3 is refused (eq. 7 by more than its margin) naming --rows N, and
    --rows N is accepted: the smallest whole number of rows that also divides the length."""
    import re

    from sphjax.sloshing import case_from_args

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
    from sphjax.kernels import Kernel
    from sphjax.sloshing import case_from_args

    a = _parser().parse_args(["run", "--liquid", "oil", "--dx", "0.002"])
    scene, params = case_from_args(a)
    assert scene.kernel is Kernel.GAUSSIAN and a.rezone_interval == 0.1
    assert scene.density_diffusion and float(params.diffusion) == pytest.approx(0.1)
    assert scene.n_particles == 15_000
    a = _parser().parse_args(["run"])
    scene, _ = case_from_args(a)
    assert a.rezone_interval is None and not scene.density_diffusion
    a = _parser().parse_args(["run", "--liquid", "oil", "--dx", "2e-3", "--rezone-interval", "off"])
    case_from_args(a)
    assert a.rezone_interval is None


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
    run_mod = importlib.import_module("sphjax.run")  # (sphjax.run is also the function)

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
    run_mod = importlib.import_module("sphjax.run")  # (sphjax.run is also the function)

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
    from sphjax.cli import _parser
    from sphjax.sloshing import PRESETS, case_from_args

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
    assert default.dx == pytest.approx(0.06 / PRESETS["balanced"]["rows"])


def test_output_directory_gets_the_file_name_and_a_file_parent_is_refused(tmp_path, capsys):
    """`--output DIR` writes DIR/run.h5 (a user's natural guess); a path under a file is
    refused before any compute."""
    from sphjax.cli import _parser
    from sphjax.sloshing import check_output

    a = _parser().parse_args(["run", "--output", str(tmp_path)])
    check_output(a)
    assert a.output == str(tmp_path / "run.h5")
    a = _parser().parse_args(["sweep", "--output", str(tmp_path / "new") + "/"])
    check_output(a)
    assert a.output == str(tmp_path / "new" / "sweep.h5")
    assert not (tmp_path / "new").exists()  # nothing is created before the run
    (tmp_path / "f").write_text("")
    rc = main(["run", "--rows", "3", "--output", str(tmp_path / "f" / "x.h5")])
    assert rc == 2
    assert "is a file, not a directory" in capsys.readouterr().err
