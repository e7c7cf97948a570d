"""Joint fits: one parameter fitted to several references at once, each with its own case.

The joint loss and its gradient are the weighted sums of the single-record ones (the exact
gradient and the ensemble's estimate); references one parameter set cannot fit are refused
before any compute; ``sphjax calibrate`` takes several ``--reference PATH@RATIO[@WEIGHT]``
options and runs a joint fit end to end. Everything runs on the smallest swaying tank of
tests/test_calibrate.py (0.1 m × 0.02 m of liquid, 4 rows, 80 particles, artificial
viscosity), over a few hundred steps.
"""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest

from sphjax import scenes
from sphjax.calibration import FitOptions, JointPlan, JointReference, Reference, calibrate
from sphjax.config import ConfigError, Start, Viscosity
from sphjax.fit import FitPlan
from sphjax.joint import JointObjective


def _tank():
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.004, start=Start.LAB_REST
    )
    return scene.replace(viscosity=Viscosity.ARTIFICIAL), params.replace(alpha=0.1)


def _series(omega, px, t_end):
    """A reference series at the probes ``px``: a standing wave of 1 mm at ω, every 2 ms to
    ``t_end`` [s] (the loss and its gradient need no particular record)."""
    px = np.asarray(px, np.float64)
    t = np.arange(1, round(t_end / 0.002) + 1) * 0.002
    eta = 1e-3 * np.sin(omega * t)[:, None] * np.cos(np.pi * px / 0.1)[None]
    return Reference(f"<series ω={omega:.4g}>", "series", t, eta, px,
                     tuple(f"{x:g}" for x in px))  # fmt: skip


def _entries():
    """Two references of different frequencies, probes, durations (so step counts) and
    weights."""
    scene, params = _tank()
    w0 = float(params.omega)
    a = _series(w0, [0.0, 0.05], 0.05)
    b = _series(1.3 * w0, [0.1], 0.04)
    return scene, params, [JointReference(a, 1.0), JointReference(b, 2.0, omega=1.3 * w0)]


@pytest.mark.parametrize("estimator", ["exact", "perturbation"])
def test_the_joint_loss_and_gradient_are_the_weighted_sums_of_the_single_records(estimator):
    """Σ w_r L_r and Σ w_r ∇L_r of one batched evaluation equal those of each reference's
    single-record objective (its own plan at the joint record interval), to float32
    rounding; so do each reference's notes. Either reference alone is far from the sum
    (the test fails when one is dropped)."""
    scene, params, entries = _entries()
    options = FitOptions(names=("alpha",), iterations=1, records_per_period=200,
                         estimator=estimator, members=2)  # fmt: skip
    plan = JointPlan.make(scene, params, entries, options)
    assert plan.estimator == estimator and len({p.n_steps for p in plan.plans}) == 2
    ev = JointObjective(plan, mesh=None).evaluate({"alpha": 0.1})
    singles = []
    for e, p in zip(entries, plan.plans):
        own = FitPlan.make(p.scene, p.params, e.reference, plan.plans[0].options,
                           plan.record_every)  # fmt: skip
        assert (own.n_steps, own.dt) == (p.n_steps, p.dt)
        loss, misfit, scale = own.loss()
        singles.append(own.objective(loss, misfit, scale, mesh=None).evaluate({"alpha": 0.1}))
    w = [e.weight for e in entries]
    total = sum(wr * s.value for wr, s in zip(w, singles))
    grad = sum(wr * s.grad["alpha"] for wr, s in zip(w, singles))
    assert ev.value == pytest.approx(total, rel=1e-4)
    assert ev.grad["alpha"] == pytest.approx(grad, rel=1e-4)
    for r, s in enumerate(singles):
        assert ev.spread[f"ref{r}_loss"] == pytest.approx(s.value, rel=1e-4)
        assert ev.spread[f"ref{r}_grad_alpha"] == pytest.approx(s.grad["alpha"], rel=1e-4)
        part = w[r] * s.grad["alpha"] / grad
        assert ev.spread[f"ref{r}_share"] == pytest.approx(part, rel=1e-3)
        assert abs(w[r] * s.value - total) > 0.1 * total  # one reference is not the sum
    assert sum(ev.spread[f"ref{r}_share"] for r in range(2)) == pytest.approx(1.0)


# ---- refusals, before any compute ---------------------------------------------------------


@pytest.fixture
def no_compute(monkeypatch):
    """Any run of a joint fit fails the test."""
    from sphjax import joint

    def ran(*a, **k):
        raise AssertionError("a run started before the refusal")

    monkeypatch.setattr(joint, "simulate_members", ran)
    monkeypatch.setattr(joint, "run", ran)


def _ref(path, px=(0.0,)):
    px = np.asarray(px, np.float64)
    t = np.array([0.02, 0.04])
    return Reference(path, "series", t, np.zeros((2, len(px))), px, tuple(f"{x:g}" for x in px))


def test_references_one_parameter_set_cannot_fit_are_refused_naming_them(no_compute):
    scene, params = _tank()
    scene = scene.replace(viscosity=Viscosity.CLEARY)
    oil = params.replace(rho0=900.0, mu=0.05)
    a, b = _ref("a.csv"), _ref("b.csv")
    cases = {
        "another liquid": (
            [JointReference(a, omega_ratio=1.0), JointReference(b, omega_ratio=1.1, params=oil)],
            ["references[1] (b.csv): liquid rho0 = 900 kg/m³", "references[0] (a.csv)'s rho0",
             "a shared mu fits one liquid"],
        ),
        "one frequency": (
            [JointReference(a, omega_ratio=1.0), JointReference(b, omega_ratio=1.0)],
            ["references[1] (b.csv): omega = ", "repeats references[0] (a.csv)'s",
             "its own frequency"],
        ),
        "probe the case lacks": (
            [JointReference(a, omega_ratio=1.0),
             JointReference(b, omega_ratio=1.1, probes=(0.05,))],
            ["references[1] (b.csv): probe column '0' at x = 0 m is not among its case's "
             "probes (0.05 m); add 0 to its probes"],
        ),
        "probe outside the tank": (
            [JointReference(a, omega_ratio=1.0), JointReference(_ref("c.csv", (0.5,)), 2.0)],
            ["references[1] (c.csv): probe column '0.5' at x = 0.5 m lies outside its tank"],
        ),
    }  # fmt: skip
    for name, (entries, says) in cases.items():
        with pytest.raises(ConfigError) as e:
            JointPlan.make(scene, params, entries, FitOptions(names=("mu",)))
        for words in says:
            assert words in str(e.value), (name, str(e.value))
    with pytest.raises(ConfigError, match="names=.*keep their own frequency"):
        JointPlan.make(scene, params, cases["another liquid"][0], FitOptions(names=("omega",)))
    with pytest.raises(ConfigError, match="estimator='tangent': a joint fit takes the exact"):
        JointPlan.make(scene, params, [JointReference(a, omega_ratio=1.0)],
                       FitOptions(names=("mu",), estimator="tangent"))  # fmt: skip


# ---- the command line -----------------------------------------------------------------------

CASE = ["--reference-probes", "W=0.0", "--length", "0.1", "--depth", "0.02", "--tank-height",
        "0.05", "--rows", "4", "--amplitude", "0.004", "--start", "lab-rest", "--alpha", "0.2",
        "--fit", "alpha", "--t-end", "0.06"]  # fmt: skip


def _csv(tmp_path, name, rise=1.0):
    p = tmp_path / name
    p.write_text(f"t,W\n0.02,{0.0005 * rise}\n0.04,{0.001 * rise}\n0.06,{0.0015 * rise}\n")
    return str(p)


def test_the_command_line_takes_several_references(tmp_path):
    """Repeated or comma-separated --reference PATH[@RATIO[@WEIGHT]] options, and a case
    file's list of them, which the command line's own replace."""
    from sphjax.case_file import case_of, expand, write_case
    from sphjax.cli import _parser
    from sphjax.cli_calibrate import CalibrateOptions

    parser = _parser()
    argv = ["calibrate", "--reference", "a.csv@1.0", "--reference", "b.csv@1.1@2,c.csv@0.9"]
    o = CalibrateOptions.from_args(parser.parse_args(argv))
    got = [(r.path, r.omega_ratio, r.weight) for r in o.references]
    assert got == [("a.csv", 1.0, 1.0), ("b.csv", 1.1, 2.0), ("c.csv", 0.9, 1.0)]
    assert o.joint and o.reference == "a.csv"
    assert o.runs == 3 * 2 * 4  # estimator auto: perturbation's 2 runs a member, 4 members
    one = CalibrateOptions.from_args(parser.parse_args(["calibrate", "--reference", "a.csv"]))
    assert not one.joint and one.reference == "a.csv"
    case = tmp_path / "c.toml"
    write_case(str(case), case_of(parser, "calibrate", parser.parse_args(argv)), "calibrate")
    assert 'reference = ["a.csv@1.0", "b.csv@1.1@2,c.csv@0.9"]' in case.read_text()
    back = parser.parse_args(expand(parser, ["calibrate", str(case)]))
    assert back.reference == ["a.csv@1.0", "b.csv@1.1@2,c.csv@0.9"]
    over = parser.parse_args(expand(parser, ["calibrate", str(case), "--reference", "d.csv@2"]))
    assert over.reference == ["d.csv@2"]


@pytest.mark.parametrize(
    "refs, says",
    [
        (["a.csv@x"], "--reference a.csv@x: ω/ω1 'x' is not a number; give PATH, PATH@RATIO or "
                      "PATH@RATIO@WEIGHT (e.g. --reference a.csv@1.0@2)"),
        (["a.csv@1.0@-2"], "--reference a.csv@1.0@-2: weight -2 must be finite and > 0"),
        (["a.csv@1.0", "b.csv@1.0"], "--reference b.csv@1.0: omega = "),
        (["a.csv@1.0", "b.csv@1.0"], "repeats --reference a.csv@1.0's"),
    ],
)  # fmt: skip
def test_the_command_refuses_bad_references_in_its_own_words(refs, says, tmp_path, capsys,
                                                             monkeypatch):  # fmt: skip
    from sphjax import joint
    from sphjax.cli import main

    monkeypatch.setattr(joint, "simulate_members", None)  # no run may start
    monkeypatch.chdir(tmp_path)
    for name in ("a.csv", "b.csv"):
        _csv(tmp_path, name)
    argv = ["calibrate", *CASE, "--output", str(tmp_path / "x.h5")]
    for r in refs:
        argv += ["--reference", r]
    assert main(argv) == 2
    assert says in capsys.readouterr().err


def test_a_joint_calibration_runs_end_to_end(tmp_path, capsys):
    """`sphjax calibrate` with two references (ω/ω1 = 1.0 and 1.3, weights 1 and 2) over
    two iterations: the summary names both with their losses and misfits, the joint loss
    is their weighted sum at the start and the end, every iteration prints a line per
    reference, and the output holds each reference's series and the history's per-reference
    losses and shares."""
    from sphjax.cli import main

    a, b = _csv(tmp_path, "a.csv"), _csv(tmp_path, "b.csv", rise=1.5)
    out = tmp_path / "fit.h5"
    argv = ["calibrate", *CASE, "--reference", f"{a}@1.0", "--reference", f"{b}@1.3@2",
            "--iterations", "2", "--output", str(out), "--json", "--no-figures"]  # fmt: skip
    assert main(argv) == 0
    io = capsys.readouterr()
    summary = json.loads(io.out)
    refs = summary["references"]
    assert [r["reference"] for r in refs] == [a, b] and [r["weight"] for r in refs] == [1, 2]
    assert refs[1]["omega"] == pytest.approx(1.3 * refs[0]["omega"], rel=1e-6)
    for key in ("loss_initial", "loss"):
        assert summary[key] == pytest.approx(refs[0][key] + 2 * refs[1][key], rel=1e-5)
    assert summary["loss"] < summary["loss_initial"]
    alpha = summary["fitted"]["alpha"]
    assert 0.2 * math.exp(0.2) < alpha <= 0.2 * math.exp(0.2 + 0.102) * (1 + 1e-4), alpha
    lines = io.err.splitlines()
    assert sum(f"{b}@1.3@2: loss" in line and "% of the step" in line for line in lines) == 2
    with h5py.File(out) as f:
        assert f["history/ref1_loss"].shape == (3,) and "ref0_share" in f["history"]
        assert f["references/1/elevation"].shape[1] == 1
        np.testing.assert_allclose(f["references/1/reference_values"][()][:, 0],
                                   [0.00075, 0.0015, 0.00225])  # fmt: skip
    with pytest.raises(ConfigError):
        calibrate(*_tank(), [], names=("alpha",))


# ---- a blow-up in an ensemble's runs ------------------------------------------------------


def test_a_joint_fit_leaves_a_blown_pair_out_and_goes_on(monkeypatch, tmp_path):
    """Member 1 of three starts spoilt (a particle at a non-finite position: its runs blow up
    at once, for both references): each evaluation leaves its pair out, the estimate that
    of the two pairs left (their members' estimates those of the unspoilt evaluation), and
    the fit goes on past every iteration, its history, its lines and its output saying which
    pair was left out. Beyond the share, the iteration still ends the fit."""
    import dataclasses
    import io

    import jax.numpy as jnp

    from sphjax import joint
    from sphjax.cli_calibrate import iteration_log
    from sphjax.fit_io import write_fit
    from sphjax.joint import fit_joint
    from sphjax.retry import SimulationError

    scene, params, entries = _entries()
    options = FitOptions(names=("alpha",), iterations=2, records_per_period=200,
                         estimator="perturbation", members=3)  # fmt: skip
    plan = JointPlan.make(scene, params, entries, options)
    clean = JointObjective(plan, mesh=None).evaluate({"alpha": 0.1})
    real = joint.perturbed_states

    def spoilt(*a, **k):
        s = real(*a, **k)
        return dataclasses.replace(s, x=s.x.at[1, 3].set(jnp.nan))

    monkeypatch.setattr(joint, "perturbed_states", spoilt)
    ev = JointObjective(plan, mesh=None).evaluate({"alpha": 0.1})
    assert sorted(ev.dropped) == [1] and ev.grads.shape == (2, 1)
    np.testing.assert_allclose(ev.grads, clean.grads[[0, 2]], rtol=1e-12)
    assert ev.grad["alpha"] == pytest.approx(float(clean.grads[[0, 2]].mean()), rel=1e-12)
    np.testing.assert_allclose(ev.losses, clean.losses[[0, 2, 3, 5]], rtol=1e-12)
    lines = io.StringIO()
    log = iteration_log(("alpha",), 2, True, stream=lines)
    result = fit_joint(scene, params, entries, options, log=log, mesh=None)
    assert len(result.history) == 3 and math.isfinite(result.loss)
    for entry in result.history:
        assert (entry["dropped"], entry["dropped_members"]) == (1, [1])
        assert entry["blowups"][0].startswith("blow-up: non-finite")
    assert lines.getvalue().count("1 pair left out after a blow-up (member 1)") == 2
    write_fit(tmp_path / "fit.h5", result, scene, params)
    with h5py.File(tmp_path / "fit.h5") as f:
        assert f["history/dropped"][()].tolist() == [1, 1, 1]
        assert json.loads(f["history/dropped_members"][0]) == [1]
    tight = dataclasses.replace(options, max_blown_share=0.3)
    with pytest.raises(SimulationError, match=r"iteration 0: .*1 of the 3 pairs blew up"):
        fit_joint(scene, params, entries, tight, mesh=None)


def test_the_blown_share_is_refused_in_the_options_own_words(tmp_path, capsys, monkeypatch):
    from sphjax import joint
    from sphjax.cli import main

    for bad in (1.0, -0.5, math.inf, True):
        with pytest.raises(ConfigError, match=rf"max_blown_share={bad!r} must be .*in \[0, 1\)"):
            FitOptions(max_blown_share=bad)
    monkeypatch.setattr(joint, "simulate_members", None)  # no run may start
    monkeypatch.setattr(joint, "run", None)
    a = _csv(tmp_path, "a.csv")
    argv = ["calibrate", *CASE, "--reference", f"{a}@1.0", "--max-blown-share", "1.5",
            "--output", str(tmp_path / "x.h5")]  # fmt: skip
    assert main(argv) == 2
    assert "--max-blown-share 1.5 must be in [0, 1)" in capsys.readouterr().err
