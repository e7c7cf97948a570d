"""What a fit keeps and writes, apart from its loop: its checkpoint, its output and its notes.

- The checkpoint (JSON, atomic, written after every iteration of :func:`sphjax.fit.fit`):
  what resuming needs (:class:`Kept`), with the fit's key (:func:`fit_key`), so that a
  resume of another fit is refused naming what differs.
- The output: :func:`write_fit` (HDF5) and :func:`plot_fit` (the figure).
- The notes of a history entry on the command's iteration lines: :func:`gradient_note`,
  :func:`rerun_note`, :func:`dropped_note`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, Params, Scene
from .figures import fit_figure
from .io import _write_params, atomic_h5, atomic_path, scene_to_dict

__all__ = [
    "CHECKPOINT_VERSION",
    "Kept",
    "fit_key",
    "save_checkpoint",
    "load_checkpoint",
    "write_fit",
    "plot_fit",
    "gradient_note",
    "rerun_note",
    "dropped_note",
    "part_summary",
]

# ---- a fit's checkpoint: what resuming it needs, written after every iteration -----------

CHECKPOINT_VERSION = 1


def fit_key(scene, params, reference, **settings) -> dict:
    """What a resumed fit must share with the one that wrote the checkpoint: the settings
    as given, and digests of the scene, the parameters and the reference's data."""

    def digest(*parts) -> str:
        h = hashlib.sha256()
        for part in parts:
            h.update(part if isinstance(part, bytes) else json.dumps(part).encode())
        return h.hexdigest()[:16]

    fields = {f.name: np.asarray(getattr(params, f.name)).tolist()
              for f in dataclasses.fields(params)}  # fmt: skip
    ref = (reference.kind, np.asarray(reference.t, np.float64).tobytes(),
           np.asarray(reference.values, np.float64).tobytes(),
           np.asarray(reference.probe_x, np.float64).tobytes())  # fmt: skip
    return dict(settings, scene=digest(scene_to_dict(scene)), params=digest(fields),
                reference=digest(*ref))  # fmt: skip


@dataclasses.dataclass
class Kept:
    """What a fit's checkpoint holds: θ, the optimiser's state, the history and iterates so
    far, and what spares a resumed fit the start's runs: the first member's series at the
    start (``first``, for the figure; None in a checkpoint written without it) and the sizes
    of an ensemble's neighbour list as its runs left it (``lists``, as :func:`sphjax.
    neighbours.allocate` takes them; None: the start's own), so that the overflows the
    earlier part met are not met again."""

    theta: jax.Array
    state: object
    history: list
    iterates: list
    first: np.ndarray | None = None
    lists: dict | None = None


def save_checkpoint(path, key: dict, kept: Kept) -> None:
    """Write ``kept`` with the fit's ``key`` to ``path`` (JSON, atomic)."""
    leaves = [np.asarray(a).tolist() for a in jax.tree.leaves(kept.state)]
    data = dict(version=CHECKPOINT_VERSION, key=key, theta=np.asarray(kept.theta).tolist(),
                opt_state=leaves, history=kept.history,
                iterates=[np.asarray(t).tolist() for t in kept.iterates],
                first=np.round(np.asarray(kept.first, np.float64), 10).tolist(),  # 0.1 nm
                lists=kept.lists)  # fmt: skip
    with atomic_path(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(data, f)


def load_checkpoint(path, key: dict, start: Kept) -> Kept:
    """What the checkpoint at ``path`` holds, refused (naming what differs) unless it was
    written by the fit of ``key``; ``start``: the fit's own start, whose θ and optimiser
    state give the types."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as e:
        raise ConfigError(f"resume: cannot read the fit checkpoint {path}: {e}") from None
    if data.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(
            f"resume: {path} is not a fit checkpoint of version {CHECKPOINT_VERSION}; "
            "delete it to start the fit afresh"
        )
    differ = [k for k in sorted(set(key) | set(data["key"])) if data["key"].get(k) != key.get(k)]
    if differ:
        was = ", ".join(f"{k}: {data['key'].get(k)!r} there, {key.get(k)!r} here" for k in differ)
        raise ConfigError(
            f"resume: the checkpoint {path} is of another fit ({was}); give the options it "
            "was started with, or delete it to start afresh"
        )
    template, treedef = jax.tree.flatten(start.state)
    leaves = [jnp.asarray(v, dtype=t.dtype) for v, t in zip(data["opt_state"], template)]
    state = jax.tree.unflatten(treedef, leaves)
    th = jnp.asarray(data["theta"], dtype=start.theta.dtype)
    first = data.get("first")
    return Kept(th, state, data["history"], [np.asarray(t, np.float64) for t in data["iterates"]],
                 first=None if first is None else np.asarray(first, np.float64),
                 lists=data.get("lists"))  # fmt: skip


def gradient_note(entry: dict, names) -> str:
    """ ", dL/dln p = G ± SE" per parameter of a history entry: the step's gradient in the
    log-parameter that the fit steps, with the members' standard error where it has one
    (``grad_<name>_se``), and the values where the members gave one loss (``agreeing``:
    :func:`sphjax.fit.forgotten_starts`); "" for an entry without a gradient (the final
    one)."""
    parts = []
    for n in names:
        if f"grad_{n}" not in entry:
            continue
        se = entry.get(f"grad_{n}_se")
        pm = f" ± {se * entry[n]:.2g}" if se is not None else ""
        parts.append(f", dL/dln {n} = {entry[f'grad_{n}'] * entry[n]:.3g}{pm}")
    if parts and entry.get("agreeing"):
        at = "; ".join(", ".join(f"{n} = {row[n]:.4g}" for n in names) for row in entry["agreeing"])
        parts.append(f" (the members gave one loss at {at})")
    return "".join(parts)


def rerun_note(entry: dict) -> str:
    """ ", N re-run after a list overflow (K steps)" for a history entry that re-ran, else
    ""."""
    if "reruns" not in entry:
        return ""
    steps = f" ({entry['rerun_steps']} steps)" if "rerun_steps" in entry else ""
    return f", {entry['reruns']} re-run after a list overflow{steps}"


def dropped_note(entry: dict) -> str:
    """ ", N pair(s) left out after a blow-up (members i, j)" for a history entry whose
    ensemble left members out (:meth:`sphjax.objective.Evaluation.notes`), else ""."""
    if not entry.get("dropped"):
        return ""
    n, which = entry["dropped"], ", ".join(map(str, entry["dropped_members"]))
    return f", {n} pair{'s' if n > 1 else ''} left out after a blow-up (member {which})"


# ---- the fit's output -----------------------------------------------------------------


# A history entry's notes of the members left out after a blow-up (Evaluation.notes): in the
# HDF5 history, "dropped" [iterations] (0 where none was) and the others one JSON list each.
DROPPED_KEYS = ("dropped", "dropped_members", "blowups")


def _history_column(history, k):
    """A history key over the entries, as the HDF5 history holds it: numbers [entries] (NaN
    where an entry lacks one; 0 for ``dropped``), or where an entry holds a list
    (``run_losses``, ``agreeing``, ``dropped_members``, ``blowups``) each entry's JSON
    (``null`` where it lacks one)."""
    if k == "dropped":
        return np.asarray([e.get(k, 0) for e in history])
    values = [e.get(k, np.nan) for e in history]
    if not any(isinstance(v, (list, tuple, dict, str)) for v in values):
        return np.asarray(values)
    return np.asarray([json.dumps(e.get(k)) for e in history], dtype=object).astype("S")


def write_fit(path, fit, scene: Scene, params: Params, case: dict | None = None) -> None:
    """The fit as HDF5 (atomic): fitted values, history, fitted/first/reference series, and
    the command's ``case`` (:mod:`sphjax.case_file`) when given. The history: one dataset
    per key of its entries (:func:`_history_column`; the members left out after a blow-up:
    :data:`DROPPED_KEYS`)."""
    fitted = params.replace(**fit.values)
    with atomic_h5(path) as f:
        f.attrs["kind"] = "calibration"
        f.attrs["scene"] = json.dumps(scene_to_dict(scene))
        meta = {
            "names": list(fit.names),
            "values": fit.values,
            "initial": fit.initial,
            "loss": fit.loss,
            "rms": fit.rms,
            "reference": fit.reference.path,
            "reference_kind": fit.reference.kind,
            "fit_from": fit.fit_from,
            "period": fit.period,
            "dt": fit.dt,
            "n_steps": fit.n_steps,
            "estimator": fit.estimator,
            "members": fit.members,
            "averaged": fit.averaged,
            "last": fit.last,
            "wall_time_s": fit.wall_time,
            "case": case,
        }
        f.attrs["meta"] = json.dumps(meta)
        _write_params(f, fitted)
        h = f.create_group("history")
        keys = list(fit.history[0])  # and a blow-up's notes wherever an entry has them
        keys += [k for k in DROPPED_KEYS if k not in keys and any(k in e for e in fit.history)]
        for k in keys:
            h.create_dataset(k, data=_history_column(fit.history, k))
        r = f.create_group("records")
        r.create_dataset("t", data=fit.t)
        r.create_dataset("elevation", data=fit.fitted)
        r.create_dataset("elevation_initial", data=fit.first)
        r.create_dataset("probe_x", data=fit.reference.probe_x)
        g = f.create_group("reference")
        g.create_dataset("t", data=fit.reference.t)
        g.create_dataset("values", data=fit.reference.values)
        if fit.parts:
            _write_parts(f, fit.parts)


def part_summary(part) -> dict:
    """What a joint fit's output says of one of its references (a
    :class:`sphjax.joint.JointPart`): its label, file, weight, ω, and its loss and misfit's
    rms [m] at the start and at the fitted values."""
    return dict(label=part.label, reference=part.reference.path, weight=part.weight,
                omega=part.omega, loss_initial=part.loss_initial, loss=part.loss,
                rms_initial_m=part.rms_initial, rms_m=part.rms)  # fmt: skip


def _write_parts(f, parts) -> None:
    """A joint fit's references, one group each under ``references/`` (their summaries in
    its ``meta`` attribute, their series as in ``records``)."""
    top = f.create_group("references")
    top.attrs["meta"] = json.dumps([part_summary(p) for p in parts])
    for r, p in enumerate(parts):
        g = top.create_group(str(r))
        for name, data in (("t", p.t), ("elevation", p.fitted), ("elevation_initial", p.first),
                           ("probe_x", p.reference.probe_x), ("reference_t", p.reference.t),
                           ("reference_values", p.reference.values)):  # fmt: skip
            g.create_dataset(name, data=np.asarray(data))


def plot_fit(path, fit) -> None:
    """Figure: loss history (log scale) and fitted, starting and reference series
    (:func:`sphjax.figures.fit_figure` of the fit's data)."""
    ref = fit.reference
    fit_figure(
        path,
        history=fit.history,
        values=fit.values,
        reference_kind=ref.kind,
        reference_t=ref.t,
        reference_values=ref.values,
        probe_x=ref.probe_x,
        t=fit.t,
        first=fit.first,
        fitted=fit.fitted,
        period=fit.period,
        fit_from=fit.fit_from,
    )
