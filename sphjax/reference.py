"""References for a fit: wave heights at named probes, read and checked before any compute.

A reference is a time series of the elevation η = depth − H at named probes, or the
per-period maxima of η (the paper's statistic, §VI-B), read from CSV or HDF5 by
:func:`load_reference`; every problem raises :class:`~sphjax.config.ConfigError` naming the
file, the field and the fix.

Reference formats
-----------------
CSV, first row the column names:

- series: ``t`` [s] then one column per probe of η [m]; a probe column is named by its
  distance from the left wall in metres (``0.05``, ``x=0.05``) or mapped to one through
  ``probes={"H": 0.05}`` (CLI ``--reference-probes H=0.05``);
- per-period maxima: ``period`` (k = 0, 1, ...: the window (kT, (k+1)T]) then the probes.

HDF5: ``t`` [T], ``elevation`` [T, P] and ``probe_x`` [P] [m], at the root or in
``records/`` (the layout ``sphjax run`` writes, so a run can be the reference), or
``maxima`` [K, P] and ``probe_x`` for per-period maxima.
"""

from __future__ import annotations

import csv
import dataclasses
import os

import h5py
import numpy as np

from .config import ConfigError, Scene
from .tank import period_maxima

__all__ = ["Reference", "load_reference"]


@dataclasses.dataclass(frozen=True)
class Reference:
    """Reference wave heights. kind "series": ``t`` [T] s and ``values`` [T, P] elevation [m];
    kind "maxima": ``t`` holds the period indices [K] and ``values`` [K, P] the maxima [m].
    ``probe_x`` [P]: probe distance from the left wall [m]."""

    path: str
    kind: str
    t: np.ndarray
    values: np.ndarray
    probe_x: np.ndarray
    columns: tuple[str, ...]

    def maxima(self, period: float) -> Reference:
        """A series as its per-period maxima over the windows (kT, (k+1)T] (the paper's
        statistic, :func:`sphjax.tank.period_maxima`); maxima are returned as they are."""
        if self.kind == "maxima":
            return self
        m, _, _ = period_maxima(self.t, self.values, period)
        if len(m) == 0:
            raise ConfigError(
                f"{self.path}: the series lasts {self.t[-1]:g} s, less than one period "
                f"({period:g} s); per-period maxima need at least one whole period"
            )
        t = np.arange(len(m), dtype=np.float64)
        return dataclasses.replace(self, kind="maxima", t=t, values=np.asarray(m, np.float64))

    def check_scene(self, scene: Scene) -> None:
        """Refuse probes outside the tank of ``scene``."""
        for name, x in zip(self.columns, self.probe_x):
            if not 0.0 <= float(x) <= scene.length:
                raise ConfigError(
                    f"{self.path}: probe column {name!r} at x = {x:g} m lies outside the tank "
                    f"[0, {scene.length:g}] m; give its distance from the left wall in metres"
                )


def _probe_position(path, name, probes):
    if probes and name in probes:
        return float(probes[name])
    s = name.strip()
    for prefix in ("x=", "x_", "x"):
        if s.lower().startswith(prefix):
            s = s[len(prefix) :]
            break
    try:
        return float(s)
    except ValueError:
        raise ConfigError(
            f"{path}: column {name!r} is neither a probe position in metres (e.g. '0.05') nor "
            f"in the probe map; rename it or map it (probes={{{name!r}: 0.05}}, CLI "
            f"--reference-probes {name}=0.05)"
        ) from None


def _check_values(path, kind, t, values, columns):
    axis = "t" if kind == "series" else "period"
    if len(t) == 0:
        raise ConfigError(f"{path}: no data rows; the file needs a header and ≥ 2 rows")
    if kind == "series" and len(t) < 2:
        raise ConfigError(f"{path}: one data row; a time series needs ≥ 2 rows")
    if values.ndim != 2 or values.shape[1] == 0:
        raise ConfigError(
            f"{path}: no probe column; add one column of elevation [m] per probe beside {axis!r}"
        )
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        raise ConfigError(f"{path}: field {axis!r} row {i + 1} is {t[i]}; give finite values")
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])
        raise ConfigError(
            f"{path}: field {columns[j]!r} row {i + 1} is {values[i, j]}; remove the row or "
            "fill the gap (NaN and inf are refused)"
        )
    if np.any(t < 0):
        i = int(np.argmax(t < 0))
        raise ConfigError(f"{path}: field {axis!r} row {i + 1} = {t[i]} is negative; must be ≥ 0")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        raise ConfigError(
            f"{path}: field {axis!r} is not strictly increasing (row {i + 1}: {t[i]:g} after "
            f"{t[i - 1]:g}); sort the rows and drop duplicates"
        )
    if kind == "maxima" and np.any(t != np.round(t)):
        raise ConfigError(f"{path}: field 'period' must hold whole period indices 0, 1, ...")


def _read_csv(path, probes):
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text CSV file") from None
    if not rows:
        raise ConfigError(f"{path}: the file is empty; it needs a header row and data rows")
    header = [c.strip() for c in rows[0]]
    lower = [c.lower() for c in header]
    if "t" in lower:
        kind, key = "series", lower.index("t")
    elif "period" in lower:
        kind, key = "maxima", lower.index("period")
    else:
        raise ConfigError(
            f"{path}: missing column 't' (a time series) or 'period' (per-period maxima) in "
            f"the header {header}; the first row must name the columns, e.g. 't,0.05'"
        )
    cols = [c for i, c in enumerate(header) if i != key]
    data = []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise ConfigError(
                f"{path}: line {n} has {len(r)} fields, the header {len(header)}; every row "
                "needs a value for every column"
            )
        try:
            data.append([float(c) for c in r])
        except ValueError:
            raise ConfigError(f"{path}: line {n} holds a non-number: {r}") from None
    data = np.asarray(data, dtype=np.float64).reshape(len(data), len(header))
    t = data[:, key]
    values = np.delete(data, key, axis=1)
    _check_values(path, kind, t, values, cols)
    px = np.asarray([_probe_position(path, c, probes) for c in cols])
    return Reference(path, kind, t, values, px, tuple(cols))


def _read_h5(path):
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ConfigError(f"{path}: not a readable HDF5 file ({e})") from None
    with f:
        g = f["records"] if "records" in f else f
        if "probe_x" not in g:
            raise ConfigError(
                f"{path}: missing dataset 'probe_x' (probe positions [m]); the file needs "
                "'probe_x' with 't' and 'elevation', or with 'maxima'"
            )
        px = np.atleast_1d(np.asarray(g["probe_x"][()], dtype=np.float64))
        if "elevation" in g and "t" in g:
            kind, t = "series", np.asarray(g["t"][()], np.float64)
            values = np.asarray(g["elevation"][()], np.float64)
        elif "maxima" in g:
            kind, values = "maxima", np.asarray(g["maxima"][()], np.float64)
            t = np.arange(len(values), dtype=np.float64)
        else:
            have = sorted(g.keys())
            raise ConfigError(
                f"{path}: missing dataset 't' and 'elevation' (or 'maxima'); found {have}"
            )
    if values.ndim == 1:
        values = values[:, None]
    cols = tuple(f"{x:g}" for x in px)
    if values.ndim != 2 or values.shape[0] != len(t) or values.shape[1] != len(px):
        raise ConfigError(
            f"{path}: field 'elevation' has shape {values.shape}, expected ({len(t)}, "
            f"{len(px)}) for {len(t)} times and {len(px)} probes"
        )
    _check_values(path, kind, t, values, cols)
    return Reference(path, kind, t, values, px, cols)


def load_reference(path, *, probes: dict | None = None, scene: Scene | None = None) -> Reference:
    """Read and check a reference (CSV or HDF5, see the module docstring). ``probes`` maps
    CSV column names to probe positions [m]; with ``scene`` the probes must lie in its tank.
    Every problem raises :class:`ConfigError` naming the file, the field and the fix."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: reference file not found")
    if os.path.getsize(path) == 0:
        raise ConfigError(f"{path}: the file is empty; it needs a header row and data rows")
    with open(path, "rb") as f:
        magic = f.read(8)
    ref = _read_h5(path) if magic == b"\x89HDF\r\n\x1a\n" else _read_csv(path, probes)
    if scene is not None:
        ref.check_scene(scene)
    return ref
