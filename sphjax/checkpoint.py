"""Checkpoints of :func:`sphjax.run`: all that a resume needs, written atomically to HDF5.

A :class:`Checkpoint` is written field by field: its equinox Modules (the state and the
neighbour lists) as groups of their array fields, with their static fields in the JSON
metadata under the group's name; its dicts of arrays (records, snapshots) as groups; its
plain fields as metadata. Reading walks the same fields back, so no field of
:class:`~sphjax.state.State` or :class:`~sphjax.neighbours.Neighbours` is named here.
Files of the earlier layout (the list's static fields at the metadata's top level, no
band-overflow flag) are read too.
"""

from __future__ import annotations

import dataclasses
import typing

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, Params, Scene
from .io import read_checkpoint, scene_to_dict, write_checkpoint
from .neighbours import Neighbours
from .state import State

__all__ = ["Checkpoint", "save", "load"]


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A run of ``n_steps`` steps (a record every ``record_every``; ``batch`` members, None
    for one system) after ``done`` of them: the carry (``state``, ``nbrs``), the records and
    snapshots so far (joined over chunks; {} when none) and the driver's tallies."""

    n_steps: int
    record_every: int
    batch: int | None
    done: int
    rebuilds: int
    state: State
    nbrs: Neighbours
    records: dict
    snapshots: dict
    rerun_steps: int = 0
    longest_chunk: int = 0


def save(path, scene: Scene, params: Params, ck: Checkpoint) -> None:
    """Write ``ck`` with the scene and the parameters to ``path`` (atomically)."""
    arrays, meta = {}, {}
    for f in dataclasses.fields(ck):
        value = getattr(ck, f.name)
        if isinstance(value, eqx.Module):
            arrays[f.name], meta[f.name] = _split(value)
        elif isinstance(value, dict):
            arrays[f.name] = value
        else:
            meta[f.name] = value
    write_checkpoint(path, scene, params, arrays, meta)


def _with_defaults(saved: dict) -> dict:
    """A checkpoint's scene with the fields that later versions added (the tank's heave and
    roll) at their defaults, so that a run checkpointed before them resumes."""
    added = {
        f.name: f.default
        for f in dataclasses.fields(Scene)
        if f.name not in saved and f.default is not dataclasses.MISSING
    }
    return {**added, **saved}


def load(path, scene: Scene, params: Params, n_steps, record_every, batch) -> Checkpoint:
    """The checkpoint at ``path``, refused (:class:`~sphjax.config.ConfigError`) unless it is
    of this scene, these parameters, this step count, record interval and batch size."""
    ck = read_checkpoint(path)
    meta, arrays = ck["meta"], ck["arrays"]
    if _with_defaults(ck["scene"]) != scene_to_dict(scene):
        raise ConfigError(f"{path}: checkpoint of another scene")
    default = Params.make(dtype=params.dtype)
    for f in dataclasses.fields(params):
        saved = ck["params"].get(f.name, np.asarray(getattr(default, f.name)))
        if not np.array_equal(saved, np.asarray(getattr(params, f.name))):
            raise ConfigError(f"{path}: checkpoint has another value of parameter {f.name}")
    if (meta["n_steps"], meta["record_every"], meta["batch"]) != (n_steps, record_every, batch):
        raise ConfigError(
            f"{path}: checkpoint of a run with n_steps={meta['n_steps']}, record_every="
            f"{meta['record_every']}, batch={meta['batch']}; this run has {n_steps}, "
            f"{record_every}, {batch}"
        )
    if "nbrs" not in meta:
        _upgrade(path, ck["sphjax_version"], arrays, meta)
    nbrs = arrays["nbrs"]
    if "band_need" not in nbrs:  # written when the list kept one band-overflow flag
        nbrs.pop("band_overflow", None)
        shape = nbrs["reference_position"].shape[:-2] + (len(meta["nbrs"]["band_capacity"]),)
        nbrs["band_need"] = np.zeros(shape, np.int32)  # clear: a checkpoint never overflowed
    state = arrays["state"]
    if "structure" not in state:  # written before the structure's state was carried
        state["structure"] = np.zeros(np.shape(state["t"]) + (3,), state["x"].dtype)
    kinds = typing.get_type_hints(Checkpoint)
    fields = {}
    for f in dataclasses.fields(Checkpoint):
        kind = kinds[f.name]
        if isinstance(kind, type) and issubclass(kind, eqx.Module):
            fields[f.name] = _join(kind, arrays[f.name], meta.get(f.name, {}))
        elif kind is dict:
            fields[f.name] = arrays.get(f.name, {})
        elif f.name in meta or f.default is dataclasses.MISSING:
            fields[f.name] = meta[f.name]
    return Checkpoint(**fields)


def _split(module: eqx.Module) -> tuple[dict, dict]:
    """(array fields as numpy, static fields) of an equinox Module."""
    arrays, static = {}, {}
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        if f.metadata.get("static", False):
            static[f.name] = value
        else:
            arrays[f.name] = np.asarray(value)
    return arrays, static


def _join(kind: type, arrays: dict, static: dict):
    """The ``kind`` Module of :func:`_split`'s parts (static lists back to tuples: static
    fields must hash)."""
    fields = {k: jnp.asarray(v) for k, v in arrays.items()}
    fields.update({k: tuple(v) if isinstance(v, list) else v for k, v in static.items()})
    return kind(**fields)


def _upgrade(path, version: str, arrays: dict, meta: dict) -> None:
    """A checkpoint of the earlier layout, in place: the list's static fields were kept at
    the metadata's top level (its bands' populations, clear in every checkpoint, were not
    written: :func:`load` adds them). Older files, without the list's cell depth, are
    refused."""
    if "cell_depth" not in meta:
        raise ConfigError(
            f"{path}: checkpoint from sphjax {version}, whose neighbour lists this "
            "version does not read; rerun from the start"
        )
    meta["nbrs"] = {"cell_depth": meta["cell_depth"], "band_capacity": meta["band_capacity"]}
