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
