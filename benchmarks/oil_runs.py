"""The paper's oil case at the paper's resolution, run as a user types it, and its table.

Sunflower oil (Re = 920), dx = 2 mm (H/dx = 30, 15 000 particles), the renormalised Gaussian,
tank-rest start, rezoned every 0.1 s: what ``sphjax run --liquid oil --dx 0.002`` does by
default. Four runs (paper §VI-B/C, Figs. 7-9):

    no-slip-1.2    no-slip walls,   ω/ω1 = 1.2, 10 periods
    free-slip-1.2  free-slip walls, ω/ω1 = 1.2, 10 periods
    no-slip-0.9    no-slip walls,   ω/ω1 = 0.9,  5 periods
    no-slip-1.0    no-slip walls,   ω/ω1 = 1.0,  5 periods

    python benchmarks/oil_runs.py run --cases no-slip-1.2      # hours of one core each
    python benchmarks/oil_runs.py report                        # table + figures into docs/
    python benchmarks/oil_runs.py cost                          # the step's cost, sloshing
    python benchmarks/oil_runs.py threads                       # one run on 1 and 2 threads

``run`` starts each case as ``sphjax run`` with one XLA thread (16 snapshots per period,
checkpointed after every chunk) and continues it with ``--resume`` when its checkpoint is
there, so an interrupted run is resumed by repeating the command; the CPU and wall time of
every invocation are added up in ``OUT/<case>-times.json``. ``report`` reads each finished run
(``OUT/<case>.h5``) or, for a run still under way, its checkpoint, and writes
``docs/oil-runs.json``, the table ``docs/oil-runs.md`` and the vorticity figure
``docs/oil-vorticity.png`` (free-slip beside no-slip, as the paper's Figs. 7-9).

Per run: per-period maxima of the elevation at 1, 5 and 50 cm from the left wall (mean ± std
over the periods after the first), overturning snapshots (:func:`sphjax.fields.overhangs`),
the bottom boundary layer at 4H from each side wall against eq. 9 (δ99 and δ*, medians over
the snapshots after 2 periods with a strong outer flow, as in ``paper_validation.py``), the
largest volume error over the snapshots (V = V0 Σ 1/(1 + δ) against the still volume L·H),
particles outside the tank, the share of re-run work, the longest chunk and the times.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import resource
import subprocess
import sys
import time

import numpy as np

CASES = {
    "no-slip-1.2": ("no-slip", 1.2, 10),
    "free-slip-1.2": ("free-slip", 1.2, 10),
    "no-slip-0.9": ("no-slip", 0.9, 5),
    "no-slip-1.0": ("no-slip", 1.0, 5),
    # the first case again, run with the compiled pair kernel (the default since it landed;
    # the four above ran on the XLA path)
    "no-slip-1.2-kernel": ("no-slip", 1.2, 10),
}
DEPTH, LENGTH, DX = 0.06, 1.0, 0.002
WALL_BAND = 0.02  # [m]: overhangs closer than this to a side wall are counted as at the wall
OVERHANG_COLUMN = 2.0  # the column width of sphjax.fields.overhangs, in dx (its default)
PROBES = (0.01, 0.05, 0.5)
PROFILE_HEIGHTS = (0.5e-3, 1e-3, 2e-3, 4e-3, 8e-3, 16e-3, 32e-3)  # [m], the bottom profile
SNAPSHOTS_PER_PERIOD = 16
ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def command(case: str, out: str) -> list[str]:
    """The ``sphjax run`` command of a case: the oil defaults, nothing forced."""
    wall, ratio, periods = CASES[case]
    return [
        sys.executable, "-m", "sphjax.cli", "run", "--liquid", "oil", "--dx", str(DX),
        "--wall", wall, "--omega-ratio", str(ratio), "--periods", str(periods),
        "--snapshots", str(SNAPSHOTS_PER_PERIOD * periods), "--no-figures", "--json",
        "--output", os.path.join(out, case + ".h5"),
    ]  # fmt: skip


def _done_steps(checkpoint: str) -> int:
    """Steps a case's checkpoint holds (0 when there is none or it cannot be read yet)."""
    from sphjax.io import read_checkpoint

    try:
        return int(read_checkpoint(checkpoint)["meta"]["done"])
    except (OSError, KeyError, ValueError):
        return 0


def _cpu_seconds(pid: int) -> float | None:
    """CPU seconds (user + system) a live process has used so far, from /proc (Linux)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def run_case(case: str, out: str, poll_s: float = 60.0) -> int:
    """Run or resume one case; its times go to ``OUT/<case>-times.json`` every ``poll_s``
    seconds while it runs (so an interrupted run keeps them) and once more at its end.

    ``timed_steps`` counts the steps advanced under this accounting; ``untimed_steps``, if
    present, those advanced before it (their time is not in ``wall_s``/``cpu_s``)."""
    os.makedirs(out, exist_ok=True)
    cmd = command(case, out)
    checkpoint = os.path.join(out, case + "-checkpoint.h5")
    if os.path.exists(checkpoint):
        cmd.append("--resume")
    env = dict(os.environ, XLA_FLAGS=ONE_THREAD)
    print(" ".join(cmd[2:]), file=sys.stderr, flush=True)
    times_path = os.path.join(out, case + "-times.json")
    times = {"wall_s": 0.0, "cpu_s": 0.0, "invocations": 0, "timed_steps": 0}
    if os.path.exists(times_path):
        with open(times_path) as f:
            times.update(json.load(f))
    base = dict(times)
    start_steps = _done_steps(checkpoint)
    w0 = time.perf_counter()
    last_cpu = 0.0

    def account(cpu: float, steps: int, end: bool = False) -> None:
        now = dict(base, wall_s=base["wall_s"] + time.perf_counter() - w0,
                   cpu_s=base["cpu_s"] + cpu,
                   timed_steps=base["timed_steps"] + max(steps - start_steps, 0),
                   invocations=base["invocations"] + 1, running=not end)  # fmt: skip
        with open(times_path + ".tmp", "w") as f:
            json.dump(now, f)
        os.replace(times_path + ".tmp", times_path)

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with open(os.path.join(out, case + ".json"), "w") as log:
        child = subprocess.Popen(cmd, env=env, stdout=log)
        while True:
            try:
                rc = child.wait(timeout=poll_s)
                break
            except subprocess.TimeoutExpired:
                last_cpu = _cpu_seconds(child.pid) or last_cpu
                account(last_cpu, _done_steps(checkpoint))
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    done = _done_steps(checkpoint) if os.path.exists(checkpoint) else None
    if done is None:  # finished: the checkpoint is gone, the run holds every step
        from sphjax.io import read_result

        done = int(read_result(os.path.join(out, case + ".h5"))["meta"].get("steps", 0))
    account(cpu, done, end=True)
    return rc


# ---- report ---------------------------------------------------------------------------------


def _longest_run(xs, width) -> float:
    """Length [m] of the longest run of adjacent columns ``width`` wide among the column
    centres ``xs`` [m]; 0 for none."""
    cols = sorted({int(round(x / width - 0.5)) for x in xs})
    best = run = 0
    for k, c in enumerate(cols):
        run = run + 1 if k and c == cols[k - 1] + 1 else 1
        best = max(best, run)
    return best * width


def _load(case: str, out: str):
    """(status, scene dict, records t/eta, snapshots, meta) of a finished run or of the
    checkpoint of one under way; None when neither exists."""
    from sphjax.io import read_checkpoint, read_result

    path = os.path.join(out, case + ".h5")
    ck = os.path.join(out, case + "-checkpoint.h5")
    if os.path.exists(path):
        r = read_result(path)
        meta = r["meta"]
        status = "finished"
        if "error" in meta:  # "blow-up: <cause> at step N (t = T s): ..."
            status = "blew up: " + meta["error"].split(": ", 1)[-1].split(";")[0]
        rec = r["records"]
        return status, r["scene"], rec["t"], rec["elevation"], r["snapshots"], meta
    if os.path.exists(ck):
        c = read_checkpoint(ck)
        meta = dict(c["meta"])
        meta["rerun_share"] = meta.get("rerun_steps", 0) / (
            meta["done"] + meta.get("rerun_steps", 0)
        )
        if "longest_chunk" in meta:
            meta["longest_chunk_steps"] = meta["longest_chunk"]
        rec = c["arrays"]["records"]
        status = f"under way: step {meta['done']} of {meta['n_steps']}"
        return status, c["scene"], rec["t"], rec["depth"] - DEPTH, c["arrays"]["snapshots"], meta
    return None


def analyse(case: str, out: str) -> dict | None:
    from paper_validation import _bl_profiles, _thicknesses

    from sphjax import scenes
    from sphjax.fields import layer_edge, overhangs, slips
    from sphjax.sloshing import probe_summary
    from sphjax.theory import blasius_thickness, liquid, omega1, reynolds

    loaded = _load(case, out)
    if loaded is None:
        return None
    status, _, t, eta, snaps, meta = loaded
    wall, ratio, periods = CASES[case]
    oil = liquid("oil")
    scene, _ = scenes.sloshing_tank(
        dx=DX, rho0=oil.rho, mu=oil.mu, omega_ratio=ratio, wall_condition=wall
    )
    period = 2 * math.pi / (ratio * omega1(LENGTH, DEPTH))
    res = dict(case=case, wall=wall, omega_ratio=ratio, periods=periods, status=status)
    res["t_reached"] = float(t[-1]) if len(t) else 0.0
    res["periods_reached"] = res["t_reached"] / period
    res["n_steps"] = int(meta.get("n_steps") or meta.get("steps") or 0)  # of the whole run
    # per-period maxima, the first (start-up) period left out
    late = t > period * (1 - 1e-6)
    if np.any(late):
        res["probes"] = probe_summary(t[late] - period, eta[late], period, PROBES)
    else:  # not past the first period yet
        res["probes"] = {f"{p:g}": {"per_period_max": []} for p in PROBES}
    st, sx, sv, sd, sw = (np.asarray(snaps[k]) for k in ("t", "x", "v", "delta", "vort"))
    res["snapshots"] = len(st)
    found = [
        [f for f in overhangs(sx[i], DX, column=OVERHANG_COLUMN) if f[4]] for i in range(len(st))
    ]  # attached
    over = [float(st[i]) for i in range(len(st)) if found[i]]
    res["overturning_snapshots"] = len(over)
    res["overturning_periods"] = [round(s / period, 2) for s in over]
    # an overhang in a column next to a side wall is the run-up jet folding back onto the
    # wall; one further in is a crest curling over (or the air it traps)
    crest_x = [[f[0] for f in fs if WALL_BAND < f[0] < LENGTH - WALL_BAND] for fs in found]
    crest = [i for i in range(len(st)) if crest_x[i]]
    res["crest_overturning_snapshots"] = len(crest)
    # how far each crest's overhang reaches along the tank: its longest run of adjacent
    # overhanging columns (overhangs() bins in columns of 2 dx); a plunging crest reaches
    # a good part of the depth, a few particles tipping over at a bore's front do not
    extent = [_longest_run(crest_x[i], OVERHANG_COLUMN * DX) for i in crest]
    res["crest_overhang_extent_max"] = max(extent, default=0.0)
    res["crest_overhang_extent_median"] = float(np.median(extent)) if extent else 0.0
    res["crest_overhangs_over_half_depth"] = sum(e >= DEPTH / 2 for e in extent)
    res["crest_overturning_periods"] = [round(float(st[i]) / period, 2) for i in crest]
    res["_crests"] = [(i, crest_x[i]) for i in crest]
    volume = DX * DX * np.sum(1.0 / (1.0 + sd), axis=-1)
    res["volume_error_max"] = float(np.max(np.abs(volume / (LENGTH * DEPTH) - 1.0)))
    outside = (sx[..., 0] < 0) | (sx[..., 0] > LENGTH) | (sx[..., 1] < 0)
    res["particles_outside_max"] = int(np.max(np.sum(outside, axis=-1)))
    re = reynolds(DEPTH, oil.nu)
    strong_late = st > 2 * period
    bl = {}
    for station in (4 * DEPTH, LENGTH - 4 * DEPTH):
        prof = _bl_profiles(scene, sx, sv, station)
        th = np.array([_thicknesses(ys, u, slips(scene)) for ys, u in prof])
        # against the outer flow's own line over the upper half of the local depth
        edge = np.array([layer_edge(ys, u, 0.5 * ys[-1]) for ys, u in prof])
        ok = strong_late & np.isfinite(th[:, 0])
        if not np.any(ok):
            continue
        strong = ok & (np.abs(th[:, 0]) >= 0.5 * np.percentile(np.abs(th[ok, 0]), 90))
        bl[f"{station:g}"] = dict(
            snapshots=int(np.sum(strong)),
            d99_median=float(np.nanmedian(th[strong, 2])),
            d_star_median=float(np.nanmedian(th[strong, 1])),
            edge_median=float(np.nanmedian(edge[strong])),
            # the median profile u/U_e at fixed heights (each snapshot's u over its outer u)
            profile_heights=list(PROFILE_HEIGHTS),
            profile_median=np.nanmedian(
                [np.interp(PROFILE_HEIGHTS, ys, u / u[-1])
                 for (ys, u), k in zip(prof, strong, strict=True) if k], axis=0,
            ).tolist(),
        )  # fmt: skip
    res["bl"] = bl
    res["blasius_eq9_4H"] = blasius_thickness(4 * DEPTH, DEPTH, re)
    for k in ("rerun_steps", "rerun_share", "longest_chunk_steps", "steps", "wall_time_s"):
        if k in meta:
            res[k] = meta[k]
    times_path = os.path.join(out, case + "-times.json")
    if os.path.exists(times_path):
        with open(times_path) as f:
            res["times"] = json.load(f)
    from sphjax.driver import chunk_bound

    res["chunk_bound_steps_max"] = chunk_bound(scene.n_particles, 1)
    res["_draw"] = dict(t=st, x=sx, w=sw, period=period)
    return res


def _vorticity_figure(results, path):
    """Free-slip beside no-slip at ω/ω1 = 1.2, at the same snapshot times (Figs. 7-9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pair = [r for r in results if r["case"] in ("free-slip-1.2", "no-slip-1.2")]
    if len(pair) < 2:
        return False
    n = min(len(r["_draw"]["t"]) for r in pair)
    picks = [i for i in (n // 2, (3 * n) // 4, n - 1) if i >= 0][-3:]
    fig, axes = plt.subplots(len(picks), 2, figsize=(14, 1.6 * len(picks) + 0.6), squeeze=False)
    for col, r in enumerate(sorted(pair, key=lambda r: r["wall"])):
        d = r["_draw"]
        for row, i in enumerate(picks):
            ax = axes[row][col]
            x, w = d["x"][i], d["w"][i]
            ax.scatter(x[:, 0], x[:, 1], c=w, s=0.3, cmap="RdBu_r", vmin=-40,
                       vmax=40)  # fmt: skip
            ax.set_aspect("equal")
            ax.set_xlim(0, LENGTH)
            ax.set_ylim(0, 0.15)
            ax.set_title(f"{r['wall']}, t/T = {d['t'][i] / d['period']:.2f}", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _crest_figure(results, path, per_case=3):
    """Close-ups of the first crests that curl over, per run: the particles within 12 cm
    of the overhanging columns, so that a reader can see what the count counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(r, i, xs) for r in results for i, xs in r["_crests"][:per_case]]
    if not rows:
        return False
    fig, axes = plt.subplots(len(rows), 1, figsize=(7, 1.9 * len(rows)), squeeze=False)
    for ax, (r, i, xs) in zip(axes[:, 0], rows, strict=True):
        d = r["_draw"]
        x = d["x"][i]
        lo, hi = max(0.0, min(xs) - 0.12), min(LENGTH, max(xs) + 0.12)
        m = (x[:, 0] > lo) & (x[:, 0] < hi)
        ax.scatter(x[m, 0], x[m, 1], c=d["w"][i][m], s=1.5, cmap="RdBu_r", vmin=-40, vmax=40)
        ax.set_aspect("equal")
        ax.set_xlim(lo, hi)
        ax.set_ylim(0, 0.13)
        ax.set_title(f"{r['case']}, t/T = {d['t'][i] / d['period']:.2f}", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _markdown(results) -> str:
    lines = [
        "| case | status | periods | η max 1 / 5 / 50 cm [mm] (mean ± std) | overturning "
        "snapshots (crests) | crest overhang: longest, median [mm]; ≥ H/2 "
        "| δ99 / δ* / edge at 4H [mm] (left, right) | eq. 9 at 4H [mm] "
        "| max volume error | particles outside | re-run share | longest chunk [steps] "
        "| wall / CPU [h] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        pr = r["probes"]
        eta = " / ".join(
            f"{pr[k]['mean'] * 1e3:.1f} ± {pr[k]['std'] * 1e3:.1f}"
            for k in ("0.01", "0.05", "0.5")
            if pr[k]["per_period_max"]
        )
        bl = ", ".join(
            f"{b['d99_median'] * 1e3:.1f} / {b['d_star_median'] * 1e3:.1f} / "
            f"{b['edge_median'] * 1e3:.1f}"
            for b in r["bl"].values()
        )
        tm = r.get("times", {})
        cpu = tm.get("cpu_s")
        hours = "-"
        if tm:
            hours = f"{tm['wall_s'] / 3600:.2f} / " + ("-" if cpu is None else f"{cpu / 3600:.2f}")
            timed = tm.get("timed_steps")
            if tm.get("untimed_steps") and timed:  # part of the run was not timed
                hours += f" over {timed} steps"
            if cpu and timed and r["n_steps"]:  # the whole run at the measured cost per step
                hours += f"; whole run ≈ {cpu / timed * r['n_steps'] / 3600:.1f} h CPU"
        share = r.get("rerun_share")
        lines.append(
            f"| {r['case']} | {r['status']} | {r['periods_reached']:.2f} of {r['periods']} "
            f"| {eta or '- (under 2 periods)'} "
            f"| {r['overturning_snapshots']}/{r['snapshots']} "
            f"({r['crest_overturning_snapshots']}) "
            f"| {r['crest_overhang_extent_max'] * 1e3:.0f}, "
            f"{r['crest_overhang_extent_median'] * 1e3:.0f}; "
            f"{r['crest_overhangs_over_half_depth']} | {bl or '-'} "
            f"| {r['blasius_eq9_4H'] * 1e3:.1f} | {r['volume_error_max'] * 100:.3f} % "
            f"| {r['particles_outside_max']} | {'-' if share is None else f'{share:.3f}'} "
            f"| {r.get('longest_chunk_steps', '-')} (bound {r['chunk_bound_steps_max']}) "
            f"| {hours} |"
        )
    return "\n".join(lines) + "\n"


HEADER = """# The paper's oil case at dx = 2 mm

<!-- written by `python benchmarks/oil_runs.py report` (docs/oil-runs.json); do not edit -->

Oil (Re = 920), H/dx = 30 (15 000 particles), renormalised Gaussian, tank-rest start,
rezoned every 0.1 s: `sphjax run --liquid oil --dx 0.002` with its defaults, one XLA thread
(`python benchmarks/oil_runs.py run`). A run still under way is reported from its last
checkpoint (its status says so); repeating the `run` command resumes it. η max: the
per-period maxima of the elevation after the first period. δ99 / δ* / edge: the bottom
layer at 4H from the left and the right wall, medians over the snapshots after 2 periods
with a strong outer flow; δ99 and δ* take the velocity 1.5 dx below the surface as the
outer flow, the edge (`sphjax.fields.layer_edge`) the straight line fitted to the profile
over the upper half of the depth: the wave's velocity grows towards the surface, a shear
that δ99 and δ* count as layer (they are as large with free-slip walls) and the edge does
not. Volume error: the largest |V0 Σ 1/(1 + δ) / (L H) − 1| over the snapshots
(the hydrostatic compression alone is 0.125 %). Re-run share: steps advanced again after a
neighbour overflow or to locate a blow-up, of all steps advanced. Overturning snapshots: those
with liquid attached to the main body above air (`sphjax.fields.overhangs`); in brackets,
those where this happens more than 2 cm from a side wall (a crest curling over, not the
run-up jet folding back onto the wall). Crest overhang: how far the overhang of a crest
reaches along the tank (its longest run of adjacent overhanging columns, 2 dx each), the
longest and the median over those snapshots, and the number of snapshots where it reaches
H/2 = 30 mm or more. Wall / CPU: "over N steps" when the run was
resumed by a later, faster version of sphjax: only the steps that version advanced are
timed, and the whole run is priced at their cost per step. The first four runs summed their
pairs on the XLA path, on a core shared with other jobs (on a quiet core that path takes
10.3 min a period, 1.7 h for 10 periods); no-slip-1.2-kernel is the first case again with
the compiled pair kernel, the default since, on one core beside other work.

"""
FOOTER = """
The paper (§VI-B/C): no-slip oil does not overturn, free-slip oil does; the no-slip boundary
layer is 8 mm thick at 4H, against 7 mm from Blasius (eq. 9 here is the scale √(2xH/Re);
a Blasius layer's δ99 is ≈ 4.9 √(νx/U)).
"""


def _profiles_markdown(results) -> str:
    """The median bottom profiles u/U_e at 4H from the left wall, one row per run."""
    key = f"{4 * DEPTH:g}"
    rows = [(r["case"], r["bl"][key]) for r in results if key in r["bl"]]
    if not rows:
        return ""
    hs = rows[0][1]["profile_heights"]
    lines = [
        "\nThe bottom profile at 4H from the left wall: the median over the same snapshots of "
        "u/U_e (U_e the velocity 1.5 dx below the surface) at heights y above the floor.\n",
        "| case | " + " | ".join(f"y = {h * 1e3:g} mm" for h in hs) + " |",
        "|---|" + "---|" * len(hs),
    ]
    for case, b in rows:
        lines.append(f"| {case} | " + " | ".join(f"{v:.2f}" for v in b["profile_median"]) + " |")
    return "\n".join(lines) + "\n"


def _layer_text(results) -> str:
    """What the bottom layers of the runs at ω/ω1 = 1.2 show against the paper, in numbers."""
    by = {r["case"]: r for r in results}
    ns, fs = by.get("no-slip-1.2"), by.get("free-slip-1.2")
    if ns is None or fs is None or not ns["bl"] or not fs["bl"]:
        return ""
    edges = lambda r: " / ".join(f"{b['edge_median'] * 1e3:.1f}" for b in r["bl"].values())  # noqa: E731
    left = lambda r: r["bl"][f"{4 * DEPTH:g}"]["profile_median"]  # noqa: E731
    pn, pf = left(ns), left(fs)
    return (
        f"\nThe no-slip layer's edge at 4H is {edges(ns)} mm (left / right), against the "
        "paper's 8 mm and Blasius' 7 mm. With free-slip walls the edge is "
        f"{edges(fs)} mm, where there is no wall layer: the outer profile is curved, not "
        "straight, and the edge counts that curvature as layer. So the no-slip edge's "
        "agreement with the paper is suggestive, not a measurement to the millimetre. The "
        "profiles tell the two apart: with no-slip u/U_e rises from "
        f"{pn[0]:.2f} at 0.5 mm to {pn[4]:.2f} at 8 mm, with free-slip it is {pf[0]:.2f} at "
        f"0.5 mm and {pf[4]:.2f} at 8 mm. δ99 and δ* against the velocity below the surface "
        "are as large or larger with free-slip walls as with no-slip, so they measure the "
        "wave's shear, not the layer.\n"
    )


def _overturning_text(results) -> str:
    """What the overhangs of the no-slip and free-slip runs at ω/ω1 = 1.2 show, in numbers."""
    by = {r["case"]: r for r in results}
    ns, fs = by.get("no-slip-1.2"), by.get("free-slip-1.2")
    if ns is None or fs is None:
        return ""
    mm = lambda r, k: f"{r[k] * 1e3:.0f} mm"  # noqa: E731
    return (
        f"\nAt ω/ω1 = 1.2 the no-slip crests do tip over, in {ns['crest_overturning_snapshots']}"
        f" of {ns['snapshots']} snapshots against free-slip's "
        f"{fs['crest_overturning_snapshots']} of {fs['snapshots']} (the close-ups below), so "
        "sphjax does not reproduce the paper's no-slip wave that does not overturn. The "
        "overhangs differ in size as much as in number: the no-slip ones reach at most "
        f"{mm(ns, 'crest_overhang_extent_max')} along the tank (median "
        f"{mm(ns, 'crest_overhang_extent_median')}) and "
        f"{ns['crest_overhangs_over_half_depth'] or 'none'} reach H/2; the free-slip ones "
        "reach up to "
        f"{mm(fs, 'crest_overhang_extent_max')} (median "
        f"{mm(fs, 'crest_overhang_extent_median')}), {fs['crest_overhangs_over_half_depth']} "
        "of them H/2 or more. A no-slip overhang restarted without rezoning, without δ-SPH, "
        "with particle shifting or with half the step tips over all the same, at the front "
        "of a bore ([model notes](model-notes.md), `benchmarks/studies/oil_overhang_trials.py`).\n"
    )


FIGURE = "\n![vorticity, free-slip beside no-slip at the same times](oil-vorticity.png)\n"
CRESTS = """
The first crests counted as overturning, per run (particles coloured by vorticity):

![crests curling over](oil-crests.png)
"""


def _earlier(docs: str) -> dict:
    """The rows of ``docs/oil-runs.json`` by case: what ``report`` keeps for a run whose
    outputs are not in OUT (measured by an earlier version, its files gone)."""
    path = os.path.join(docs, "oil-runs.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return {r["case"]: r for r in json.load(f)["runs"]}


def _cost_text(docs: str) -> str:
    """The step's cost in the sloshing state, from ``docs/oil-cost.json`` (``cost``)."""
    path = os.path.join(docs, "oil-cost.json")
    if not os.path.exists(path):
        return ""
    with open(path) as f:
        c = json.load(f)
    k, x = c["median_ms"]["kernel"], c["median_ms"]["xla"]
    return (
        f"\nThe step's cost in the sloshing state (`{c['command']}`: {c['steps']} steps from "
        f"t = {c['t_start']:.1f} s of the no-slip-1.2-kernel run, each path {c['rounds']} "
        f"times, interleaved, one XLA thread, compilation left out): {k:.1f} ms with the pair "
        f"kernel, {x:.1f} ms on the XLA path, {c['speedup']:.2f}×; 10 periods (504 504 steps) "
        f"at that cost take {c['ten_periods_h']['kernel']:.2f} h and "
        f"{c['ten_periods_h']['xla']:.2f} h of one core.\n"
    )


def report(out: str, docs: str) -> None:
    earlier = _earlier(docs)
    results = [r for c in CASES if (r := analyse(c, out) or earlier.get(c)) is not None]
    drawable = [r for r in results if "_draw" in r]
    os.makedirs(docs, exist_ok=True)
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    with open(os.path.join(docs, "oil-runs.json"), "w") as f:
        json.dump(dict(command="python benchmarks/oil_runs.py report", xla_flags=ONE_THREAD,
                       runs=clean), f, indent=1)  # fmt: skip
    table = _markdown(results)

    # The figures are redrawn when every run's outputs are at hand, else kept as they are.
    def figure_of(draw, name):
        if len(drawable) == len(results):
            return draw(results, os.path.join(docs, name))
        return os.path.exists(os.path.join(docs, name))

    figure = figure_of(_vorticity_figure, "oil-vorticity.png")
    crests = figure_of(_crest_figure, "oil-crests.png")
    text = (
        HEADER
        + table
        + _cost_text(docs)
        + FOOTER
        + _profiles_markdown(results)
        + _layer_text(results)
        + _overturning_text(results)
        + (FIGURE if figure else "")
        + (CRESTS if crests else "")
    )
    with open(os.path.join(docs, "oil-runs.md.tmp"), "w") as f:
        f.write(text)
    os.replace(os.path.join(docs, "oil-runs.md.tmp"), os.path.join(docs, "oil-runs.md"))
    print(table)
    if figure:
        print(f"figure: {os.path.join(docs, 'oil-vorticity.png')}")


def _sloshing_state(out: str):
    """(scene, params, dt, state) of the oil case at the last snapshot of the finished
    no-slip-1.2-kernel run."""
    from sphjax import initial_state
    from sphjax.integrate import stable_dt
    from sphjax.io import read_result
    from sphjax.rezone import with_rezoning
    from sphjax.sloshing import CaseOptions, build_case

    case = build_case(CaseOptions(liquid="oil", dx=DX, wall="no-slip", omega_ratio=1.2))
    dt = float(stable_dt(case.scene, case.params))
    scene = with_rezoning(case.scene, case.rezone_interval, dt)
    snaps = read_result(os.path.join(out, "no-slip-1.2-kernel.h5"))["snapshots"]
    s0 = initial_state(scene, case.params)
    state = dataclasses.replace(
        s0, x=snaps["x"][-1], v=snaps["v"][-1], delta=snaps["delta"][-1], t=snaps["t"][-1]
    )
    return scene, case.params, dt, state


def _timed(scene, params, dt, state, steps: int, backend: str, threads: int = 1) -> float:
    """Seconds a step of ``steps`` steps from ``state``, compilation left out."""
    import jax

    from sphjax import pairs
    from sphjax.driver import run

    old = pairs.BACKEND, pairs.THREADS
    pairs.BACKEND, pairs.THREADS = backend, threads
    jax.clear_caches()  # the backend and threads are read when a step is traced
    try:
        res = run(scene, params, n_steps=steps, dt=dt, state=state, chunk_steps=steps)
    finally:
        pairs.BACKEND, pairs.THREADS = old
    return (res.wall_time - res.compile_time) / steps


def threads_cost(out: str, docs: str, steps: int = 3000, rounds: int = 2) -> dict:
    """One run of the oil case on both cores: the pair kernel's rows split over 2 threads of
    XLA's pool against 1, interleaved (XLA_FLAGS as the caller leaves them: XLA's default
    threading). Writes ``docs/oil-threads.json``."""
    scene, params, dt, state = _sloshing_state(out)
    times = {1: [], 2: []}
    for _ in range(rounds):
        for n in times:
            times[n].append(_timed(scene, params, dt, state, steps, "kernel", n))
            print(f"{n} thread(s): {times[n][-1] * 1e3:.2f} ms a step", flush=True)
    med = {n: float(np.median(v)) for n, v in times.items()}
    data = dict(command="python benchmarks/oil_runs.py threads",
                xla_flags=os.environ.get("XLA_FLAGS", ""), cores=len(os.sched_getaffinity(0)),
                steps=steps, ms_per_step={str(n): [1e3 * x for x in v] for n, v in times.items()},
                median_ms={str(n): 1e3 * v for n, v in med.items()},
                speedup=med[1] / med[2])  # fmt: skip
    with open(os.path.join(docs, "oil-threads.json.tmp"), "w") as f:
        json.dump(data, f, indent=1)
    os.replace(os.path.join(docs, "oil-threads.json.tmp"), os.path.join(docs, "oil-threads.json"))
    return data


def cost(out: str, docs: str, steps: int = 3000, rounds: int = 2) -> dict:
    """The step's cost in the sloshing state, the pair kernel beside the XLA path: from the
    last snapshot of the finished no-slip-1.2-kernel run (t ≈ 10 T), ``steps`` steps per
    backend and round, interleaved, one XLA thread (set by the caller); compilation left
    out. Writes ``docs/oil-cost.json`` and returns it."""
    scene, params, dt, state = _sloshing_state(out)
    times = {"kernel": [], "xla": []}
    for _ in range(rounds):
        for backend in times:
            times[backend].append(_timed(scene, params, dt, state, steps, backend))
            print(backend, f"{times[backend][-1] * 1e3:.2f} ms a step", flush=True)
    med = {k: float(np.median(v)) for k, v in times.items()}
    flags = os.environ.get("XLA_FLAGS", "")
    data = dict(command="python benchmarks/oil_runs.py cost", xla_flags=flags, steps=steps,
                rounds=rounds, t_start=float(state.t),
                ms_per_step={k: [1e3 * x for x in v] for k, v in times.items()},
                median_ms=({k: 1e3 * v for k, v in med.items()}),
                speedup=med["xla"] / med["kernel"],
                ten_periods_h={k: v * 504504 / 3600 for k, v in med.items()})  # fmt: skip
    with open(os.path.join(docs, "oil-cost.json.tmp"), "w") as f:
        json.dump(data, f, indent=1)
    os.replace(os.path.join(docs, "oil-cost.json.tmp"), os.path.join(docs, "oil-cost.json"))
    return data


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["run", "report", "cost", "threads"])
    ap.add_argument(
        "--cases", default=",".join(CASES), help="comma-separated, of " + ", ".join(CASES)
    )
    ap.add_argument("--out", default="sphjax-out/oil", help="runs, checkpoints and their times")
    ap.add_argument("--docs", default="docs", help="where report writes its table and figure")
    a = ap.parse_args(argv)
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    for c in cases:
        if c not in CASES:
            ap.error(f"--cases: {c!r} is not one of {', '.join(CASES)}")
    if a.what == "run":
        return max(run_case(c, a.out) for c in cases)
    if a.what in ("cost", "threads"):
        fn = cost if a.what == "cost" else threads_cost
        print(json.dumps(fn(a.out, a.docs), indent=1))
        return 0
    report(a.out, a.docs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
