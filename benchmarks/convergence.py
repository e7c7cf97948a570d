"""Speed against accuracy: per-period maximum wave heights and their phase at the three
probes of the paper (1 cm, 5 cm, 50 cm from the wall), against the finest run, for a grid of
resolution, kernel, sound-speed factor, time-step factor, precision and neighbour skin,
with the wall time and peak memory of each run.

    python benchmarks/convergence.py                 # docs/speed-accuracy.md (an hour, 2 cores)
    python benchmarks/convergence.py --quick         # rows 3 and 6 against 9 (minutes)
    python benchmarks/convergence.py --liquid oil --allow-unstable ...   # oil (same page)

Every configuration runs the excitation frequencies (default ω/ω1 = 1.0 and 1.2) as one
batch (one compiled program), in a subprocess of its own so that its peak memory (max RSS)
is its own. Error measures, over the periods after the first (the first is the start-up):

- height: |mean per-period max − reference| / reference mean, the largest over the probes;
- phase: the phase of the elevation's first harmonic at the excitation frequency (least
  squares fit of a cos ωt + b sin ωt), its largest difference from the reference over the
  probes, as a fraction of the period.

Writes a markdown table to stdout, the rows as JSON (``--json-out``) and a Pareto figure of
error against CPU time (``--figure``; steadier than wall time on a shared machine); prints the
observed order of convergence in dx of the default kernel from the rows series. ``--replot
JSON`` redraws the figure from a JSON written before. ``--json FILE`` writes the table's
figures with the command, XLA_FLAGS and jax version (under the liquid's name), and
``--report FILE`` rewrites the tables of ``docs/speed-accuracy.md`` from such a file (the
glycerine study also gives the presets' table), running nothing:

    python benchmarks/convergence.py --json docs/convergence-glycerine.json
    python benchmarks/convergence.py --report docs/convergence-glycerine.json
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import os
import resource
import subprocess
import sys
import time

import docs_tables
import numpy as np

PROBES = (0.01, 0.05, 0.5)
PAGE = os.path.join(docs_tables.DOCS, "speed-accuracy.md")


def one(cfg: dict) -> dict:
    """Run one configuration (in this process) and return its measurements."""
    import jax

    if cfg["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    import sphjax as sj
    from sphjax import scenes
    from sphjax.kernels import Kernel
    from sphjax.sloshing import run_case
    from sphjax.theory import liquid

    liq = liquid(cfg["liquid"])
    depth = 0.06
    members = []
    for r in cfg["omega_ratios"]:
        scene, params = scenes.sloshing_tank(
            rows=cfg["rows"],
            kernel=Kernel(cfg["kernel"]),
            omega_ratio=r,
            rho0=liq.rho,
            mu=liq.mu,
            wall_condition=cfg["wall"],
            dtype=cfg["dtype"],
        )
        params = params.replace(c_s=cfg["cs_factor"] * math.sqrt(9.81 * depth))
        if cfg.get("delta_sph"):
            params = params.replace(diffusion=cfg["delta_sph"])
        members.append(params)
    scene = scene.replace(skin=cfg["skin"], density_diffusion=bool(cfg.get("delta_sph")))
    t0 = time.perf_counter()
    c0 = time.process_time()
    try:
        case = run_case(
            scene,
            sj.stack_params(members),
            PROBES,
            periods=cfg["periods"],
            snapshots=1,
            records_per_period=200,
            dt_factor=cfg["dt_factor"],
            allow_unstable=cfg.get("allow_unstable", False),
        )
        error = None
    except sj.SimulationError as e:
        case, error = None, str(e)
    out = dict(cfg)
    out.update(
        particles=scene.n_particles,
        wall_s=time.perf_counter() - t0,
        cpu_s=time.process_time() - c0,
        max_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        error=error,
    )
    if case is not None:
        out.update(steps=case.steps, t=case.t.tolist(), eta=case.eta.tolist())
    return out


def _stats(row):
    """Per member and probe: mean per-period max after the first period, first-harmonic
    phase [fraction of a period] over the same periods."""
    from sphjax.tank import period_maxima

    t, eta = np.asarray(row["t"]), np.asarray(row["eta"])
    heights, phases = [], []
    for m in range(len(row["omega_ratios"])):
        period = t[m, -1] / row["periods"]
        n_after = int(round(row["periods"])) - 1
        _, mean, _ = period_maxima(t[m], eta[m], period, n_periods=n_after)
        sel = t[m] > period
        w = 2 * np.pi / period
        basis = np.stack([np.cos(w * t[m, sel]), np.sin(w * t[m, sel])], axis=1)
        coef, *_ = np.linalg.lstsq(basis, eta[m, sel], rcond=None)
        heights.append(mean)
        phases.append(np.arctan2(coef[1], coef[0]) / (2 * np.pi))
    return np.asarray(heights), np.asarray(phases)


def errors(row, ref):
    h, p = _stats(row)
    h0, p0 = _stats(ref)
    dh = np.max(np.abs(h - h0) / np.abs(h0))
    dp = (p - p0 + 0.5) % 1.0 - 0.5
    return float(dh), float(np.max(np.abs(dp)))


CACHE = {"dir": None}  # --cache DIR: one JSON per configuration, reused by later studies


def _launch(cfg):
    path = None
    if CACHE["dir"]:
        key = hashlib.sha1(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]
        path = os.path.join(CACHE["dir"], f"{key}.json")
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    cmd = [sys.executable, __file__, "--one", json.dumps(cfg)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"configuration {cfg} failed:\n{out.stderr[-3000:]}")
    row = json.loads(out.stdout.strip().splitlines()[-1])
    if path:
        os.makedirs(CACHE["dir"], exist_ok=True)
        with open(path + ".tmp", "w") as f:
            json.dump(row, f)
        os.replace(path + ".tmp", path)  # never half-written
    return row


def _label(r) -> str:
    return f"{r['kernel']} H/dx = {r['rows']}" + "".join(
        f" {key}={r[key]}" for key, _, default in LABELLED if r[key] != default
    )


def _orders(rows) -> dict:
    """Observed order in dx of the default kernel: the slope of log(error) against log(dx)
    over the rows series (the default configuration at each resolution)."""
    series = [r for r in rows[1:] if r["kernel"] == "gaussian" and "height_error" in r]
    series = [
        r
        for r in series
        if (r["cs_factor"], r["dt_factor"], r["dtype"], r["skin"]) == (20.0, 1.0, "float32", 0.5)
    ]
    if len(series) < 2:
        return {}
    dx = np.array([0.06 / r["rows"] for r in series])
    out = {}
    for key in ("height_error", "phase_error"):
        e = np.array([max(r[key], 1e-12) for r in series])
        out[key] = float(np.polyfit(np.log(dx), np.log(e), 1)[0])
    return out


def table(entry: dict) -> str:
    """The markdown table of one study (``--json``'s entry for its liquid); the first run is
    the reference."""
    lines = [
        "| kernel | H/dx | N | c_s/√(gH) | Δt factor | dtype | skin [dx] | steps | wall [s] "
        "| CPU [s] | max RSS [MB] | height error | phase error [period] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(entry["runs"]):
        if i == 0:
            dh = dp = "(reference)"
        elif r["error"]:
            dh, dp = f"blew up: {r['error'][:60]}", "-"
        else:
            dh, dp = f"{r['height_error']:.3f}", f"{r['phase_error']:.3f}"
        lines.append(
            f"| {r['kernel']} | {r['rows']} | {r['particles']} | {r['cs_factor']:g} "
            f"| {r['dt_factor']:g} | {r['dtype']} | {r['skin']:g} | {r.get('steps', '-')} "
            f"| {r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['max_rss_mb']:.0f} | {dh} | {dp} |"
        )
    return "\n".join(lines)


def presets_table(entry: dict) -> str:
    """The presets of ``sphjax.sloshing.PRESETS`` with the errors and CPU time of the run of
    the study that has each one's configuration (the default skin and precision)."""
    from sphjax.sloshing import PRESETS

    runs = entry["runs"]

    def find(p):
        for i, r in enumerate(runs):
            if (r["rows"], r["kernel"], r["cs_factor"], r["dt_factor"], r["dtype"], r["skin"]) == (
                p["rows"], p["kernel"], p["sound_speed_factor"], p["dt_factor"], "float32", 0.5
            ):  # fmt: skip
                return i, r
        return None, None

    _, bal = find(PRESETS["balanced"])
    members = len(runs[0]["omega_ratios"])
    lines = [
        f"| preset | H/dx | kernel | N (1 m tank) | height / phase error | CPU time ({members} "
        f"members, {entry['periods']:g} periods) | relative to balanced |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, p in PRESETS.items():
        i, r = find(p)
        tag = name + {"balanced": " (calibrate's default)", "accurate": " (run's default)"}.get(
            name, ""
        )
        if r is None:
            lines.append(f"| {tag} | {p['rows']} | {p['kernel']} | - | (not run) | - | - |")
            continue
        if i == 0:
            err = "(the reference)"
        elif r["error"]:
            err = "blew up"
        else:
            err = f"{r['height_error']:.3f} / {r['phase_error']:.3f}"
        rel = f"{r['cpu_s'] / bal['cpu_s']:.2f}" if bal else "-"
        lines.append(
            f"| {tag} | {r['rows']} | {r['kernel']} | {r['particles']} | {err} "
            f"| {r['cpu_s']:.0f} s | {rel} |"
        )
    return "\n".join(lines)


def report(path: str, page: str) -> None:
    """Rewrite the page's tables that the JSON holds; the glycerine study also gives the
    presets' table."""
    with open(path) as f:
        data = json.load(f)
    render = {liq: table for liq in ("glycerine", "oil")}
    docs_tables.report(path, page, "convergence", render)
    if "glycerine" in data:
        docs_tables.rewrite(
            page, "convergence", "presets", presets_table(data["glycerine"]), path,
            data.get("command"), data.get("xla_flags"), data.get("jax_version"),
            data.get("cores"),
        )  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--replot", metavar="JSON", help="redraw --figure from a --json-out file")
    ap.add_argument("--quick", action="store_true", help="rows 3, 6 against 9, default kernel")
    ap.add_argument("--liquid", default="glycerine")
    ap.add_argument("--wall", default="no-slip")
    ap.add_argument("--omega-ratios", default="1.0,1.2")
    ap.add_argument("--periods", type=float, default=3.0)
    ap.add_argument(
        "--rows", default="3,6,9", help="the resolution series (H/dx; L/dx whole: multiples of 3)"
    )
    ap.add_argument("--ref-rows", type=int, default=12, help="the reference run's H/dx")
    ap.add_argument("--kernels", default="gaussian,wendland-c2")
    ap.add_argument(
        "--variants",
        default="cs_factor=10,dt_factor=0.5,dtype=float64,skin=1.0",
        help="one-at-a-time changes from the default, each at the middle resolution",
    )
    ap.add_argument("--allow-unstable", action="store_true")
    ap.add_argument(
        "--delta-sph",
        type=float,
        default=0.0,
        help="δ-SPH density diffusion in every run (e.g. 0.1 for oil, unstable without it)",
    )
    ap.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="keep each configuration's run in DIR and reuse it (a later study with a finer "
        "reference re-runs only the reference); timings are those of the first run",
    )
    ap.add_argument("--json-out", default="sphjax-out/convergence.json")
    ap.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help="write the table's figures with the command, XLA_FLAGS and jax version here",
    )
    ap.add_argument(
        "--report", default=None, metavar="FILE", help="rewrite the page's tables from this JSON"
    )
    ap.add_argument("--page", default=PAGE, help="the page --report rewrites")
    ap.add_argument("--figure", default="sphjax-out/convergence.png")
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one(json.loads(a.one))))
        return 0
    if a.report:
        report(a.report, a.page)
        return 0
    if a.replot:
        with open(a.replot) as f:
            _figure(json.load(f), a.figure)
        return 0
    CACHE["dir"] = a.cache
    if a.quick:
        a.rows, a.ref_rows, a.kernels, a.variants = "3,6", 9, "gaussian", "cs_factor=10"
    base = dict(
        liquid=a.liquid,
        wall=a.wall,
        omega_ratios=[float(r) for r in a.omega_ratios.split(",")],
        periods=a.periods,
        kernel="gaussian",
        rows=a.ref_rows,
        cs_factor=20.0,
        dt_factor=1.0,
        dtype="float32",
        skin=0.5,  # the scene default (neighbour lists only: the physics does not see it)
        allow_unstable=a.allow_unstable,
        delta_sph=a.delta_sph,
    )
    rows_series = [int(r) for r in a.rows.split(",")]
    cfgs = [
        dict(base, kernel=k, rows=r)
        for k, r in itertools.product(a.kernels.split(","), rows_series)
    ]
    mid = rows_series[len(rows_series) // 2]
    for v in filter(None, a.variants.split(",")):
        key, val = v.split("=")
        val = val if key == "dtype" else float(val)
        cfgs.append(dict(base, rows=mid, **{key: val}))
    print(f"reference: {base['kernel']} H/dx = {a.ref_rows} ...", file=sys.stderr, flush=True)
    ref = _launch(base)
    if ref["error"]:
        raise SystemExit(f"the reference run blew up: {ref['error']}")
    results = [ref]
    for cfg in cfgs:
        r = _launch(cfg)
        results.append(r)
        if not r["error"]:
            r["height_error"], r["phase_error"] = errors(r, ref)
        print(f"{_label(r)}: {r['error'] or 'done'}", file=sys.stderr, flush=True)
    slim = [{k: v for k, v in r.items() if k not in ("t", "eta")} for r in results]
    entry = dict(liquid=a.liquid, wall=a.wall, periods=a.periods, ref_rows=a.ref_rows, runs=slim)
    entry["orders"] = _orders(slim)
    print(table(entry))
    for key, order in entry["orders"].items():
        print(f"\nobserved order in dx ({key}, gaussian, vs H/dx = {a.ref_rows}): {order:.2f}")
    if a.json:
        docs_tables.write_json(
            a.json, dict(docs_tables.meta("convergence", argv, **vars(a)), **{a.liquid: entry})
        )
    os.makedirs(os.path.dirname(a.json_out) or ".", exist_ok=True)
    with open(a.json_out, "w") as f:
        json.dump(slim, f, indent=1)
    _figure(slim, a.figure)
    return 0


# Parameters named in a point's label when they differ from the study's base configuration.
LABELLED = (
    ("cs_factor", "cs", 20.0),
    ("dt_factor", "dt", 1.0),
    ("dtype", "", "float32"),
    ("skin", "skin", 0.5),
)


def _figure(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in (
        (axes[0], "height_error", "per-period max height error"),
        (axes[1], "phase_error", "phase error [period]"),
    ):
        for r in rows:
            if key not in r:
                continue
            marker = "o" if r["kernel"] == "gaussian" else "s"
            ax.loglog(r["cpu_s"], max(r[key], 1e-5), marker, color="C0" if marker == "o" else "C1")
            tag = f"{r['rows']}" + "".join(
                f" {name}{r[key]:g}" if key != "dtype" else f" {r[key]}"
                for key, name, default in LABELLED
                if r[key] != default
            )
            ax.annotate(tag, (r["cpu_s"], max(r[key], 1e-5)), fontsize=7)
        ax.set_xlabel("CPU time [s]")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title("○ Gaussian 3h   □ Wendland C2 (labels: H/dx)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
