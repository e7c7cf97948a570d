"""Figures of a run, from plain data: the probe series and the last snapshot's vorticity."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["run_figures"]


def run_figures(out, length, depth, t, eta, probes, snaps, title="") -> list[str]:
    """Write ``STEM-probes.png`` (the elevation [T, P] at ``probes`` [m] against ``t`` [s])
    and ``STEM-vorticity.png`` (the particles of the last snapshot coloured by vorticity)
    beside ``out``; ``length``, ``depth`` [m] frame the tank. Returns the two paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = os.path.splitext(out)[0]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for j, xp in enumerate(probes):
        ax.plot(t, eta[:, j] * 1e3, label=f"{xp * 100:g} cm from the wall")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("elevation [mm]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(base + "-probes.png", dpi=120)
    plt.close(fig)
    x, w = snaps["x"][-1], snaps["vort"][-1]
    fig, ax = plt.subplots(figsize=(10, 2.6))
    lim = float(np.percentile(np.abs(w), 98)) or 1.0
    sc = ax.scatter(x[:, 0], x[:, 1], c=w, s=4, cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_aspect("equal")
    ax.set_xlim(0, length)
    ax.set_ylim(0, max(3 * depth, float(x[:, 1].max()) * 1.1))
    ax.set_title(f"vorticity [1/s] at t = {float(snaps['t'][-1]):.2f} s")
    fig.colorbar(sc, ax=ax, fraction=0.02)
    fig.tight_layout()
    fig.savefig(base + "-vorticity.png", dpi=120)
    plt.close(fig)
    return [base + "-probes.png", base + "-vorticity.png"]
