"""The library's surface as README shows it."""

from __future__ import annotations

import sphjax as sj
from sphjax import scenes


def test_the_readme_observer_compiles_once():
    """An observer passed as the same function is traced by the first run only: the second
    run of the scene reuses the compiled program (a new lambda each call would trace again,
    as the second half shows)."""
    scene, params = scenes.sloshing_tank(length=0.12, depth=0.03, height=0.1, rows=3)
    traces = []

    def umax(scene, params, state):
        traces.append(1)  # runs while JAX traces, not at each record
        return {"umax": abs(state.v).max()}

    for _ in range(2):
        res = sj.run(scene, params, n_steps=20, record_every=10, observe=umax)
    assert len(traces) >= 1 and res.records["umax"].shape == (2,)
    once = len(traces)
    sj.run(scene, params, n_steps=20, record_every=10, observe=umax)
    assert len(traces) == once
    fresh = []
    for _ in range(2):
        sj.run(scene, params, n_steps=20, record_every=10,
               observe=lambda sc, p, s: fresh.append(1) or {"umax": abs(s.v).max()})  # fmt: skip
    assert len(fresh) >= 2


def test_what_a_user_needs_is_exported():
    names = ("run", "simulate", "prime", "initial_state", "Start", "read_result",
             "calibrate", "FitResult", "run_sweep", "sweep_params", "Scene", "Params")  # fmt: skip
    for name in names:
        assert hasattr(sj, name), name


SMALL = ["--length", "0.12", "--depth", "0.03", "--tank-height", "0.1", "--rows", "3",
         "--probes", "0.01,0.06", "--periods", "0.5", "--no-figures", "--quiet"]  # fmt: skip


def test_animate_says_what_a_smooth_animation_needs(tmp_path, capsys):
    """A result of 2 snapshots animates as 2 frames, and ``animate`` says so with the option
    that records more; one of 30 gets no note."""
    from sphjax.cli import main

    for n in (2, 30):
        out = tmp_path / f"r{n}.h5"
        assert main(["run", *SMALL, "--snapshots", str(n), "--output", str(out)]) == 0
        capsys.readouterr()
        assert main(["animate", str(out)]) == 0
        err = capsys.readouterr().err
        if n == 2:
            assert "holds 2 snapshots, so the animation has 2 frames" in err
            assert "--snapshots 60" in err
        else:
            assert "note:" not in err


def test_probe_smoothing_is_checked_before_compute(tmp_path, capsys):
    from sphjax.cli import main

    assert main(["run", *SMALL, "--probe-smoothing", "0", "--output", str(tmp_path / "x.h5")]) == 2
    assert "--probe-smoothing 0 must be > 0 [m]" in capsys.readouterr().err
    argv = ["calibrate", *SMALL[:8], "--reference", "r.csv", "--probe-smoothing", "0.02"]
    assert main(argv) == 2
    assert "--probe-smoothing applies to run and sweep" in capsys.readouterr().err
