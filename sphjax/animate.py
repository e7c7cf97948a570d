"""An animation of a run result: the particles coloured by vorticity or pressure, one frame
per snapshot, above the probe elevation series with a marker at the frame's time. A tank on
a structure is drawn where the structure has carried it (its X relative to the ground),
with its walls.

GIF through matplotlib's Pillow writer (no other dependency); MP4 through ffmpeg when it is
installed.
"""

from __future__ import annotations

import os

import numpy as np

from .config import ConfigError
from .io import atomic_path
from .vtk import load_run, point_data

__all__ = ["FIELDS", "SMOOTH_FRAMES", "animate", "frames_note"]

FIELDS = ("vorticity", "pressure")
SMOOTH_FRAMES = 24  # fewer frames than this make a slide show, not an animation


def _frames(res: dict, field: str) -> np.ndarray:
    snaps, params = res["snapshots"], res["params"]
    return np.stack([point_data(snaps, params, k)[field] for k in range(len(snaps["t"]))])


def _writer(animation, out: str, suffix: str, fps: float):
    """matplotlib's writer for ``out``: Pillow for a GIF, ffmpeg for an MP4 (refused when it
    is not installed)."""
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    if suffix != ".mp4":
        raise ConfigError(f"--out {out}: the animation is written as .gif or .mp4")
    if not animation.writers.is_available("ffmpeg"):
        raise ConfigError(
            f"--out {out}: an .mp4 needs ffmpeg, which is not on PATH; install it or "
            f"write a GIF (--out {os.path.splitext(out)[0]}.gif)"
        )
    return animation.FFMpegWriter(fps=fps)


def frames_note(path) -> str | None:
    """What to add for a smooth animation when the result ``path`` holds fewer than
    :data:`SMOOTH_FRAMES` snapshots (one frame each): None when it holds enough. Measured on
    the tank at H/dx = 6 over one period, 60 snapshots against 6 wrote 718 KB against 152 KB
    and took no longer to run (the snapshots are taken between chunks)."""
    import h5py

    with h5py.File(path, "r") as f:
        snaps = f["snapshots"] if "snapshots" in f else {}
        n = len(snaps["t"]) if "t" in snaps else 0
        each = sum(snaps[k].id.get_storage_size() for k in snaps) / max(n, 1)
    if n >= SMOOTH_FRAMES:
        return None
    return (f"{path} holds {n} snapshots, so the animation has {n} frames; for a smooth one "
            f"run again with --snapshots 60 (each snapshot adds about {each / 1e3:.0f} KB to "
            "the result)")  # fmt: skip


def animate(path, field: str = "vorticity", out=None, *, fps: float = 4.0, dpi: int = 80):
    """Write the animation of the run result ``path`` to ``out`` (``.gif``, or ``.mp4`` with
    ffmpeg; default: the result path without ``.h5`` plus ``-FIELD.gif``). Returns ``out``.
    Bad input raises :class:`ConfigError` naming what is wrong."""
    # matplotlib only here: `import sphjax` (and every command's start) stays without it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    if field not in FIELDS:
        raise ConfigError(f"--field {field}: one of {', '.join(FIELDS)}")
    if not fps > 0:
        raise ConfigError(f"--fps {fps} must be > 0")
    path = os.fspath(path)
    out = os.fspath(out) if out is not None else f"{os.path.splitext(path)[0]}-{field}.gif"
    suffix = os.path.splitext(out)[1].lower()
    writer = _writer(animation, out, suffix, fps)
    res = load_run(path)
    rec, snaps, scene = res["records"], res["snapshots"], res["scene"]
    if "elevation" not in rec or "t" not in rec or "probe_x" not in rec:
        raise ConfigError(f"{path}: no probe records (t, elevation, probe_x); give a run result")

    x, ts = np.asarray(snaps["x"]), np.asarray(snaps["t"])
    shift = np.zeros(len(ts))
    if "structure" in rec:  # the tank rides the structure: X at each snapshot
        shift = np.interp(ts, np.asarray(rec["t"]), np.asarray(rec["structure"])[:, 0])
    values = _frames(res, field)
    if field == "vorticity":
        lim = float(np.percentile(np.abs(values), 98)) or 1.0
        cmap, vmin, vmax, unit = "RdBu_r", -lim, lim, "1/s"
    else:
        vmin, vmax = (float(v) for v in np.percentile(values, [2, 98]))
        vmax = vmax if vmax > vmin else vmin + 1.0
        cmap, unit = "viridis", "Pa"
    block = scene["fluid"][0]
    depth = block["y1"] - block["y0"]

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(9, 5), height_ratios=[1.2, 1])
    sc = ax.scatter(x[0, :, 0], x[0, :, 1], c=values[0], s=4, cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    length, top = scene["length"], max(3 * depth, float(x[..., 1].max()) * 1.1)
    ax.set_xlim(min(0.0, shift.min()), length + max(0.0, shift.max()))
    ax.set_ylim(0, top)
    (walls,) = ax.plot([], [], color="0.3", lw=1.5)
    fig.colorbar(sc, ax=ax, fraction=0.02, label=f"{field} [{unit}]")
    title = ax.set_title("")
    t, eta = np.asarray(rec["t"]), np.asarray(rec["elevation"])
    for j, xp in enumerate(np.atleast_1d(rec["probe_x"])):
        bx.plot(t, eta[:, j] * 1e3, lw=1, label=f"{float(xp) * 100:g} cm from the wall")
    marker = bx.axvline(float(ts[0]), color="k", lw=1)
    bx.set_xlim(float(t[0]), float(t[-1]))
    bx.set_xlabel("t [s]")
    bx.set_ylabel("elevation [mm]")
    bx.legend(fontsize=7, loc="upper left")
    fig.tight_layout()

    def draw(k):
        sc.set_offsets(x[k] + np.asarray([shift[k], 0.0]))
        if "structure" in rec:
            walls.set_data(shift[k] + np.asarray([0, 0, length, length]), [top, 0, 0, top])
        sc.set_array(values[k])
        marker.set_xdata([float(ts[k])] * 2)
        title.set_text(f"{field} at t = {float(ts[k]):.3f} s")
        return sc, marker, title

    anim = animation.FuncAnimation(fig, draw, frames=len(ts), blit=False)
    try:
        with atomic_path(out, suffix) as tmp:  # an interrupted write leaves no partial file
            anim.save(tmp, writer=writer, dpi=dpi)
    finally:
        plt.close(fig)
    return out
