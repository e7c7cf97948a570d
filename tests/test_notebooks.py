"""The notebooks run: their code cells are executed in order at a small size
(``SPHJAX_NOTEBOOK_SMALL=1``), without Jupyter (no extra dependency)."""

from __future__ import annotations

import json
import math
import os
import pathlib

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
    its figure. At that size it shows the workflow: the fitted value and the losses are
    finite and the fit moved μ from its start, within Adam's first two steps."""
    ns = _run("calibrate_interfoam.ipynb", tmp_path, monkeypatch)
    fit, mu0 = ns["fit"], ns["mu0"]
    assert fit.estimator == "perturbation" and fit.members == 1
    assert len(fit.reference.t) == 2 and fit.reference.kind == "maxima"
    assert all(math.isfinite(e["loss"]) for e in fit.history)
    m = fit.values["mu"] / mu0
    assert math.isfinite(m) and m != 3.0 and 3.0 * math.exp(-0.5) < m < 3.0 * math.exp(0.5)
    assert os.path.getsize(tmp_path / "sphjax-out" / "calibrate_interfoam.png") > 1000
