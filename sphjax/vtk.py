"""ParaView output: the snapshots of a run as VTK XML unstructured grids, one ``.vtu`` per
snapshot (one vertex cell per particle) and a ``.pvd`` collection that gives their times.

The files are written here, without a VTK library: every array is raw little-endian binary,
base64-encoded inline, preceded by its byte count (``header_type="UInt64"``, no compression).
Point data: ``velocity`` [m/s] (3 components, z = 0), ``pressure`` [Pa] (Tait, eq. 6),
``density`` [kg/m³] and ``vorticity`` [1/s]; the points are the particle positions [m]
(z = 0). Each file is written to a temporary name and renamed, the collection last, so that
an interrupted export never leaves a collection that names a missing or partial file.
"""

from __future__ import annotations

import base64
import contextlib
import os
from xml.sax.saxutils import quoteattr

import h5py
import jax
import numpy as np

from .config import ConfigError
from .eos import pressure_over_rho0
from .io import atomic_path, read_result

__all__ = ["SNAPSHOT_FIELDS", "load_run", "point_data", "write_vtu", "write_pvd", "export_result"]

# What a run's snapshots must hold for an export.
SNAPSHOT_FIELDS = ("t", "x", "v", "delta", "vort")

_VTK_VERTEX = 1
_TYPE_NAMES = {
    np.dtype("<f4"): "Float32",
    np.dtype("<f8"): "Float64",
    np.dtype("<i4"): "Int32",
    np.dtype("<i8"): "Int64",
    np.dtype("u1"): "UInt8",
}


def _data_array(name: str, a: np.ndarray) -> str:
    a = np.asarray(a)
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    if a.dtype not in _TYPE_NAMES:
        raise TypeError(f"array {name}: dtype {a.dtype} has no VTK type here")
    raw = np.ascontiguousarray(a).tobytes()
    payload = base64.b64encode(np.uint64(len(raw)).astype("<u8").tobytes() + raw).decode()
    comps = a.shape[1] if a.ndim == 2 else 1
    return (
        f'<DataArray type="{_TYPE_NAMES[a.dtype]}" Name={quoteattr(name)} '
        f'NumberOfComponents="{comps}" format="binary">{payload}</DataArray>'
    )


def _pad3(a: np.ndarray) -> np.ndarray:
    """[n, 2] → [n, 3] with z = 0 (VTK points and vectors have three components)."""
    a = np.asarray(a)
    return np.concatenate([a, np.zeros((a.shape[0], 1), a.dtype)], axis=1)


@contextlib.contextmanager
def _atomic_text(path):
    with atomic_path(path, os.path.splitext(path)[1]) as tmp, open(tmp, "w", encoding="utf-8") as f:
        yield f


def write_vtu(path, x, fields: dict) -> None:
    """One unstructured grid of ``len(x)`` vertex cells at the positions ``x`` [n, 2];
    ``fields``: name → [n] or [n, 2] (padded to 3 components) point data. Atomic."""
    x = np.asarray(x)
    n = x.shape[0]
    parts = [
        '<?xml version="1.0"?>\n',
        '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" '
        'header_type="UInt64">\n<UnstructuredGrid>\n',
        f'<Piece NumberOfPoints="{n}" NumberOfCells="{n}">\n<PointData>\n',
    ]
    for name, a in fields.items():
        a = np.asarray(a)
        if a.shape[0] != n:
            raise ValueError(f"field {name}: {a.shape[0]} values for {n} particles")
        parts.append(_data_array(name, _pad3(a) if a.ndim == 2 and a.shape[1] == 2 else a))
        parts.append("\n")
    parts += [
        "</PointData>\n<Points>\n",
        _data_array("Points", _pad3(x)),
        "\n</Points>\n<Cells>\n",
        _data_array("connectivity", np.arange(n, dtype="<i8")),
        "\n",
        _data_array("offsets", np.arange(1, n + 1, dtype="<i8")),
        "\n",
        _data_array("types", np.full(n, _VTK_VERTEX, dtype="u1")),
        "\n</Cells>\n</Piece>\n</UnstructuredGrid>\n</VTKFile>\n",
    ]
    with _atomic_text(path) as f:
        f.write("".join(parts))


def write_pvd(path, files, times) -> None:
    """A ParaView collection: ``files`` (paths relative to the ``.pvd``) at ``times`` [s]."""
    rows = "".join(
        f'<DataSet timestep="{float(t)!r}" group="" part="0" file={quoteattr(f)}/>\n'
        for f, t in zip(files, times, strict=True)
    )
    with _atomic_text(path) as f:
        f.write(
            '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" '
            f'byte_order="LittleEndian">\n<Collection>\n{rows}</Collection>\n</VTKFile>\n'
        )


def point_data(snaps: dict, params: dict, k: int) -> dict:
    """The point data of snapshot ``k``: velocity, pressure (eq. 6), density, vorticity."""
    delta = np.asarray(snaps["delta"][k])
    rho0 = float(np.asarray(params["rho0"]))
    with jax.enable_x64(True):
        p = rho0 * np.asarray(pressure_over_rho0(delta.astype(np.float64), params["c_s"]))
    return {
        "velocity": np.asarray(snaps["v"][k]),
        "pressure": p.astype(delta.dtype),
        "density": (rho0 * (1.0 + delta.astype(np.float64))).astype(delta.dtype),
        "vorticity": np.asarray(snaps["vort"][k]),
    }


def load_run(path) -> dict:
    """A run result's snapshots and parameters, or a ConfigError that names what is wrong."""
    if not os.path.exists(path):
        raise ConfigError(f"{path}: no such file (give the .h5 that `sphjax run` wrote)")
    try:
        with h5py.File(path, "r") as f:
            kind = f.attrs.get("kind")
    except OSError:
        raise ConfigError(
            f"{path}: not an HDF5 file (give the .h5 that `sphjax run` wrote)"
        ) from None
    if kind is not None:
        raise ConfigError(
            f"{path}: a sphjax {kind} file, not a run result; export a file written by "
            "`sphjax run` (its --output)"
        )
    try:
        res = read_result(path)
    except (ValueError, KeyError) as e:
        raise ConfigError(
            f"{path}: not a sphjax run result ({e}); give a `sphjax run` output"
        ) from None
    snaps = res["snapshots"]
    missing = [k for k in SNAPSHOT_FIELDS if k not in snaps]
    if not snaps or "t" not in snaps or len(snaps["t"]) == 0:
        raise ConfigError(f"{path}: no snapshots; rerun with `sphjax run --snapshots N` (N ≥ 1)")
    if missing:
        raise ConfigError(
            f"{path}: snapshots lack {', '.join(missing)}; rewrite it with this sphjax's "
            "`sphjax run`"
        )
    if np.asarray(snaps["x"]).ndim != 3:
        raise ConfigError(
            f"{path}: snapshots x of shape {np.asarray(snaps['x']).shape}, a run's are "
            "[snapshots, particles, 2]; export a single run"
        )
    for k in ("rho0", "c_s"):
        if k not in res["params"]:
            raise ConfigError(f"{path}: params lack {k}; give a `sphjax run` output")
    return res


def export_result(path, out_dir=None) -> list[str]:
    """Write the snapshots of the run result ``path`` for ParaView: ``OUT/STEM.pvd`` and
    ``OUT/STEM-vtk/STEM-NNNN.vtu`` (``OUT`` defaults to the result's directory, ``STEM`` is
    its name without ``.h5``). Returns the paths written, the collection last."""
    path = os.fspath(path)
    res = load_run(path)
    snaps, params = res["snapshots"], res["params"]
    out_dir = os.fspath(out_dir) if out_dir is not None else os.path.dirname(path) or "."
    stem = os.path.splitext(os.path.basename(path))[0]
    sub = f"{stem}-vtk"
    written, rel = [], []
    for k in range(len(snaps["t"])):
        name = f"{sub}/{stem}-{k:04d}.vtu"
        target = os.path.join(out_dir, name)
        write_vtu(target, snaps["x"][k], point_data(snaps, params, k))
        written.append(target)
        rel.append(name)
    pvd = os.path.join(out_dir, f"{stem}.pvd")
    write_pvd(pvd, rel, np.asarray(snaps["t"]))
    written.append(pvd)
    return written
