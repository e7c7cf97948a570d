"""ParaView output: `sphjax run --vtk` and `sphjax export`, read back with meshio."""

import os
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from sphjax.cli import main
from sphjax.eos import pressure_over_rho0
from sphjax.io import read_result, write_result

meshio = pytest.importorskip("meshio")

TINY = ["run", "--rows", "3", "--periods", "0.2", "--snapshots", "3", "--no-figures"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    d = tmp_path_factory.mktemp("vtk")
    out = d / "tank.h5"
    assert main([*TINY, "--output", str(out), "--vtk"]) == 0
    return out


def _collection(pvd):
    root = ET.parse(pvd).getroot()
    return [(float(e.get("timestep")), e.get("file")) for e in root.iter("DataSet")]


def _check_against_hdf5(h5, pvd):
    res = read_result(h5)
    snaps, params = res["snapshots"], res["params"]
    rows = _collection(pvd)
    assert [t for t, _ in rows] == [float(t) for t in snaps["t"]]
    rho0, c_s = float(params["rho0"]), float(params["c_s"])
    for k, (_, name) in enumerate(rows):
        m = meshio.read(os.path.join(os.path.dirname(pvd), name))
        x, v, delta = snaps["x"][k], snaps["v"][k], snaps["delta"][k]
        n = x.shape[0]
        np.testing.assert_array_equal(m.points[:, :2], x)
        np.testing.assert_array_equal(m.points[:, 2], 0.0)
        assert [c.type for c in m.cells] == ["vertex"] and len(m.cells[0].data) == n
        pd = {
            k: (a[:, 0] if a.ndim == 2 and a.shape[1] == 1 else a) for k, a in m.point_data.items()
        }
        np.testing.assert_array_equal(pd["velocity"][:, :2], v)
        np.testing.assert_array_equal(pd["vorticity"], snaps["vort"][k])
        np.testing.assert_allclose(pd["density"], rho0 * (1 + delta.astype(np.float64)), rtol=1e-6)
        p = rho0 * np.asarray(pressure_over_rho0(delta, c_s), np.float64)
        np.testing.assert_allclose(pd["pressure"], p, rtol=1e-4, atol=1e-3 * np.abs(p).max())
        assert np.abs(p).max() > 0  # the comparison is not between two zero fields


def test_run_vtk_writes_the_snapshots_beside_the_result(result):
    pvd = result.with_suffix(".pvd")
    assert pvd.exists() and len(_collection(pvd)) == 3
    _check_against_hdf5(result, str(pvd))


def test_export_of_an_existing_result_into_another_directory(result, tmp_path, capsys):
    assert main(["export", str(result), "--out", str(tmp_path / "pv")]) == 0
    assert "3 snapshots" in capsys.readouterr().out
    pvd = tmp_path / "pv" / "tank.pvd"
    _check_against_hdf5(result, str(pvd))
    assert not [f for f in os.listdir(tmp_path / "pv" / "tank-vtk") if f.startswith(".tmp")]


def _error(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sphjax: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_bad_inputs_are_refused_in_one_line(tmp_path, capsys):
    assert "no such file" in _error(capsys, ["export", str(tmp_path / "none.h5")])
    (tmp_path / "text.h5").write_text("not hdf5")
    assert "not an HDF5 file" in _error(capsys, ["export", str(tmp_path / "text.h5")])
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format_version"] = 999
    assert "format version 999" in _error(capsys, ["export", str(tmp_path / "other.h5")])
    with h5py.File(tmp_path / "ck.h5", "w") as f:
        f.attrs["kind"] = "checkpoint"
    err = _error(capsys, ["export", str(tmp_path / "ck.h5")])
    assert "checkpoint file, not a run result" in err


def test_a_result_without_snapshots_is_refused_with_the_option_to_add(result, tmp_path, capsys):
    from sphjax import scenes

    scene, params = scenes.sloshing_tank(rows=3)
    empty = tmp_path / "empty.h5"
    write_result(empty, scene, params, records={"t": np.zeros(1)})
    assert "--snapshots" in _error(capsys, ["export", str(empty)])
    res = read_result(result)
    snaps = {k: v for k, v in res["snapshots"].items() if k != "vort"}
    partial = tmp_path / "partial.h5"
    write_result(partial, scene, params, records=res["records"], snapshots=snaps)
    assert "lack vort" in _error(capsys, ["export", str(partial)])
