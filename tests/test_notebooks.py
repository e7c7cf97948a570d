"""The notebooks run: their code cells are executed in order at a small size
(``SPHJAX_NOTEBOOK_SMALL=1``), without Jupyter (no extra dependency)."""

from __future__ import annotations

import json
import math
import os
import pathlib

import numpy as np
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"


def _run(name, tmp_path, monkeypatch):
    monkeypatch.setenv("SPHJAX_NOTEBOOK_SMALL", "1")
    monkeypatch.chdir(tmp_path)
    nb = json.loads((NOTEBOOKS / name).read_text())
    ns: dict = {"__name__": "__notebook__"}
    for i, cell in enumerate(c for c in nb["cells"] if c["cell_type"] == "code"):
        src = "".join(cell["source"])
        exec(compile(src, f"{name}[code cell {i}]", "exec"), ns)
    return ns


def test_calibrate_alpha_notebook(tmp_path, monkeypatch):
    """The α calibration notebook at small size (8 Adam iterations from α = 0.1 towards
    α* = 0.3): the fit moves α at least halfway to α* in log terms, lowers the loss tenfold,
    and draws its figure."""
    ns = _run("calibrate_alpha.ipynb", tmp_path, monkeypatch)
    fit = ns["fit"]
    start = abs(math.log(0.1 / 0.3))
    assert abs(math.log(fit.values["alpha"] / 0.3)) < 0.5 * start, fit.values
    assert fit.loss < 0.1 * fit.history[0]["loss"]
    assert os.path.getsize(tmp_path / "sphjax-out" / "calibrate_alpha.png") > 1000


def test_calibrate_interfoam_notebook(tmp_path, monkeypatch):
    """The interFoam calibration notebook at small size (H/dx = 3, 2 periods, one member, 2
    iterations): it loads the shared record, fits μ with the ensemble estimator, and draws
    its figure. At that size it shows the workflow: the losses are finite, Adam's first step
    moves ln μ by its learning rate, 0.2, against the first gradient's sign, and its second
    by at most the cosine schedule's 0.102; the fitted value is the last iterate."""
    ns = _run("calibrate_interfoam.ipynb", tmp_path, monkeypatch)
    fit, mu0 = ns["fit"], ns["mu0"]
    assert fit.estimator == "perturbation" and fit.members == 1
    assert len(fit.reference.t) == 2 and fit.reference.kind == "maxima"
    assert all(math.isfinite(e["loss"]) for e in fit.history)
    ms = [e["mu"] / mu0 for e in fit.history]
    assert len(ms) == 3 and ms[0] == pytest.approx(3.0, rel=1e-6)
    first = -math.copysign(0.2, fit.history[0]["grad_mu"])
    assert math.log(ms[1] / ms[0]) == pytest.approx(first, rel=1e-3), ms
    assert 0 < abs(math.log(ms[2] / ms[1])) <= 0.102 * (1 + 1e-3), ms
    assert fit.values["mu"] / mu0 == pytest.approx(ms[2], rel=1e-6)
    assert os.path.getsize(tmp_path / "sphjax-out" / "calibrate_interfoam.png") > 1000


def test_joint_interfoam_notebook(tmp_path, monkeypatch):
    """The joint-fit notebook at small size (H/dx = 3, 2 periods, one pair of runs per
    record, 2 iterations from m = 2): it fits μ to the two interFoam records at once, each
    record reported with its loss and share of every step (the shares summing to 1), then
    sweeps the response curve at the start, the fitted m and m e^(±s) in one batch, whose
    members are in the order the figure reads them, and draws it."""
    ns = _run("joint_interfoam.ipynb", tmp_path, monkeypatch)
    fit, mu0 = ns["fit"], ns["mu0"]
    assert [p.label for p in fit.parts] == ["interFoam 1.0", "interFoam 1.1"]
    assert all(math.isfinite(p.loss) and math.isfinite(p.loss_initial) for p in fit.parts)
    for e in fit.history[:-1]:
        assert e["ref0_share"] + e["ref1_share"] == pytest.approx(1.0, abs=1e-6), e
    assert fit.history[0]["mu"] / mu0 == pytest.approx(2.0, rel=1e-6)
    sweep, ms, ratios = ns["sweep"], ns["ms"], ns["RATIOS"]
    want_ratio = [r for r in ratios for _ in ms]
    want_mu = [m * mu0 for _ in ratios for m in ms]
    np.testing.assert_allclose(sweep.omega_ratio, want_ratio, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sweep.params.mu), want_mu, rtol=1e-5)
    assert ns["curve"].shape == (len(ratios), len(ms), 3)
    assert np.all(np.isfinite(ns["curve"]))
    assert os.path.getsize(tmp_path / "sphjax-out" / "joint_interfoam.png") > 1000


def test_tuned_liquid_damper_notebook(tmp_path, monkeypatch):
    """The damper notebook at small size (H/dx = 3, 3 periods): the damper lowers the
    structure's peak at ω = ω_s below the bare structure's, and each step of the design down
    the forward-mode gradient from a viscous liquid lowers the band's amplification J."""
    ns = _run("tuned_liquid_damper.ipynb", tmp_path, monkeypatch)
    damped, bare = ns["damped"], ns["bare"]
    assert damped[1] < 0.9 * bare[1], (damped, bare)
    js = [j for _, j in ns["history"]]
    assert all(b < a for a, b in zip(js, js[1:])), ns["history"]
    assert os.path.getsize(tmp_path / "sphjax-out" / "tuned_liquid_damper.png") > 1000
