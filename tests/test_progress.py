"""The progress display of `sphjax run` and `sphjax sweep`: done/total, rate and ETA."""

import io
import json

from sphjax.cli import main
from sphjax.progress import Progress, format_seconds
from sphjax.sweep import ProgressBar


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_line_has_count_rate_and_eta_measured_from_the_first_call():
    p = Progress("run", stream=Terminal(), enabled=True, width=10)
    p(100, 1000)  # after the first chunk (compile time excluded from the rate)
    t1 = p.first[0]
    line = p.line(400, 1000, now=t1 + 2.0)  # 300 steps in 2 s: 150 steps/s, 600 left: 4 s
    assert "[####------] 400/1000 steps" in line
    assert "150 steps/s" in line and "ETA 4 s" in line
    assert "ETA ?" in Progress().line(0, 10)


def test_draws_over_itself_and_ends_the_line_at_the_end_or_on_close():
    out = Terminal()
    p = Progress("run", stream=out)  # a terminal: enabled
    p(1, 4)
    p(2, 4)
    assert out.getvalue().count("\r") == 2 and "\n" not in out.getvalue()
    p.close()
    assert out.getvalue().endswith("\n")
    p(4, 4)
    assert out.getvalue().endswith("\n") and "4/4 steps" in out.getvalue()


def test_silent_off_a_terminal_or_when_disabled():
    pipe = io.StringIO()
    for p in (Progress(stream=pipe), Progress(stream=Terminal(), enabled=False)):
        p(1, 2)
        p(2, 2)
        p.close()
        assert p.stream.getvalue() == ""
    assert pipe.getvalue() == ""


def test_sweep_progress_bar_is_the_same_display():
    out = Terminal()
    bar = ProgressBar(3, stream=out)
    assert isinstance(bar, Progress) and bar.members == 3
    bar(5, 10)
    assert "sweep of 3: [" in out.getvalue()


def test_calibrate_draws_a_bar_per_call_of_its_runs(monkeypatch):
    """The calibration's runs bar: a call's steps on one line (over itself), a new line with
    its own start, rate and ETA for the next call (its steps start again), nothing off a
    terminal."""
    import sphjax.progress
    from sphjax.cli_calibrate import runs_progress

    now = [0.0]
    monkeypatch.setattr(sphjax.progress.time, "perf_counter", lambda: now[0])
    out = Terminal()
    p = runs_progress(enabled=None, stream=out)
    for t, done in enumerate((100, 200, 300, 100, 300)):  # two calls of 300 steps, 10 s apart
        now[0] = 10.0 * t
        p(done, 300)
    text = out.getvalue()
    assert text.count("\n") == 2 and text.endswith("\n")
    first, second = text.split("\n")[:2]
    assert first.count("\r") == 3 and second.count("\r") == 2
    # the second call's 200 steps in its own 10 s (not the first call's 40)
    assert "runs: [" in second and "300/300 steps, 20 steps/s, 10 s," in second
    quiet = io.StringIO()
    runs_progress(enabled=None, stream=quiet)(300, 300)
    assert quiet.getvalue() == ""


def test_format_seconds():
    assert format_seconds(3.4) == "3 s"
    assert format_seconds(245) == "4 min 05 s"
    assert format_seconds(7400) == "2 h 03 min"


TINY = ["run", "--rows", "3", "--periods", "0.1", "--snapshots", "1", "--no-figures", "--json"]


def test_run_shows_progress_with_json_on_stderr_and_quiet_hides_it(tmp_path, capsys, monkeypatch):
    err = Terminal()
    monkeypatch.setattr("sys.stderr", err)
    assert main([*TINY, "--output", str(tmp_path / "a.h5")]) == 0
    json.loads(capsys.readouterr().out)  # stdout stays machine-readable
    assert "run: [" in err.getvalue() and "ETA" in err.getvalue()
    assert err.getvalue().endswith("\n")
    err.seek(0)
    err.truncate()
    assert main([*TINY, "--output", str(tmp_path / "b.h5"), "--quiet"]) == 0
    assert err.getvalue() == ""
