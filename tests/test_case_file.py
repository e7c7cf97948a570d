"""Case files (sphjax.case_file): a command's options in TOML, the command line over them,
the case a run saves and the one its result keeps."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from sphjax.case_file import case_of, expand, write_case
from sphjax.cli import _parser, main
from sphjax.io import read_result

SMALL = ["--length", "0.12", "--depth", "0.03", "--tank-height", "0.1", "--rows", "3",
         "--probes", "0.01,0.06", "--periods", "0.5", "--snapshots", "1",
         "--no-figures"]  # fmt: skip


def _records(path):
    rec = read_result(path)["records"]
    return {k: np.asarray(v) for k, v in rec.items()}


def test_a_saved_case_runs_again_to_the_same_records(tmp_path, capsys):
    """run --save-case, then run from the case file and from the result (--case-from): the
    same records to the bit (one CPU program, the same inputs); the saved case holds every
    option but where the run writes."""
    case = tmp_path / "c.toml"
    first = tmp_path / "a.h5"
    assert main(["run", *SMALL, "--omega-ratio", "1.4", "--save-case", str(case),
                 "--output", str(first), "--json"]) == 0  # fmt: skip
    capsys.readouterr()
    text = case.read_text()
    assert "omega-ratio = 1.4" in text and 'liquid = "glycerine"' in text
    assert "output" not in text and "json" not in text
    again, repeat = tmp_path / "b.h5", tmp_path / "r.h5"
    assert main(["run", str(case), "--output", str(again), "--quiet"]) == 0
    assert main(["run", "--case-from", str(first), "--output", str(repeat), "--quiet"]) == 0
    want = _records(first)
    for path in (again, repeat):
        got = _records(path)
        assert set(got) == set(want)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert read_result(again)["meta"]["case"] == read_result(first)["meta"]["case"]


def test_the_command_line_overrides_the_case_file(tmp_path, capsys):
    case = tmp_path / "c.toml"
    case.write_text("omega-ratio = 1.2\nrows = 3\nlength = 0.12\ndepth = 0.03\n"
                    "tank_height = 0.1\nprobes = [0.01, 0.06]\nperiods = 0.5\n")  # fmt: skip
    out = tmp_path / "x.h5"
    assert main(["run", str(case), "--omega-ratio", "1.3", "--snapshots", "1", "--no-figures",
                 "--output", str(out), "--json"]) == 0  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert summary["omega_ratio"] == 1.3
    assert list(summary["probes"]) == ["0.01", "0.06"]  # a list is the option's list


@pytest.mark.parametrize(
    "text, message",
    [
        ("omega-ration = 1.1\n", "unknown key 'omega-ration' .did you mean omega-ratio"),
        ("allow-unstable = 'yes'\n", "allow-unstable = 'yes' must be true or false"),
        ("omega-ratio = \n", "not a TOML case file"),
    ],
)
def test_bad_case_files_are_refused(tmp_path, capsys, text, message):
    case = tmp_path / "c.toml"
    case.write_text(text)
    assert main(["run", str(case), "--output", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err


def test_a_bad_value_gets_the_options_own_message(tmp_path, capsys):
    """``rows = 0`` in a file and ``--rows 0`` on the command line: one message."""
    case = tmp_path / "c.toml"
    case.write_text("rows = 0\n")
    assert main(["run", str(case), "--output", str(tmp_path / "x.h5")]) == 2
    from_file = capsys.readouterr().err
    assert main(["run", "--rows", "0", "--output", str(tmp_path / "x.h5")]) == 2
    assert from_file == capsys.readouterr().err and "--rows 0 must be ≥ 1" in from_file


def test_a_stray_argument_is_not_taken_for_a_case(tmp_path, capsys):
    assert main(["run", "oil", "--output", str(tmp_path / "x.h5")]) == 2
    assert "oil: a case file is named *.toml" in capsys.readouterr().err
    assert main(["run", "--case-from", str(tmp_path / "none.h5")]) == 2
    assert "cannot be read" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["sweep", "--omega-ratios", "0.9,1.1", "--mass-ratios", "0.02,0", "--periods", "4",
         "--steady-periods", "2", "--sensors", "0,0.01", "0.5,0"],
        ["calibrate", "--reference", "ref.csv", "--fit", "mu", "--iterations", "5", "--wall",
         "free-slip", "--allow-unstable"],
    ],
)  # fmt: skip
def test_sweep_and_calibrate_cases_round_trip(tmp_path, argv):
    """A sweep's and a calibration's saved case, read back, parse to the same options."""
    parser = _parser()
    a = parser.parse_args(argv)
    case = case_of(parser, argv[0], a)
    path = tmp_path / "c.toml"
    write_case(str(path), case, argv[0])
    b = parser.parse_args(expand(parser, [argv[0], str(path)]))
    skip = {"case", "case_from", "save_case", "func"}
    assert {k: v for k, v in vars(a).items() if k not in skip} == {
        k: v for k, v in vars(b).items() if k not in skip
    }
