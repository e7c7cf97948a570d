"""Figures of the tank commands, each a function of plain data (numbers, arrays, dicts of
them) that writes image files: a run's probe series and vorticity, a sweep's response curves
(paper Fig. 4) and a calibration's loss history and fitted series.

Drawn on :class:`matplotlib.figure.Figure` objects, without pyplot: no backend is chosen and
no global figure state is touched.
"""

from __future__ import annotations

import os

import numpy as np

from .tank import period_maxima

__all__ = ["run_figures", "loads_figure", "response_figure", "loads_response_figure",
           "structure_response_figure",
           "fit_figure"]  # fmt: skip


def Figure(**kw):
    """A new :class:`matplotlib.figure.Figure`. matplotlib is imported here, at the first
    figure, not with the package: it costs about a second, which every command would
    otherwise pay before its first step."""
    from matplotlib.figure import Figure as _Figure

    return _Figure(**kw)


def run_figures(out, length, depth, t, eta, probes, snaps, title="") -> list[str]:
    """Write ``STEM-probes.png`` (the elevation [T, P] at ``probes`` [m] against ``t`` [s])
    and ``STEM-vorticity.png`` (the particles of the last snapshot coloured by vorticity)
    beside ``out``; ``length``, ``depth`` [m] frame the tank. Returns the two paths."""
    base = os.path.splitext(out)[0]
    fig = Figure(figsize=(8, 3.5))
    ax = fig.subplots()
    for j, xp in enumerate(probes):
        ax.plot(t, eta[:, j] * 1e3, label=f"{xp * 100:g} cm from the wall")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("elevation [mm]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(base + "-probes.png", dpi=120)
    x, w = snaps["x"][-1], snaps["vort"][-1]
    fig = Figure(figsize=(10, 2.6))
    ax = fig.subplots()
    lim = float(np.percentile(np.abs(w), 98)) or 1.0
    sc = ax.scatter(x[:, 0], x[:, 1], c=w, s=4, cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_aspect("equal")
    ax.set_xlim(0, length)
    ax.set_ylim(0, max(3 * depth, float(x[:, 1].max()) * 1.1))
    ax.set_title(f"vorticity [1/s] at t = {float(snaps['t'][-1]):.2f} s")
    fig.colorbar(sc, ax=ax, fraction=0.02)
    fig.tight_layout()
    fig.savefig(base + "-vorticity.png", dpi=120)
    return [base + "-probes.png", base + "-vorticity.png"]


def loads_figure(out, t, loads: dict, title="") -> str:
    """Write ``STEM-loads.png`` beside ``out``: the liquid's force on the tank [N/m] (both
    laboratory axes) and its moment about the pivot [N m/m] against ``t`` [s], and the wall
    pressure [Pa] at each sensor when ``loads`` has ``pressure`` (with ``sensor_xy``), and the
    structure's displacement X [mm] relative to the ground when it has ``structure``."""
    base = os.path.splitext(out)[0]
    has_p, has_s = "pressure" in loads, "structure" in loads
    rows = 2 + has_p + has_s
    fig = Figure(figsize=(8, 1.5 + 1.5 * rows))
    axes = fig.subplots(rows, 1, sharex=True)
    f = np.asarray(loads["force"])
    axes[0].plot(t, f[:, 0], label="F_x (base shear)")
    axes[0].plot(t, f[:, 1] - np.mean(f[:, 1]), label="F_y − its mean (the weight)")
    axes[0].set_ylabel("force [N/m]")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[1].plot(t, loads["moment"])
    axes[1].set_ylabel("moment [N m/m]")
    if has_p:
        for j, (x, y) in enumerate(np.asarray(loads["sensor_xy"])):
            axes[2].plot(t, np.asarray(loads["pressure"])[:, j], label=f"({x:g}, {y:g}) m")
        axes[2].set_ylabel("pressure [Pa]")
        axes[2].legend(fontsize=8)
    if has_s:
        axes[-1].plot(t, np.asarray(loads["structure"])[:, 0] * 1e3)
        axes[-1].set_ylabel("structure X [mm]")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(base + "-loads.png", dpi=120)
    return base + "-loads.png"


def response_figure(data: dict, path, title: str | None = None) -> None:
    """Paper Fig. 4 from a sweep's data (the dict of :func:`sphjax.sweep.read_sweep`:
    ``members/omega_ratio`` [B], ``stats/mean``, ``stats/std`` [B, P], ``records/probe_x``
    [P], optional ``meta``): one panel per probe, the mean per-period maximum elevation [mm]
    against ω/ω1 with ± one standard deviation as error bars."""
    ratio = np.asarray(data["members"]["omega_ratio"])
    mean, std = np.asarray(data["stats"]["mean"]), np.asarray(data["stats"]["std"])
    probes = np.asarray(data["records"]["probe_x"])
    order = np.argsort(ratio)
    fig = Figure(figsize=(4.0 * len(probes), 3.4))
    axes = fig.subplots(1, len(probes), squeeze=False)
    labels = "I II III IV V VI".split()
    for j, (ax, xp) in enumerate(zip(axes[0], probes)):
        ax.errorbar(
            ratio[order], mean[order, j] * 1e3, yerr=std[order, j] * 1e3, fmt="o-", capsize=3
        )
        tag = labels[j] if j < len(labels) else str(j + 1)
        ax.set_title(f"({tag}) {xp * 100:g} cm from the wall")
        ax.set_xlabel("ω/ω1")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("max wave height above still level [mm]")
    meta = data.get("meta", {})
    if title is None:
        bits = [meta.get("liquid"), meta.get("wall")]
        periods = meta.get("periods")
        title = ", ".join(str(b) for b in bits if b)
        if periods:
            title += f" (per-period maxima over {periods:g} periods, mean ± std)"
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def loads_response_figure(data: dict, path) -> str | None:
    """The loads of a sweep's members (``stats/force_x``, ``stats/tank_work`` [B] of
    :func:`sphjax.sweep.read_sweep`): the mean per-period maximum base shear |F_x| [N/m] and
    the energy the tank puts in per cycle E_d [J/m], against ω/ω1, or against the roll or
    heave amplitude or the pivot's height when ω is the same for all. Returns ``path``, or
    None for a sweep written before the loads were recorded."""
    st = data["stats"]
    if "force_x" not in st:
        return None
    ratio = np.asarray(data["members"]["omega_ratio"])
    x, label = ratio, "ω/ω1"
    if np.ptp(ratio) == 0:
        p = data["params"]
        for key, name, scale in (("roll", "roll amplitude [°]", 180 / np.pi),
                                 ("heave", "heave amplitude [m]", 1.0)):  # fmt: skip
            if np.ptp(np.asarray(p[key])) > 0:
                x, label = np.asarray(p[key]) * scale, name
        if np.ptp(np.asarray(p["pivot"])[:, 1]) > 0:
            x, label = np.asarray(p["pivot"])[:, 1], "pivot height [m]"
    order = np.argsort(x)
    fig = Figure(figsize=(8.0, 3.4))
    axes = fig.subplots(1, 2)
    for ax, key, name in ((axes[0], "force_x", "base shear |F_x|, per-period max [N/m]"),
                          (axes[1], "tank_work", "tank's work per cycle E_d [J/m]")):  # fmt: skip
        ax.plot(x[order], np.asarray(st[key])[order], "o-")
        ax.set_xlabel(label)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def structure_response_figure(data: dict, path) -> str | None:
    """The response curves of a tank on a structure (a sweep's ``stats/structure_x``,
    ``structure_acc`` [B]): the structure's mean per-period maximum |X| [mm] and the tank's
    absolute acceleration [m/s²] against ω/ω1, one curve per mass ratio (μ = 0: the bare
    structure, without the damper) and structure frequency. Returns ``path``, or None for a
    sweep without one."""
    st = data["stats"]
    if "structure_x" not in st:
        return None
    ratio = np.asarray(data["members"]["omega_ratio"])
    mu = np.asarray(data["params"]["mass_ratio"])
    ws = np.asarray(data["params"]["structure_omega"])
    fig = Figure(figsize=(8.0, 3.4))
    axes = fig.subplots(1, 2)
    for m, w in sorted({(float(a), float(b)) for a, b in zip(mu, ws)}):
        sel = np.flatnonzero((mu == m) & (ws == w))
        sel = sel[np.argsort(ratio[sel])]
        label = "bare structure" if m == 0 else f"μ = {m:g}"
        if len(np.unique(ws)) > 1:
            label += f", ω_s = {w:.3g} rad/s"
        axes[0].plot(ratio[sel], np.asarray(st["structure_x"])[sel] * 1e3, "o-", label=label)
        axes[1].plot(ratio[sel], np.asarray(st["structure_acc"])[sel], "o-", label=label)
    axes[0].set_ylabel("structure |X|, per-period max [mm]")
    axes[1].set_ylabel("absolute acceleration, per-period max [m/s²]")
    for ax in axes:
        ax.set_xlabel("ω/ω1")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def fit_figure(
    path,
    *,
    history,
    values: dict,
    reference_kind: str,
    reference_t,
    reference_values,
    probe_x,
    t,
    first,
    fitted,
    period: float,
    fit_from: float = 0.0,
) -> None:
    """A calibration's figure: the loss of each iteration (``history``: dicts with
    ``iteration`` and ``loss``; log scale) titled by the fitted ``values`` (name → value),
    and at each probe ``probe_x`` [P] the reference (``reference_t`` [R], ``reference_values``
    [R, P]; a series, or per-period maxima by period index for ``reference_kind``
    "maxima") with the simulated elevation [T, P] at ``t`` [s] of the ``first`` and the
    ``fitted`` values (as per-period maxima of ``period`` [s] against a maxima reference).
    ``fit_from`` [s]: the start of the fitted part of a series, marked when > 0."""
    fig = Figure(figsize=(11, 3.6))
    a0, a1 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 2]})
    a0.semilogy([e["iteration"] for e in history], [e["loss"] for e in history], "o-")
    a0.set_xlabel("Adam iteration")
    a0.set_ylabel("normalised loss")
    a0.set_title(", ".join(f"{n} = {v:.4g}" for n, v in values.items()))
    for j, x in enumerate(probe_x):
        if reference_kind == "series":
            a1.plot(reference_t, reference_values[:, j] * 1e3, "k.", ms=3,
                    label=f"reference x = {x:g} m")  # fmt: skip
            a1.plot(t, first[:, j] * 1e3, ":", label="start")
            a1.plot(t, fitted[:, j] * 1e3, "-", label="fitted")
            a1.set_xlabel("t [s]")
        else:
            a1.plot(reference_t, reference_values[:, j] * 1e3, "ko", label=f"reference x = {x:g} m")
            for series, lab in ((first, "start"), (fitted, "fitted")):
                m, _, _ = period_maxima(t, series[:, j], period)
                a1.plot(np.arange(len(m)), m * 1e3, "s-", label=lab)
            a1.set_xlabel("period")
    if fit_from > 0 and reference_kind == "series":
        a1.axvline(fit_from, color="grey", lw=0.8)
    a1.set_ylabel("elevation [mm]")
    a1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
