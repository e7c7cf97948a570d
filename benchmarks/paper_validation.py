"""The paper's §VI checks at ω/ω1 = 1.2: sunflower oil (Re = 920) and glycerine (Re = 62),
free-slip and no-slip walls (1 m tank, H = 0.06 m, A = 0.03 m, tank-rest start): does the free
surface overturn (free-slip oil should, §IV-B/VI-B; no-slip oil should not, §VI-C; glycerine
never, §VI-E), and how thick is the bottom boundary layer against Blasius (eq. 9: oil 8 mm
measured at 4H from the wall, 7 mm quoted; glycerine about 30 mm mid-tank).

    python benchmarks/paper_validation.py --quick          # rows 3, 1 period: cost check
    python benchmarks/paper_validation.py --allow-unstable --oil-delta-sph 0.1   # all four
    # the docs/validation.md run (oil and glycerine at different sizes, then one table over both):
    python benchmarks/paper_validation.py --cases oil/free-slip,oil/no-slip --oil-rows 15 \\
        --periods 6 --oil-delta-sph 0.1 --allow-unstable
    python benchmarks/paper_validation.py --cases glycerine/no-slip,glycerine/free-slip \\
        --glycerine-rows 12 --periods 4
    python benchmarks/paper_validation.py --report          # table + figures from saved runs
    python benchmarks/paper_validation.py --report --json docs/validation.json   # and its JSON
    python benchmarks/paper_validation.py --report docs/validation.json   # docs/validation.md

Each case runs in a subprocess of its own, one after another, and saves its snapshots
(``OUT/<liquid>-<wall>.npz``) and its measurements (``.json``); a blow-up keeps what ran.
The paper's dx for oil (2 mm, H/dx = 30) is what eq. 7 asks; a coarser oil run is refused
unless ``--allow-unstable`` (the paper stabilised no-slip oil by rezoning every 0.1 s;
``--oil-delta-sph`` / ``--oil-shifting`` / ``--oil-rezone`` are the options here).

Measured per case:

- **Overturning** (:func:`sphjax.fields.overhangs`): a snapshot overturns when some vertical
  column 2 dx wide holds liquid above an air gap taller than 3 dx above liquid (the surface
  is no longer a function y = η(x): a plunging crest or an entrapped pocket, the "overturning
  waves" of §IV-B) with at least 3 particles above the gap connected (links < 2 dx) to the
  main body. The same with only detached particles above (drops, the run-up jet's spray) is
  counted as *detached*, not overturning. Snapshots are taken ``--snapshots-per-period``
  times per period (default 16) so that a transient overturn is not missed; the steepest
  front of the column depth d(x) (the probes' smooth depth, :func:`sphjax.probes.depth_at`,
  every dx) is reported too: max |∂d/∂x|, ∞ for a vertical face.
- **Boundary layer**: the tangential velocity above the bottom (:func:`sphjax.fields.
  bottom_profile`) at x = 4H and L − 4H (oil's station) and L/2 (glycerine's), from dx/4 up
  to the local depth minus 1.5 dx, the outer velocity U_e taken at the top of the profile.
  Thicknesses: δ* (displacement, :func:`sphjax.fields.displacement_thickness`) and δ99 (the
  first height where u/U_e ≥ 0.99). Only snapshots after ``--skip-periods`` periods with a
  strong outer flow (|U_e| ≥ half the 90th percentile of |U_e| there) are used; their
  median and largest values are reported with the tank phase ωt mod 2π at which they were
  taken. Eq. 9, δ ~ √(νx/U) = √(2xH/Re) for U = √(gH)/2, is a scale: for a Blasius layer
  δ* = 1.72 √(νx/U) and δ99 ≈ 4.9 √(νx/U); both are printed against it.
- The probes' per-period maxima (:func:`sphjax.sloshing.probe_summary`), particles, steps,
  wall time, and whether (and when) it blew up.

Figures: ``OUT/<case>.png`` (particles coloured by vorticity at the snapshot of the largest
surface excursion, as the paper's Figs. 7-9, and the BL profiles against the Blasius scale),
``OUT/validation-vorticity.png`` and ``OUT/validation-bl.png`` (all cases).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import docs_tables
import numpy as np

PAGE = os.path.join(docs_tables.DOCS, "validation.md")
CASES = ("oil/free-slip", "oil/no-slip", "glycerine/free-slip", "glycerine/no-slip")
DEPTH, LENGTH, AMPLITUDE, OMEGA_RATIO = 0.06, 1.0, 0.03, 1.2
PROBES = (0.01, 0.05, 0.5)
# Where the paper measured the layer (§VI-C, §VI-E) and what it quotes.
PAPER_BL = {"oil": (4 * DEPTH, 0.008, 0.007), "glycerine": (0.5 * LENGTH, None, 0.030)}


def _parser():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated liquid/wall")
    ap.add_argument("--oil-rows", type=int, default=15, help="H/dx for oil (paper: 30)")
    ap.add_argument("--glycerine-rows", type=int, default=12, help="H/dx for glycerine")
    ap.add_argument("--periods", type=float, default=6.0, help="excitation periods")
    ap.add_argument("--snapshots-per-period", type=int, default=16)
    ap.add_argument("--skip-periods", type=float, default=2.0, help="start-up left out of BL")
    ap.add_argument(
        "--kernel",
        choices=["gaussian", "wendland-c2"],
        default="gaussian",
        help="the paper's Gaussian (default); Wendland C2 needs α ≥ 0.05, a still oil tank at "
        "2 mm is not still with it (docs/model-notes.md)",
    )
    ap.add_argument("--oil-delta-sph", type=float, default=None, metavar="DELTA")
    ap.add_argument("--oil-shifting", type=float, default=None, metavar="A")
    ap.add_argument("--oil-rezone", type=float, default=None, metavar="SECONDS")
    ap.add_argument("--glycerine-delta-sph", type=float, default=None, metavar="DELTA")
    ap.add_argument("--allow-unstable", action="store_true", help="run oil coarser than eq. 7")
    ap.add_argument("--quick", action="store_true", help="rows 3, 1 period (a cost check)")
    ap.add_argument(
        "--report",
        nargs="?",
        const=True,
        default=None,
        metavar="FILE",
        help="analyse saved runs only; with FILE (a --json file), rewrite the table of "
        "docs/validation.md from it instead, analysing nothing",
    )
    ap.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help="also write the table's figures with the command, XLA_FLAGS and jax version here",
    )
    ap.add_argument("--page", default=PAGE, help="the page --report FILE rewrites")
    ap.add_argument(
        "--checkpoint",
        action="store_true",
        help="checkpoint after every snapshot (OUT/<case>-checkpoint.h5): a run stopped "
        "before its end is analysed from there (marked as stopped)",
    )
    ap.add_argument("--out", default="sphjax-out/validation")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    return ap


def _scene(a, liq_name, wall):
    from sphjax import scenes
    from sphjax.checks import check_run
    from sphjax.config import ConfigError
    from sphjax.kernels import Kernel
    from sphjax.theory import liquid, max_stable_reynolds, reynolds

    liq = liquid(liq_name)
    rows = a.oil_rows if liq_name == "oil" else a.glycerine_rows
    scene, params = scenes.sloshing_tank(
        length=LENGTH,
        depth=DEPTH,
        rows=rows,
        rho0=liq.rho,
        mu=liq.mu,
        amplitude=AMPLITUDE,
        omega_ratio=OMEGA_RATIO,
        wall_condition=wall,
        kernel=Kernel(a.kernel),
    )
    forced = []
    try:  # eq. 7: the library's own refusal, with the dx it needs
        check_run(scene, params)
    except ConfigError:
        if not a.allow_unstable:
            raise
        re = reynolds(DEPTH, liq.nu)
        forced.append(f"allow-unstable (Re {re:.0f} > {max_stable_reynolds(DEPTH, scene.dx):.0f})")
    delta = a.oil_delta_sph if liq_name == "oil" else a.glycerine_delta_sph
    if delta is not None:
        scene, params = scene.replace(density_diffusion=True), params.replace(diffusion=delta)
        forced.append(f"δ-SPH {delta:g}")
    if liq_name == "oil" and a.oil_shifting is not None:
        scene, params = scene.replace(shifting=True), params.replace(shift=a.oil_shifting)
        forced.append(f"shifting {a.oil_shifting:g}")
    rezone = a.oil_rezone if liq_name == "oil" else None
    if rezone is not None:
        forced.append(f"rezoning every {rezone:g} s")
    return scene, params, rows, rezone, forced


def run_one(a, case: str) -> None:
    """Run one case in this process and save OUT/<liquid>-<wall>.npz and its run facts."""
    import sphjax as sj
    from sphjax.sloshing import run_case

    liq_name, wall = case.split("/")
    scene, params, rows, rezone, forced = _scene(a, liq_name, wall)
    n_snap = max(1, round(a.periods * a.snapshots_per_period))
    tag = f"{liq_name}-{wall}"
    print(
        f"{case}: H/dx = {rows}, {scene.n_particles} particles, {a.kernel}, {a.periods:g} "
        f"periods, {n_snap} snapshots; {', '.join(forced) or 'nothing forced'}",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()
    last = [t0]
    os.makedirs(a.out, exist_ok=True)
    ck = os.path.join(a.out, tag + "-checkpoint.h5") if a.checkpoint else None
    start = dict(case=case, rows=rows, kernel=a.kernel, periods=a.periods, forced=forced)
    with open(os.path.join(a.out, tag + "-start.json"), "w") as f:
        json.dump(dict(start, started=time.time(), particles=scene.n_particles), f)

    def progress(done, total):
        now = time.perf_counter()
        if now - last[0] > 60 or done == total:
            last[0] = now
            print(f"  step {done}/{total} ({now - t0:.0f} s)", file=sys.stderr, flush=True)

    error = None
    try:
        cr = run_case(
            scene,
            params,
            PROBES,
            periods=a.periods,
            snapshots=n_snap,
            records_per_period=100,
            rezone_interval=rezone,
            progress=progress,
            checkpoint=ck,
            allow_unstable=a.allow_unstable,
        )
    except sj.SimulationError as e:
        error, cr = str(e), e.case
    wall_s = time.perf_counter() - t0
    facts = dict(
        case=case,
        liquid=liq_name,
        wall=wall,
        rows=rows,
        dx=scene.dx,
        kernel=a.kernel,
        particles=scene.n_particles,
        periods=a.periods,
        forced=forced,
        wall_s=wall_s,
        error=error,
        steps=int(cr.steps) if cr is not None else 0,
        dt=float(np.asarray(cr.dt).ravel()[0]) if cr is not None else None,
        period=float(np.asarray(cr.period).ravel()[0]) if cr is not None else None,
    )
    arrays = {}
    if cr is not None:
        arrays = {"t": cr.t, "eta": cr.eta}
        for k, v in (cr.snapshots or {}).items():
            arrays["snap_" + k] = np.asarray(v)
    np.savez_compressed(os.path.join(a.out, tag + ".npz"), facts=json.dumps(facts), **arrays)
    print(f"{case}: {'blew up: ' + error if error else 'ran'} in {wall_s:.0f} s", file=sys.stderr)


# ---- analysis -----------------------------------------------------------------------------


def _bl_profiles(scene, xs, vs, station):
    """u(y) at ``station`` for every snapshot, from dx/4 to the local depth − 1.5 dx (40
    points each), with the heights used."""
    import jax.numpy as jnp

    from sphjax.fields import bottom_profile
    from sphjax.probes import depth_at

    out = []
    for x, v in zip(xs, vs, strict=True):
        d = float(depth_at(scene, jnp.asarray(x), jnp.asarray([station]))[0])
        top = max(d - 1.5 * scene.dx, 2 * scene.dx)
        ys = np.linspace(0.25 * scene.dx, top, 40)
        u = np.asarray(bottom_profile(scene, jnp.asarray(x), jnp.asarray(v), station, ys))
        out.append((ys, u))
    return out


def _thicknesses(ys, u, slip=False):
    from sphjax.fields import displacement_thickness

    ue = u[-1]
    d_star = displacement_thickness(ys, u, slip=slip)
    if not np.isfinite(ue) or abs(ue) < 1e-6:
        return ue, float("nan"), float("nan")
    above = np.flatnonzero(u / ue >= 0.99)
    d99 = float(ys[above[0]]) if len(above) else float(ys[-1])
    return float(ue), d_star, d99


def _from_checkpoint(a, case, path) -> bool:
    """Save the npz of a run that was stopped before its end from its last checkpoint."""
    from sphjax.io import read_checkpoint

    tag = case.replace("/", "-")
    ck_path = os.path.join(a.out, tag + "-checkpoint.h5")
    start_path = os.path.join(a.out, tag + "-start.json")
    if not (os.path.exists(ck_path) and os.path.exists(start_path)):
        return False
    with open(start_path) as f:
        start = json.load(f)
    ck = read_checkpoint(ck_path)
    meta, arr = ck["meta"], ck["arrays"]
    omega = float(np.asarray(ck["params"]["omega"]))
    facts = dict(
        case=case,
        liquid=case.split("/")[0],
        wall=case.split("/")[1],
        rows=start["rows"],
        dx=ck["scene"]["dx"],
        kernel=start["kernel"],
        particles=start["particles"],
        periods=start["periods"],
        forced=start["forced"],
        wall_s=os.path.getmtime(ck_path) - start["started"],
        error=f"stopped at step {meta['done']} of {meta['n_steps']} (time limit); analysed "
        "from its last checkpoint",
        steps=int(meta["done"]),
        dt=None,
        period=2 * math.pi / omega,
    )
    rec = arr.get("records") or {}
    arrays = {"t": rec.get("t", np.zeros(0)), "eta": rec.get("depth", np.zeros((0, 3))) - DEPTH}
    for k, v in (arr.get("snapshots") or {}).items():
        arrays["snap_" + k] = np.asarray(v)
    np.savez_compressed(path, facts=json.dumps(facts), **arrays)
    return True


def analyse(a, case: str) -> dict | None:
    """Measurements of a saved case (None if it was not run)."""
    import jax.numpy as jnp

    from sphjax.fields import overhangs, slips
    from sphjax.probes import depth_at
    from sphjax.sloshing import probe_summary
    from sphjax.theory import blasius_thickness, liquid, reynolds

    liq_name, wall = case.split("/")
    path = os.path.join(a.out, f"{liq_name}-{wall}.npz")
    if not os.path.exists(path):
        if not _from_checkpoint(a, case, path):
            return None
    z = np.load(path)
    facts = json.loads(str(z["facts"]))
    rows_saved = facts["rows"]
    if liq_name == "oil":
        a.oil_rows = rows_saved
    else:
        a.glycerine_rows = rows_saved
    a.kernel = facts["kernel"]
    scene, _, _, _, _ = _scene(
        argparse.Namespace(**{**vars(a), "allow_unstable": True}), liq_name, wall
    )
    res = dict(facts)
    if "snap_t" not in z.files:
        return res
    period = facts["period"]
    st, sx, sv, sw = z["snap_t"], z["snap_x"], z["snap_v"], z["snap_vort"]
    res["snapshots"] = len(st)
    res["probes"] = probe_summary(z["t"], z["eta"], period, PROBES) if len(z["t"]) else {}
    # overturning
    grid = jnp.asarray(np.arange(0.0, LENGTH + 1e-9, scene.dx))
    over, detached, slopes, excursion = [], [], [], []
    inner = (np.asarray(grid) > 0.1 * LENGTH) & (np.asarray(grid) < 0.9 * LENGTH)
    by_gap = {g: 0 for g in (2.0, 4.0)}  # the detector's sensitivity to its gap threshold
    for i in range(len(st)):
        for g in by_gap:
            by_gap[g] += any(f[4] for f in overhangs(sx[i], scene.dx, gap=g))
        found = overhangs(sx[i], scene.dx)
        att = [f for f in found if f[4]]
        if att:
            over.append(dict(t=float(st[i]), period=float(st[i] / period), columns=att))
        elif found:
            detached.append(float(st[i]))
        d = np.asarray(depth_at(scene, jnp.asarray(sx[i]), grid))
        slopes.append(float(np.max(np.abs(np.diff(d))) / scene.dx))
        excursion.append(float(np.max(np.abs(d[inner] - DEPTH))))
    res["overturning"] = dict(
        snapshots=len(over),
        times=[o["t"] for o in over],
        periods=[round(o["period"], 3) for o in over],
        x=[[round(c[0], 3) for c in o["columns"]] for o in over],
        detached_only_snapshots=len(detached),
        snapshots_gap_2dx=by_gap[2.0],
        snapshots_gap_4dx=by_gap[4.0],
        max_front_slope=max(slopes),
        max_front_slope_t=float(st[int(np.argmax(slopes))]),
    )
    # The figure's snapshot: the largest excursion of the column depth from H away from the
    # side walls (0.1 L to 0.9 L: the bores, not the run-up jets), after the start-up.
    excursion = np.where(st > a.skip_periods * period, excursion, -1.0)
    res["figure_snapshot"] = int(np.argmax(excursion))
    res["max_excursion_inner"] = float(np.max(excursion))
    # boundary layer
    liq = liquid(liq_name)
    re = reynolds(DEPTH, liq.nu)
    late = st > a.skip_periods * period
    omega = 2 * np.pi / period
    bl = {}
    profiles = {}
    for station in (4 * DEPTH, 0.5 * LENGTH, LENGTH - 4 * DEPTH):
        prof = _bl_profiles(scene, sx, sv, station)
        th = np.array([_thicknesses(ys, u, slips(scene)) for ys, u in prof])
        ue = th[:, 0]
        ok = late & np.isfinite(ue)
        if not np.any(ok):
            continue
        strong = ok & (np.abs(ue) >= 0.5 * np.percentile(np.abs(ue[ok]), 90))
        xw = min(station, LENGTH - station)
        key = f"{station:g}"
        bl[key] = dict(
            distance_from_wall=xw,
            blasius_eq9=blasius_thickness(xw, DEPTH, re),
            snapshots=int(np.sum(strong)),
            phases=[round(float((omega * t) % (2 * np.pi)), 2) for t in st[strong]],
            ue_median=float(np.median(np.abs(ue[strong]))),
            d_star_median=float(np.nanmedian(th[strong, 1])),
            d_star_max=float(np.nanmax(th[strong, 1])),
            d99_median=float(np.nanmedian(th[strong, 2])),
            d99_max=float(np.nanmax(th[strong, 2])),
        )
        u_e = bl[key]["ue_median"]
        bl[key]["blasius_measured_ue"] = math.sqrt(liq.nu * xw / u_e) if u_e > 0 else None
        profiles[key] = [(prof[i], th[i]) for i in np.flatnonzero(strong)]
    res["bl"] = bl
    res["_draw"] = dict(
        scene=scene,
        x=sx[res["figure_snapshot"]],
        w=sw[res["figure_snapshot"]],
        t=float(st[res["figure_snapshot"]]),
        profiles=profiles,
        over=over,
    )
    return res


def _case_figure(r, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 2.8), gridspec_kw=dict(width_ratios=[4, 1]))
    _vort_panel(ax, r)
    _bl_panel(bx, r)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _station(r):
    return f"{PAPER_BL[r['liquid']][0]:g}"


def _vort_panel(ax, r, colorbar=True):
    d = r["_draw"]
    w = d["w"]
    lim = float(np.percentile(np.abs(w), 98)) or 1.0
    sc = ax.scatter(d["x"][:, 0], d["x"][:, 1], c=w, s=1.5, cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_aspect("equal")
    ax.set_xlim(0, LENGTH)
    ax.set_ylim(0, 0.16)
    ot = r["overturning"]
    ax.set_title(
        f"{r['case']}, H/dx = {r['rows']}, t = {d['t']:.2f} s: overturning in "
        f"{ot['snapshots']}/{r['snapshots']} snapshots",
        fontsize=9,
    )
    ax.axvline(float(_station(r)), color="k", lw=0.5, ls=":")
    if colorbar:
        plt = ax.figure
        plt.colorbar(sc, ax=ax, label="ω [1/s]", fraction=0.02, pad=0.01)


def _bl_panel(ax, r):
    key = _station(r)
    if key not in r["bl"]:
        return
    b = r["bl"][key]
    for (ys, u), th in r["_draw"]["profiles"][key]:
        ax.plot(np.r_[0.0, u / th[0]], 1e3 * np.r_[0.0, ys], color="0.6", lw=0.5)
    ax.set_ylim(0, None)
    ax.axhline(1e3 * b["blasius_eq9"], color="C3", label=f"eq. 9 {1e3 * b['blasius_eq9']:.1f}")
    ax.axhline(1e3 * b["d_star_median"], color="C0", ls="--", label="δ* median")
    ax.axhline(1e3 * b["d99_median"], color="C2", ls="--", label="δ99 median")
    quoted = PAPER_BL[r["liquid"]][1] or PAPER_BL[r["liquid"]][2]
    ax.axhline(1e3 * quoted, color="k", ls=":", label=f"paper {1e3 * quoted:.0f} mm")
    ax.set_xlim(-0.2, 1.3)
    ax.set_xlabel("u / U_e")
    ax.set_ylabel("y [mm]")
    ax.set_title(f"x = {float(key):g} m, {b['snapshots']} snapshots", fontsize=9)
    ax.legend(fontsize=6, loc="upper left")


def _summary_figures(results, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in results if r and "_draw" in r]
    if not done:
        return
    fig, axes = plt.subplots(len(done), 1, figsize=(9, 1.9 * len(done)), squeeze=False)
    for ax, r in zip(axes[:, 0], done, strict=True):
        _vort_panel(ax, r)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "validation-vorticity.png"), dpi=80)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(done), figsize=(2.6 * len(done), 3), squeeze=False)
    for ax, r in zip(axes[0], done, strict=True):
        _bl_panel(ax, r)
        ax.set_title(f"{r['case']}\n" + ax.get_title(), fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "validation-bl.png"), dpi=80)
    plt.close(fig)


def _table(results):
    """The markdown table of the cases' measurements (``--json``'s ``validation`` entry)."""
    lines = [
        "| case | H/dx | N | forced | steps | wall [s] | outcome | overturning snapshots "
        "(periods) | detached-only | max front slope | η max 1/5/50 cm [mm] | station | "
        "U_e [m/s] | δ* med/max [mm] | δ99 med/max [mm] | eq. 9 [mm] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if r is None:
            continue
        outcome = "ran" if not r["error"] else "blew up: " + r["error"][:70]
        if (r["error"] or "").startswith("stopped"):
            outcome = r["error"].split(" (")[0]
        ot = r.get("overturning")
        if ot is None:
            lines.append(
                f"| {r['case']} | {r['rows']} | {r['particles']} | {'; '.join(r['forced'])} | "
                f"{r['steps']} | {r['wall_s']:.0f} | {outcome} | - | - | - | - | - | - | - | - "
                "| - |"
            )
            continue
        per = ", ".join(f"{p:.2f}" for p in ot["periods"][:6])
        per += " …" if len(ot["periods"]) > 6 else ""
        probes = r.get("probes") or {}
        eta = "/".join(f"{1e3 * probes[f'{p:g}']['mean']:.0f}" for p in PROBES) if probes else "-"
        key = _station(r)
        nan = dict.fromkeys(("ue_median", "d_star_median", "d_star_max", "d99_median"), np.nan)
        b = r["bl"].get(key) or dict(nan, d99_max=np.nan, blasius_eq9=np.nan)
        lines.append(
            f"| {r['case']} | {r['rows']} | {r['particles']} | {'; '.join(r['forced']) or '-'} "
            f"| {r['steps']} | {r['wall_s']:.0f} | {outcome} | {ot['snapshots']}/"
            f"{r['snapshots']} ({per}) | {ot['detached_only_snapshots']} | "
            f"{ot['max_front_slope']:.2f} | {eta} | {float(key):g} m | {b['ue_median']:.2f} | "
            f"{1e3 * b['d_star_median']:.1f}/{1e3 * b['d_star_max']:.1f} | "
            f"{1e3 * b['d99_median']:.1f}/{1e3 * b['d99_max']:.1f} | "
            f"{1e3 * b['blasius_eq9']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    a = _parser().parse_args(argv)
    if isinstance(a.report, str):
        docs_tables.report(a.report, a.page, "paper_validation", {"validation": _table})
        return 0
    if a.quick:
        a.oil_rows = a.glycerine_rows = 3
        a.periods, a.skip_periods = 1.0, 0.0
        a.allow_unstable = True
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    for c in cases:
        if c not in CASES:
            raise SystemExit(f"unknown case {c!r}: choose from {', '.join(CASES)}")
    if a.child:
        run_one(a, a.child)
        return 0
    os.makedirs(a.out, exist_ok=True)
    if not a.report:
        base = sys.argv[1:] if argv is None else list(argv)
        for c in cases:
            cmd = [sys.executable, os.path.abspath(__file__), *base, "--child", c]
            rc = subprocess.run(cmd).returncode
            if rc != 0:
                print(f"{c}: the run exited with status {rc}", file=sys.stderr)
    results = []
    for c in cases:
        r = analyse(a, c)
        results.append(r)
        if r is not None and "_draw" in r:
            _case_figure(r, os.path.join(a.out, c.replace("/", "-") + ".png"))
    _summary_figures(results, a.out)
    print(_table(results))
    slim = [{k: v for k, v in r.items() if k != "_draw"} for r in results if r is not None]
    with open(os.path.join(a.out, "validation.json"), "w") as f:
        json.dump(slim, f, indent=1)
    if a.json:
        meta = docs_tables.meta("paper_validation", argv, **vars(a))
        docs_tables.write_json(a.json, dict(meta, validation=slim))
    return 0


if __name__ == "__main__":
    sys.exit(main())
