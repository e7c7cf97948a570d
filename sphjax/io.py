"""HDF5 results, written atomically (a crash mid-write leaves the previous file intact)."""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import os
import tempfile

import h5py
import numpy as np

from ._version import __version__
from .config import Params, Scene

FORMAT_VERSION = 1

__all__ = [
    "FORMAT_VERSION",
    "scene_to_dict",
    "atomic_path",
    "atomic_h5",
    "write_result",
    "read_result",
]


def _plain(v):
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, frozenset | set):
        return sorted(_plain(x) for x in v)
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def scene_to_dict(scene: Scene) -> dict:
    return _plain(scene)


def _default_mode() -> int:
    """The mode a newly created file gets here (0o666 less the umask); temporary files are
    created 0o600 and would keep that mode through the rename."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """A temporary path beside ``path`` (its directory created) to write; on success it
    replaces ``path``, with the mode of a newly created file. On failure it is removed."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_h5(path):
    """Open a temporary HDF5 file beside ``path``; on success it replaces ``path``."""
    with atomic_path(path, ".h5") as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["sphjax_version"] = __version__
        yield f


def _write_params(f, params: Params) -> None:
    g = f.create_group("params")
    for field in dataclasses.fields(params):
        g.create_dataset(field.name, data=np.asarray(getattr(params, field.name)))


def write_result(
    path, scene: Scene, params: Params, *, records=None, snapshots=None, meta=None
) -> None:
    """Write a run: scene (JSON), every parameter, records and snapshots (dicts of arrays)."""
    with atomic_h5(path) as f:
        f.attrs["scene"] = json.dumps(scene_to_dict(scene))
        f.attrs["meta"] = json.dumps(meta or {})
        _write_params(f, params)
        for name, group in (("records", records), ("snapshots", snapshots)):
            if group:
                h = f.create_group(name)
                for k, v in group.items():
                    h.create_dataset(k, data=np.asarray(v), compression="gzip")


def read_result(path) -> dict:
    """Read a file written by :func:`write_result`; refuse other format versions."""
    with h5py.File(path, "r") as f:
        ver = f.attrs.get("format_version")
        if ver != FORMAT_VERSION:
            found = "none" if ver is None else int(ver)
            raise ValueError(
                f"{path}: result format version {found}, this sphjax {__version__} reads "
                f"version {FORMAT_VERSION}"
            )
        out = read_header(f)
        for name in ("params", "records", "snapshots"):
            out[name] = read_group(f, name)
        return out


def read_header(f) -> dict:
    """The part every sphjax HDF5 file shares: package version, scene and metadata."""
    return {
        "sphjax_version": str(f.attrs["sphjax_version"]),
        "scene": json.loads(f.attrs["scene"]),
        "meta": json.loads(f.attrs["meta"]),
    }


def read_group(f, name) -> dict:
    """The datasets of group ``name`` as a dict of numpy values ({} if it is absent)."""
    return {k: f[name][k][()] for k in f[name]} if name in f else {}


def _tree_to_group(g, tree: dict):
    for k, v in tree.items():
        if isinstance(v, dict):
            _tree_to_group(g.create_group(k), v)
        else:
            g.create_dataset(k, data=np.asarray(v))


def _group_to_tree(g) -> dict:
    return {k: (_group_to_tree(v) if isinstance(v, h5py.Group) else v[()]) for k, v in g.items()}


def write_checkpoint(path, scene: Scene, params: Params, arrays: dict, meta: dict) -> None:
    """A resumable snapshot of a run: nested dicts of arrays plus JSON metadata (atomic);
    :mod:`sphjax.checkpoint` lays a run's carry out in them."""
    with atomic_h5(path) as f:
        f.attrs["kind"] = "checkpoint"
        f.attrs["scene"] = json.dumps(scene_to_dict(scene))
        f.attrs["meta"] = json.dumps(meta)
        _write_params(f, params)
        _tree_to_group(f.create_group("arrays"), arrays)


def read_checkpoint(path) -> dict:
    """Read a file from :func:`write_checkpoint` (format version checked)."""
    with h5py.File(path, "r") as f:
        ver = f.attrs.get("format_version")
        if ver != FORMAT_VERSION or f.attrs.get("kind") != "checkpoint":
            raise ValueError(
                f"{path}: not a sphjax checkpoint of format version {FORMAT_VERSION} "
                f"(found kind={f.attrs.get('kind')!r}, version {ver!r})"
            )
        return {
            "sphjax_version": str(f.attrs["sphjax_version"]),
            "scene": json.loads(f.attrs["scene"]),
            "meta": json.loads(f.attrs["meta"]),
            "params": {k: f["params"][k][()] for k in f["params"]},
            "arrays": _group_to_tree(f["arrays"]),
        }
