"""Calibration: malformed references are refused before any compute, a synthetic twin
recovers a known α, and ``sphjax calibrate`` runs end to end.

The twin and the CLI run on the smallest swaying tank (0.1 m × 0.02 m of liquid, 4 rows,
80 particles), float32, with Monaghan's artificial viscosity: a run of ~0.1 s is a few
hundred steps, so each Adam iteration costs well under a second after compilation.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes, tank
from sphjax.calibration import (
    FitOptionError,
    FitOptions,
    Reference,
    calibrate,
    gradient_note,
    load_reference,
    rerun_note,
)
from sphjax.config import ConfigError, Start, Viscosity
from sphjax.ensemble import EnsembleObjective, spread
from sphjax.probes import depth_at

FALTINSEN = str(Path(__file__).parent / "data" / "faltinsen_2000_sloshing.csv")


def _tank(alpha=0.1):
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.004, start=Start.LAB_REST
    )
    return scene.replace(viscosity=Viscosity.ARTIFICIAL), params.replace(alpha=alpha)


# ---- malformed references ----------------------------------------------------------------


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


GOOD = "t,0.0,0.05\n0.01,0.001,0.0\n0.02,0.002,0.0005\n0.03,0.001,0.0\n"

BAD_CSV = {
    "empty": ("", ["empty"]),
    "header only": ("t,0.05\n", ["no data rows"]),
    "missing t": ("time,0.05\n0.1,0.0\n0.2,0.0\n", ["missing column 't'", "'t,0.05'"]),
    "non-monotone t": ("t,0.05\n0.1,0\n0.3,0\n0.2,0\n", ["'t'", "not strictly increasing"]),
    "duplicate t": ("t,0.05\n0.1,0\n0.1,0\n", ["'t'", "not strictly increasing"]),
    "NaN": ("t,0.05\n0.1,0.001\n0.2,nan\n", ["'0.05'", "row 2", "NaN"]),
    "inf in t": ("t,0.05\n0.1,0.001\ninf,0.0\n", ["'t'", "row 2"]),
    "negative t": ("t,0.05\n-0.1,0.001\n0.2,0.0\n", ["'t'", "negative"]),
    "probe outside": ("t,0.5\n0.1,0.0\n0.2,0.0\n", ["'0.5'", "outside the tank"]),
    "unknown column": ("t,H\n0.1,0.0\n0.2,0.0\n", ["'H'", "--reference-probes H=0.05"]),
    "no probe column": ("t\n0.1\n0.2\n", ["no probe column"]),
    "ragged row": ("t,0.05\n0.1,0.0\n0.2\n", ["line 3", "every row"]),
    "text value": ("t,0.05\n0.1,0.0\n0.2,high\n", ["line 3", "non-number"]),
}


@pytest.mark.parametrize("case", sorted(BAD_CSV))
def test_malformed_csv_is_refused_naming_file_field_and_fix(tmp_path, case):
    text, words = BAD_CSV[case]
    scene, _ = _tank()
    path = _write(tmp_path, "ref.csv", text)
    with pytest.raises(ConfigError) as e:
        load_reference(path, scene=scene)
    msg = str(e.value)
    assert path in msg, msg
    for w in words:
        assert w in msg, (w, msg)


def test_missing_file_and_bad_hdf5_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_reference(str(tmp_path / "nope.csv"))
    p = tmp_path / "ref.h5"
    with h5py.File(p, "w") as f:
        f["t"] = np.array([0.1, 0.2])
        f["elevation"] = np.zeros((2, 1))
    with pytest.raises(ConfigError, match="probe_x") as e:
        load_reference(str(p))
    assert str(p) in str(e.value)
    with h5py.File(p, "w") as f:
        f["t"] = np.array([0.1, 0.2, 0.15])
        f["elevation"] = np.zeros((3, 1))
        f["probe_x"] = np.array([0.05])
    with pytest.raises(ConfigError, match="not strictly increasing"):
        load_reference(str(p))
    with h5py.File(p, "w") as f:
        f["t"] = np.array([0.1, 0.2])
        f["elevation"] = np.zeros((3, 1))
        f["probe_x"] = np.array([0.05])
    with pytest.raises(ConfigError, match="shape"):
        load_reference(str(p))


def test_good_references_load(tmp_path):
    scene, _ = _tank()
    ref = load_reference(_write(tmp_path, "ok.csv", GOOD), scene=scene)
    assert ref.kind == "series" and ref.values.shape == (3, 2)
    np.testing.assert_array_equal(ref.probe_x, [0.0, 0.05])
    m = load_reference(_write(tmp_path, "m.csv", "period,x=0.01\n0,0.002\n1,0.003\n"))
    assert m.kind == "maxima" and m.probe_x.tolist() == [0.01]
    # Faltinsen et al. (2000), J. Fluid Mech. 407, Fig. 7 (tests/data/README.md): probe
    # 0.05 m from the wall, a column named H. Digitised from a figure, it repeats three
    # times (steep segments): refused as it is, loaded once the repeats are merged.
    with pytest.raises(ConfigError, match="row 34: 2.2302 after 2.2302"):
        load_reference(FALTINSEN, probes={"H": 0.05})
    rows = np.loadtxt(FALTINSEN, delimiter=",", skiprows=1)
    t, i = np.unique(rows[:, 0], return_inverse=True)
    h = np.bincount(i, rows[:, 1]) / np.bincount(i)
    path = _write(tmp_path, "f.csv", "t,H\n" + "".join(f"{a},{b}\n" for a, b in zip(t, h)))
    f = load_reference(path, probes={"H": 0.05})
    assert f.kind == "series" and len(f.t) == 168 and f.probe_x.tolist() == [0.05]
    assert 9.8 < f.t[-1] < 10.0 and 0.05 < f.values.max() < 0.2


def test_refusals_come_before_any_compute(tmp_path, monkeypatch):
    """calibrate refuses a parameter the scene cannot fit and a reference longer than the
    run before it builds anything: neither objective is built, no step is chosen."""
    from sphjax import fit as fit_module

    def boom(*a, **k):
        raise AssertionError("compute started")

    for name in ("Objective", "EnsembleObjective"):
        monkeypatch.setattr(fit_module, name, boom)
    monkeypatch.setattr(tank, "choose_dt", boom)  # the record plan's step choice
    scene, params = _tank()
    ref = load_reference(_write(tmp_path, "ok.csv", GOOD), scene=scene)
    with pytest.raises(ConfigError, match="cannot fit 'rho0'"):
        calibrate(scene, params, ref, names=("rho0",))
    with pytest.raises(ConfigError, match="Viscosity.CLEARY"):
        calibrate(scene, params, ref, names=("mu",))
    with pytest.raises(ConfigError, match="beyond the run's t_end"):
        calibrate(scene, params, ref, t_end=0.02)
    empty = dataclasses.replace(ref, t=ref.t[:0], values=ref.values[:0])
    with pytest.raises(ConfigError, match="holds no rows"):
        calibrate(scene, params, empty)


def test_the_settings_are_refused_once_naming_field_value_and_fix(tmp_path):
    """FitOptions refuses each bad setting on construction (no case needed) with a
    FitOptionError naming the field, its value and a value to use; the same refusal worded
    with other names (as the command line words it) names its options. What the case makes
    of a setting is refused by the plan the same way (a short run: "auto" is exact)."""
    with pytest.raises(FitOptionError) as e:
        FitOptions(records_per_period=0)
    assert str(e.value) == "records_per_period=0 must be ≥ 1 (e.g. records_per_period=100)"
    assert (e.value.field, e.value.value) == ("records_per_period", 0)
    cli = lambda f, v: f"--{f.replace('_', '-')} {v}"  # noqa: E731
    assert (
        e.value.spelled(cli) == "--records-per-period 0 must be ≥ 1 (e.g. --records-per-period 100)"
    )
    with pytest.raises(FitOptionError) as e:
        FitOptions(iterations=6, average_last=7)
    assert (
        e.value.spelled(cli)
        == "--average-last 7 must be from 0 to --iterations 6 (e.g. --average-last 2)"
    )
    with pytest.raises(FitOptionError) as e:
        FitOptions(ensemble_loss="mean", estimator="tangent")
    assert str(e.value) == ("ensemble_loss='mean' needs the perturbation estimator, not "
                            "estimator='tangent': give estimator='perturbation'")  # fmt: skip
    for bad, says in [
        (dict(names=("rho0",)), "cannot fit 'rho0'"),
        (dict(names=()), "name a parameter to fit"),
        (dict(iterations=-1), "iterations=-1 must be ≥ 0"),
        (dict(iterations=1.5), "iterations=1.5 must be an int ≥ 0"),
        (dict(learning_rate=math.inf), "learning_rate=inf must be finite and > 0"),
        (dict(sigma=2.0), "sigma=2.0 must be in (0, 1]"),
        (dict(mode="sideways"), "mode='sideways' must be one of 'auto', 'reverse'"),
        (dict(t_end=0.0), "t_end=0.0 must be finite and > 0 [s] (e.g. t_end=2)"),
    ]:
        with pytest.raises(ConfigError, match=re.escape(says)):
            FitOptions(**bad)
    assert FitOptions(names=["mu"], iterations=0).names == ("mu",)  # 0: evaluate only
    scene, params = _tank()
    ref = load_reference(_write(tmp_path, "ok.csv", GOOD), scene=scene)
    with pytest.raises(FitOptionError) as e:
        calibrate(scene, params, ref, ensemble_loss="mean")
    assert str(e.value).startswith("ensemble_loss='mean' needs an ensemble, not estimator='exact'")
    assert e.value.spelled(cli).endswith("give --estimator perturbation")
    given = inspect.signature(calibrate).parameters  # calibrate's defaults are the settings'
    for f in dataclasses.fields(FitOptions):
        assert given[f.name].default == f.default, f.name


# ---- the synthetic twin ------------------------------------------------------------------

ALPHA_TRUE = 0.3
T_END = 0.05  # s: an eighth of the sway period 2π/ω ≈ 0.40 s; the lab-rest start hits the walls


def _twin_reference(scene, params):
    """The reference: the same case at α* recorded every 10 steps at the wall and mid-tank."""
    px = np.array([0.0, 0.05])

    def observe(sc, p, s):
        return {"depth": depth_at(sc, s.x, px.astype(s.x.dtype))}

    res = sj.run(
        scene,
        params.replace(alpha=ALPHA_TRUE),
        t_end=T_END,
        observe=observe,
        record_every=10,
        dt_factor=0.9,
    )
    return Reference(
        "<twin α=0.3>", "series", res.records["t"], res.records["depth"] - 0.02, px, ("0", "0.05")
    )


def test_twin_recovers_alpha_within_one_percent():
    """Reference from α* = 0.3, start at α = 0.1 (3× off): Adam on log α (the defaults:
    learning rate 0.2, cosine decay, b1 = 0.5, loss normalised by the reference's mean
    square; forward-mode gradients) recovers α* within 1 % in 30 iterations (measured:
    0.2996, 0.13 % off). The twin's minimum is at α* up to the reference's own Δt and record
    times (the loss floor, 3e-4 of the start); 1 % tests the optimiser and the gradient."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    fit = calibrate(scene, params, ref, names=("alpha",), iterations=30, records_per_period=200)
    alpha = fit.values["alpha"]
    assert abs(alpha / ALPHA_TRUE - 1) < 0.01, (alpha, [e["alpha"] for e in fit.history])
    assert fit.history[-1]["loss"] < 1e-2 * fit.history[0]["loss"]


def test_twin_recovers_alpha_with_the_ensemble_perturbation_estimator():
    """The same twin fitted as whole records are (estimator="perturbation": the loss
    averaged over 2 starts perturbed by 1e-3 dx, each run at α·e^(±0.1)): the reference's
    start is none of the members', so it is a statistical twin. Recovers α* within 3 % in
    20 iterations (measured: 0.2972, 0.9 % off)."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    fit = calibrate(scene, params, ref, names=("alpha",), iterations=20, records_per_period=200,
                    estimator="perturbation", members=2)  # fmt: skip
    alpha = fit.values["alpha"]
    assert fit.estimator == "perturbation" and fit.members == 2
    assert abs(alpha / ALPHA_TRUE - 1) < 0.03, (alpha, [e["alpha"] for e in fit.history])
    assert fit.history[-1]["loss"] < 0.1 * fit.history[0]["loss"]


def test_zero_iterations_evaluate_the_start_without_a_gradient(monkeypatch):
    """iterations=0 fits nothing: the values stay, the loss is the ensemble's at the start
    (the members' forward runs at θ: what a fit that does not move reports at its end; its
    iterations report the mean over the θ·e^(±σ) runs instead), and no gradient is taken."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    kw = dict(names=("alpha",), records_per_period=200, estimator="perturbation", members=2)
    one = calibrate(scene, params, ref, iterations=1, learning_rate=1e-9, **kw)
    plain = EnsembleObjective.evaluate

    def no_gradient(self, values=None, gradient=True):
        assert not gradient, "a gradient was taken"
        return plain(self, values, gradient)

    monkeypatch.setattr(EnsembleObjective, "evaluate", no_gradient)
    zero = calibrate(scene, params, ref, iterations=0, **kw)
    assert zero.values == zero.initial and len(zero.history) == 1
    np.testing.assert_allclose(zero.loss, one.loss, rtol=1e-6)
    np.testing.assert_allclose(zero.rms, one.rms, rtol=1e-6)
    assert zero.rms > 0 and np.all(np.isfinite(zero.fitted))


def _fit_with_a_rerun(monkeypatch, with_gradient, iterations, once=False):
    """A tiny ensemble fit of α whose evaluations (those ``with_gradient``, or the forward
    ones) count one re-run of 100 steps after a neighbour-list overflow on each call (on its
    first only, with ``once``), as an overflow in a chunk of 100 steps would."""
    plain = EnsembleObjective.evaluate
    calls = []

    def overflowing(self, values=None, gradient=True):
        ev = plain(self, values, gradient)
        if gradient == with_gradient and not (once and calls):
            calls.append(1)  # one chunk of 100 steps advanced again
            ev = dataclasses.replace(ev, reruns=ev.reruns + 1, rerun_steps=100)
        return ev

    monkeypatch.setattr(EnsembleObjective, "evaluate", overflowing)
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    return calibrate(scene, params, ref, names=("alpha",), iterations=iterations,
                     records_per_period=200, estimator="perturbation", members=1)  # fmt: skip


def test_a_run_that_blows_up_in_a_gradient_names_the_iteration_and_keeps_its_cause(
    monkeypatch, tmp_path
):
    """A gradient's run that blows up (the objective's :class:`sphjax.SimulationError`, which
    names its step, member and particle) stops the fit with the iteration, the parameters and
    what to change, its cause kept, and the checkpoint named that holds the iterations before
    it."""
    plain = EnsembleObjective.evaluate
    calls = []

    def second_blows_up(self, values=None, gradient=True):
        calls.append(gradient)
        if calls.count(True) == 2 and gradient:
            raise sj.SimulationError("blow-up: non-finite velocity between steps 40 and 60")
        return plain(self, values, gradient)

    monkeypatch.setattr(EnsembleObjective, "evaluate", second_blows_up)
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    ck = tmp_path / "fit.json"
    with pytest.raises(sj.SimulationError) as e:
        calibrate(scene, params, ref, names=("alpha",), iterations=3, records_per_period=200,
                  estimator="perturbation", members=1, checkpoint=ck)  # fmt: skip
    message = str(e.value)
    assert message.startswith("iteration 1: a run of the gradient at {'alpha': ")
    assert "non-finite velocity between steps 40 and 60" in message
    assert "learning rate" in message and f"{ck} keeps the iterations" in message
    assert json.loads(ck.read_text())["history"][0]["iteration"] == 0


def test_an_ensemble_fit_leaves_a_blown_pair_out_and_goes_on(monkeypatch):
    """Member 1 of three starts spoilt (a particle at a non-finite position: its runs blow up
    at once): every iteration leaves its pair out and the fit goes on, each entry saying
    which (its loss and standard error those of the four runs left); the fitted series and
    misfit are the members' left."""
    import jax.numpy as jnp

    from sphjax import ensemble

    real = ensemble.perturbed_states

    def spoilt(*a, **k):
        s = real(*a, **k)
        return dataclasses.replace(s, x=s.x.at[1, 3].set(jnp.nan))

    monkeypatch.setattr(ensemble, "perturbed_states", spoilt)
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    fit = calibrate(scene, params.replace(alpha=0.2), ref, names=("alpha",), iterations=2,
                    records_per_period=200, estimator="perturbation", members=3)  # fmt: skip
    assert len(fit.history) == 3 and fit.members == 2
    assert all((e["dropped"], e["dropped_members"]) == (1, [1]) for e in fit.history)
    e = fit.history[0]
    assert len(e["run_losses"]) == 4 and e["grad_alpha_se"] > 0
    np.testing.assert_allclose(np.mean(e["run_losses"]), e["loss"], rtol=1e-6)
    assert math.isfinite(fit.rms) and np.isfinite(fit.fitted).all()


def test_an_iteration_whose_runs_were_rerun_after_an_overflow_says_so(monkeypatch):
    """The history entry of an iteration whose gradient call re-ran after a neighbour-list
    overflow counts the re-runs (what made that iteration cost more); the others say
    nothing."""
    fit = _fit_with_a_rerun(monkeypatch, True, iterations=2, once=True)
    assert fit.history[0]["reruns"] == 1
    assert "reruns" not in fit.history[1] and "reruns" not in fit.history[2]
    # each entry counts the list rebuilds of the runs that gave its loss, the final one too
    assert all(isinstance(e["rebuilds"], int) for e in fit.history)
    assert fit.history[0]["rerun_steps"] == 100
    assert rerun_note(fit.history[0]) == ", 1 re-run after a list overflow (100 steps)"
    assert rerun_note(fit.history[1]) == ""


def test_a_fit_of_no_iteration_counts_its_runs_rerun_after_an_overflow(monkeypatch):
    """With no iteration the start's runs are the final ones: the final entry counts their
    re-runs after a list overflow (what made a scan's run cost twice its neighbours')."""
    fit = _fit_with_a_rerun(monkeypatch, False, iterations=0)
    assert fit.history[-1]["reruns"] == 1 and fit.history[-1]["rerun_steps"] == 100


def test_an_ensemble_iteration_keeps_its_runs_losses_and_the_estimates_standard_error():
    """Each ensemble iteration keeps the losses of its 2M runs (θ·e^(σξ) first; their mean is
    the entry's loss) and the members' standard error of the gradient: with two members
    the per-pair estimates (L⁺ − L⁻)ξ/2σθ are the estimate ± its standard error, so the two
    pair differences of ``run_losses`` give back both. One member has no standard error."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    sigma = 0.1
    kw = dict(names=("alpha",), iterations=1, records_per_period=200, estimator="perturbation")
    fit = calibrate(scene, params.replace(alpha=0.2), ref, members=2, sigma=sigma, **kw)
    e = fit.history[0]
    runs = np.asarray(e["run_losses"])
    assert runs.shape == (4,)
    np.testing.assert_allclose(runs.mean(), e["loss"], rtol=1e-6)
    pairs = np.abs(runs[:2] - runs[2:]) / (2 * sigma * e["alpha"])  # |per-pair estimates|
    g, se = e["grad_alpha"], e["grad_alpha_se"]
    np.testing.assert_allclose(np.sort(pairs), np.sort(np.abs([g - se, g + se])), rtol=1e-4)
    assert se > 0 and "run_losses" not in fit.history[-1]  # the final entry took no gradient
    note = gradient_note(e, ("alpha",))
    assert note == f", dL/dln alpha = {g * e['alpha']:.3g} ± {se * e['alpha']:.2g}"
    assert gradient_note(fit.history[-1], ("alpha",)) == ""
    # one member: its standard error is NaN (sphjax.ensemble.standard_error), left out
    one = spread(runs[::2], np.array([[g]]), np.array([[0.22], [0.18]]), ("alpha",))
    assert one == {"run_losses": runs[::2].tolist()}
    bare = {k: v for k, v in e.items() if k != "grad_alpha_se"}
    assert gradient_note(bare, ("alpha",)) == f", dL/dln alpha = {g * e['alpha']:.3g}"


def test_average_last_fits_the_geometric_mean_of_the_last_iterates():
    """average_last=3 over 4 iterations: the fitted α is the geometric mean of the iterates
    after updates 2, 3 and 4 (history holds each iteration's α before its update; ``last``
    the one after the fourth), and the final loss is measured there, not at the last
    iterate. average_last beyond the iterations is refused before any compute."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    kw = dict(names=("alpha",), iterations=4, records_per_period=200)
    fit = calibrate(scene, params, ref, average_last=3, **kw)
    path = [e["alpha"] for e in fit.history[:-1]] + [fit.last["alpha"]]  # θ_0 … θ_4
    assert fit.averaged == 3 and len(path) == 5 and path[-1] != path[-2]
    mean = math.exp(np.mean(np.log(path[2:])))
    np.testing.assert_allclose(fit.values["alpha"], mean, rtol=1e-9)
    assert fit.history[-1]["alpha"] == fit.values["alpha"] and fit.history[-1]["averaged"] == 3
    assert abs(fit.values["alpha"] - fit.last["alpha"]) > 1e-3 * fit.last["alpha"]
    plain = calibrate(scene, params, ref, **kw)  # the default: the last iterate
    assert plain.averaged == 1 and plain.values == plain.last == fit.last
    assert fit.loss != plain.loss
    with pytest.raises(ConfigError, match="average_last=5 must be from 0 to iterations=4"):
        calibrate(scene, params, ref, average_last=5, **kw)


def test_an_interrupted_fit_resumes_from_its_checkpoint_to_the_same_end(tmp_path):
    """A fit stopped after its second iteration (its log raises) and resumed from the
    checkpoint ends where the uninterrupted fit ends: the same α and history, bit for bit
    (θ and Adam's moments are kept exactly). A resume with another learning rate is refused
    naming it."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    kw = dict(names=("alpha",), iterations=4, records_per_period=200)
    whole = calibrate(scene, params, ref, **kw)
    ck = tmp_path / "fit-checkpoint.json"

    class Stop(Exception):
        pass

    def stop_at_1(entry):
        if entry["iteration"] == 1:
            raise Stop

    with pytest.raises(Stop):
        calibrate(scene, params, ref, checkpoint=ck, log=stop_at_1, **kw)
    assert len(json.loads(ck.read_text())["history"]) == 2
    seen = []
    resumed = calibrate(scene, params, ref, checkpoint=ck, resume=True, log=seen.append, **kw)
    assert [e["iteration"] for e in seen] == [2, 3, 4]  # only the iterations it ran, and the end
    assert resumed.values == whole.values and resumed.loss == whole.loss
    assert [(e["loss"], e["alpha"]) for e in resumed.history] == [
        (e["loss"], e["alpha"]) for e in whole.history
    ]
    np.testing.assert_allclose(resumed.first, whole.first, rtol=1e-6, atol=1e-9)
    with pytest.raises(ConfigError, match="learning_rate: 0.2 there, 0.1 here"):
        calibrate(scene, params, ref, checkpoint=ck, resume=True,
                  **dict(kw, learning_rate=0.1))  # fmt: skip
    with pytest.raises(ConfigError, match="no fit checkpoint"):
        calibrate(scene, params, ref, checkpoint=tmp_path / "none.json", resume=True, **kw)


def test_a_resumed_ensemble_fit_skips_the_start_runs_and_keeps_the_enlarged_list(
    tmp_path, monkeypatch
):
    """An ensemble fit resumed from its checkpoint does not run the members at the start
    again (the checkpoint keeps the first member's series there), starts from the list
    sizes its earlier part left (an overflow there is not met again), and ends as the
    uninterrupted fit (to rounding: the list is wider). A checkpoint without them (written
    by an earlier sphjax) runs the start again and ends the same."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    kw = dict(names=("alpha",), iterations=3, records_per_period=200, estimator="perturbation",
              members=1)  # fmt: skip
    calls, widths = [], []  # the forward evaluations; the list widths of the gradients'
    plain = EnsembleObjective.evaluate

    def counted(self, v=None, gradient=True):
        (widths.append(self.first_list().width) if gradient else calls.append(1))
        return plain(self, v, gradient)

    monkeypatch.setattr(EnsembleObjective, "evaluate", counted)
    whole = calibrate(scene, params, ref, **kw)
    assert len(calls) == 2  # the start, and the end

    class Stop(Exception):
        pass

    def stop_at_0(entry):
        if entry["iteration"] == 0:
            raise Stop

    ck = tmp_path / "fit-checkpoint.json"
    with pytest.raises(Stop):
        calibrate(scene, params, ref, checkpoint=ck, log=stop_at_0, **kw)
    data = json.loads(ck.read_text())
    width = data["lists"]["width"]
    data["lists"]["width"] = width + 8  # as if the earlier part had overflowed and grown it
    ck.write_text(json.dumps(data))
    calls.clear()
    widths.clear()
    resumed = calibrate(scene, params, ref, checkpoint=ck, resume=True, **kw)
    assert len(calls) == 1 and set(widths) == {width + 8}  # no start runs; the kept list
    # the same fit, to the rounding of sums over a wider list's padded slots
    np.testing.assert_allclose(resumed.values["alpha"], whole.values["alpha"], rtol=1e-6)
    np.testing.assert_allclose(resumed.loss, whole.loss, rtol=1e-5)
    np.testing.assert_allclose(resumed.first, whole.first, rtol=1e-6, atol=1e-9)
    for field in ("first", "lists"):
        data.pop(field)
    ck.write_text(json.dumps(data))
    calls.clear()
    older = calibrate(scene, params, ref, checkpoint=ck, resume=True, **kw)
    assert len(calls) == 2 and older.values == whole.values
    np.testing.assert_allclose(older.first, whole.first, rtol=1e-6, atol=1e-9)


def test_a_parameter_the_record_does_not_determine_is_reported():
    """The first iterations of two fits of m = μ/μ_liquid to the interFoam maxima at H/dx = 3
    (`benchmarks/studies/calibration_studies.py interfoam`, logged: loss and ∂L/∂ln m). Oil, rezoned
    every 0.1 s: ∂L/∂ln m ≈ 2·10⁻⁴ on a loss of 0.73, so doubling μ moves the loss by 0.02 %
    and m only drifts at Adam's step (1 → 0.45 with the loss flat to 4 digits): reported.
    Glycerine: |∂L/∂ln m| up to 0.40 on a loss ≤ 0.09: determined, not reported."""
    from sphjax.calibration import undetermined

    def history(rows):
        return [dict(iteration=i, loss=loss, mu=m, grad_mu=g / m) for i, (m, loss, g) in
                enumerate(rows)]  # fmt: skip

    oil = history([(1.0, 0.73049, 2.29e-4), (0.8187, 0.73045, 1.89e-4),
                   (0.6783, 0.73042, 1.57e-4), (0.5752, 0.73039, 1.34e-4),
                   (0.5022, 0.73037, 1.17e-4), (0.4522, 0.73036, 1.05e-4)])  # fmt: skip
    glycerine = history([(1.0, 0.0476, 0.0630), (0.8187, 0.0894, -0.403),
                         (0.9711, 0.0490, 0.0521), (1.0341, 0.0588, -0.0855),
                         (1.1127, 0.0454, 0.108), (1.0957, 0.0591, 0.0945)])  # fmt: skip
    (w,) = undetermined(oil + [dict(iteration=6, loss=0.73036, mu=0.41)], ("mu",))
    assert "mu is not determined" in w and "0.022 %" in w and "1 → 0.41" in w, w
    assert "finer resolution (--rows)" in w
    assert undetermined(glycerine, ("mu",)) == ()
    assert undetermined([dict(iteration=0, loss=0.5, mu=1.0)], ("mu",)) == ()  # no gradient


def test_members_that_were_one_run_are_reported():
    """A fit whose members' starts are one (scale 0), so that at every parameter value they
    give one loss, as the rezoned oil runs at H/dx = 12 did at m = 5.4 (0.0316159 and
    0.0316160 from different starts), warns that its standard errors are zero from those runs
    and say nothing of the estimate's error; a fit whose members differ says nothing of it."""
    scene, params = _tank(alpha=0.1)
    ref = _twin_reference(scene, params)
    kw = dict(names=("alpha",), iterations=2, records_per_period=200,
              estimator="perturbation", members=2)  # fmt: skip
    one = calibrate(scene, params, ref, scale=0.0, **kw)
    assert [len(e["agreeing"]) for e in one.history[:2]] == [2, 2]
    (w,) = [w for w in one.warnings if "forgot their starts" in w]
    assert w.startswith("at 4 of the fit's parameter values (iteration 0: alpha = "), w
    assert "the loss there does not depend on the start" in w and "(grad_*_se) are zero" in w
    assert "(the members gave one loss at alpha = " in gradient_note(one.history[0], ("alpha",))
    apart = calibrate(scene, params, ref, **kw)
    assert not any("agreeing" in e for e in apart.history)
    assert not any("forgot their starts" in w for w in apart.warnings)


# ---- the CLI -----------------------------------------------------------------------------


def test_cli_calibrate_end_to_end(tmp_path, capsys):
    """`sphjax calibrate` at tiny size against the Faltinsen-format CSV layout: writes the
    fit file and the figure and prints a --json summary. At α = 0.2 the run overshoots the
    reference (measured ∂L/∂ln α = −0.35), so Adam raises α: its first step is the learning
    rate, 0.2 in ln α, and its second at most the cosine schedule's 0.102. The summary's
    losses are the relative squared misfit Σ(η − W)²/ΣW² of the written records (the
    fitted run's and the initial one's) at the reference times, and its rms the misfit's
    root mean square."""
    from sphjax.cli import main

    ref = _write(tmp_path, "ref.csv", "t,W\n0.02,0.0005\n0.04,0.001\n0.06,0.0015\n")
    out = tmp_path / "fit.h5"
    argv = [
        "calibrate",
        "--reference",
        ref,
        "--reference-probes",
        "W=0.0",
        "--length",
        "0.1",
        "--depth",
        "0.02",
        "--tank-height",
        "0.05",
        "--rows",
        "4",
        "--amplitude",
        "0.004",
        "--start",
        "lab-rest",
        "--alpha",
        "0.2",
        "--fit",
        "alpha",
        "--iterations",
        "2",
        "--t-end",
        "0.06",
        "--output",
        str(out),
        "--json",
    ]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["iterations"] == 2 and summary["output"] == str(out)
    alpha = summary["fitted"]["alpha"]
    assert summary["initial"]["alpha"] == pytest.approx(0.2, rel=1e-6)
    assert 0.2 * math.exp(0.2) < alpha <= 0.2 * math.exp(0.2 + 0.102) * (1 + 1e-4), alpha
    assert summary["loss"] < summary["loss_initial"]
    assert (tmp_path / "fit.png").stat().st_size > 1000
    assert not (tmp_path / "fit-checkpoint.json").exists()  # written, then removed at the end
    with h5py.File(out) as f:
        assert f.attrs["kind"] == "calibration"
        assert f["history/loss"].shape == (3,)
        assert f["records/elevation"].shape[1] == 1
        assert float(f["params/alpha"][()]) == pytest.approx(alpha)
        history = {k: f[f"history/{k}"][()] for k in ("alpha", "loss", "grad_alpha")}
        t, eta = f["records/t"][()], f["records/elevation"][()][:, 0]
        eta0 = f["records/elevation_initial"][()][:, 0]
    assert history["alpha"][0] == pytest.approx(0.2) and history["alpha"][-1] == pytest.approx(
        alpha
    )
    assert history["grad_alpha"][0] < 0
    assert math.log(history["alpha"][1] / 0.2) == pytest.approx(0.2, rel=1e-3)
    w = np.asarray([0.0005, 0.001, 0.0015])
    at = [int(np.argmin(np.abs(t - tr))) for tr in (0.02, 0.04, 0.06)]
    np.testing.assert_allclose(t[at], [0.02, 0.04, 0.06], rtol=1e-6)
    misfit, misfit0 = eta[at] - w, eta0[at] - w
    assert summary["loss"] == pytest.approx(np.sum(misfit**2) / np.sum(w**2), rel=1e-4)
    assert summary["loss_initial"] == pytest.approx(np.sum(misfit0**2) / np.sum(w**2), rel=1e-4)
    assert list(history["loss"][[0, -1]]) == pytest.approx(
        [summary["loss_initial"], summary["loss"]]
    )
    assert summary["rms_m"] == pytest.approx(np.sqrt(np.mean(misfit**2)), rel=1e-4)


def test_cli_refuses_malformed_reference(tmp_path, capsys):
    from sphjax.cli import main

    ref = _write(tmp_path, "bad.csv", "t,0.05\n0.1,0\n0.05,0\n")
    assert main(["calibrate", "--reference", ref, "--alpha", "0.1"]) == 2
    err = capsys.readouterr().err
    assert ref in err and "not strictly increasing" in err
