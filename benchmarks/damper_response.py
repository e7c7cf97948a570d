"""The paper's tank as a tuned liquid damper: response curves of the structure under it.

The tank (L = 1 m, H = 0.06 m, glycerine, no-slip walls) rides a structure tuned to its first
sloshing mode (ω_s = ω1), damped at ζ_s = 2 %, pushed by F0/M sin(ωt) (F0/M = 0.005 m/s²,
ramped in over 2 periods). One batch per mass ratio μ = 0 (the bare structure: the liquid's
load left out), 0.02 and 0.05, over ω/ω1 = 0.8-1.2, for 10 periods, the statistics over the
last 3: the structure's per-period maximum |X|, the tank's absolute acceleration,
the liquid's base shear and E_d per cycle, and the damping ratio the liquid adds
(:func:`sphjax.sweep.run_sweep`). The bare structure is checked against its equation of
motion integrated here over the same ramped force (Runge-Kutta, 4000 steps a period, the
same windows: 10 periods are not steady at ζ_s = 2 %, whose transient decays over 1/(ζ_s ω)
≈ 8 periods) and shown beside its steady closed form X = (F0/M) / |ω_s² − ω² + 2iζ_s ω_s ω|;
Den Hartog's optimal tuning and damping for the equivalent tuned-mass damper (the first
mode's sloshing mass, μ m1/m_l) are given beside.

    python benchmarks/damper_response.py --json docs/damper.json       # ≈ 25 min of one core
    python benchmarks/damper_response.py --report docs/damper.json     # docs/damper.md

Each mass ratio's batch is kept in the JSON as it finishes; a rerun with the same ``--json``
skips those already there. ``--rows`` sets H/dx (default 6); ``--quick`` runs three
frequencies and two mass ratios at H/dx = 3 for 4 periods.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from docs_tables import DOCS, add_arguments, markdown_table, meta, report, write_json  # noqa: E402

from sphjax import scenes  # noqa: E402
from sphjax.config import Start  # noqa: E402
from sphjax.sweep import run_sweep, sweep_params  # noqa: E402
from sphjax.theory import den_hartog, omega1, sloshing_mass, structure_response  # noqa: E402

LENGTH, DEPTH, RHO, MU = 1.0, 0.06, 1261.0, 0.934
ZETA, FORCE = 0.02, 0.005
RATIOS = (0.8, 0.9, 1.0, 1.1, 1.2)
MASS_RATIOS = (0.0, 0.02, 0.05)
PERIODS, STEADY = 10, 3
RAMP_PERIODS = 2.0


def bare_response(ratio: float, periods: int, steady: int) -> float:
    """The bare structure's mean per-period maximum |X| [m] over the last ``steady`` of
    ``periods`` periods, from rest under the ramped F0/M r(t) sin(ωt) (sphjax.motion's
    quintic ramp): its equation of motion by fourth-order Runge-Kutta."""
    ws = omega1(LENGTH, DEPTH)
    w = ratio * ws
    period = 2 * math.pi / w
    n = 4000

    def rhs(t, y):
        s = min(t / (RAMP_PERIODS * period), 1.0)
        f = FORCE * s**3 * (10 - 15 * s + 6 * s * s) * math.sin(w * t)
        return np.array([y[1], f - ws * ws * y[0] - 2 * ZETA * ws * y[1]])

    y, h, peaks = np.zeros(2), period / n, []
    for k in range(periods):
        top = 0.0
        for j in range(n):
            t = (k * n + j) * h
            k1 = rhs(t, y)
            k2 = rhs(t + h / 2, y + h / 2 * k1)
            k3 = rhs(t + h / 2, y + h / 2 * k2)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + rhs(t + h, y + h * k3))
            top = max(top, abs(y[0]))
        peaks.append(top)
    return float(np.mean(peaks[-steady:]))


def batch(mu: float, ratios, rows: int, periods: int, steady: int) -> dict:
    """One mass ratio's members over ``ratios``: the sweep's statistics per member."""
    w1 = omega1(LENGTH, DEPTH)
    scene, params = scenes.sloshing_tank(
        length=LENGTH, depth=DEPTH, rows=rows, rho0=RHO, mu=MU, amplitude=0.0, omega=w1,
        start=Start.RAMP, ramp_periods=RAMP_PERIODS, structure=True, structure_omega=w1,
        structure_damping=ZETA, mass_ratio=mu, structure_force=FORCE,
    )  # fmt: skip
    members = sweep_params(scene, params, ratios)
    sw = run_sweep(scene, members, (0.01, 0.5), periods=periods, steady_periods=steady,
                   records_per_period=200, mesh=None)  # fmt: skip
    rows_out = []
    for i, r in enumerate(ratios):
        steady_x = FORCE / w1**2 * structure_response(LENGTH, DEPTH, w1, ZETA, 0.0, r * w1)
        rows_out.append(dict(
            omega_ratio=r, **{k: float(v[i]) for k, v in sw.loads.items()},
            eta_wall=float(sw.mean[i, 0]), bare_steady=steady_x,
            bare_ode=bare_response(r, periods, steady),
        ))  # fmt: skip
    return dict(mass_ratio=mu, rows=rows, periods=periods, steady_periods=steady,
                wall_s=sw.wall_time, steps=sw.steps, members=rows_out)  # fmt: skip


def _cell(v, fmt):
    return "–" if v is None or not math.isfinite(v) else format(v, fmt)


def response_table(batches) -> str:
    ratios = [m["omega_ratio"] for m in batches[0]["members"]]
    cols = ["μ", *[f"ω/ω1 = {r:g}" for r in ratios], "peak", "ζ added at ω1"]
    rows = []
    for b in batches:
        x = [m["structure_x"] * 1e3 for m in b["members"]]
        at1 = [m["zeta_added"] for m in b["members"] if abs(m["omega_ratio"] - 1) < 1e-9]
        rows.append([f"{b['mass_ratio']:g}", *[_cell(v, ".2f") for v in x],
                     _cell(max(x), ".2f"), _cell(at1[0] if at1 else None, ".3f")])  # fmt: skip
    for key, name in (("bare_ode", "0, its equation of motion"),
                      ("bare_steady", "0, steady closed form")):  # fmt: skip
        bare = [m[key] * 1e3 for m in batches[0]["members"]]
        rows.append([name, *[_cell(v, ".2f") for v in bare], _cell(max(bare), ".2f"), "–"])
    return markdown_table(
        "The structure's mean per-period maximum |X| [mm] over the last periods, by mass "
        "ratio μ and excitation frequency:", cols, rows)  # fmt: skip


def den_hartog_table(batches) -> str:
    m1 = sloshing_mass(LENGTH, DEPTH)
    rows = []
    for b in batches:
        mu = b["mass_ratio"]
        if mu == 0:
            continue
        f, z = den_hartog(mu * m1)
        rows.append([f"{mu:g}", f"{mu * m1:.4f}", f"{f:.4f}", f"{z:.3f}",
                     f"{math.sqrt(1 + 2 / (mu * m1)):.1f}"])  # fmt: skip
    cols = ["μ", "μ m1/m_l", "Den Hartog's tuning ω_d/ω_s", "its damping ζ_d",
            "its peak amplification"]  # fmt: skip
    return markdown_table(
        f"Den Hartog's optimum for the equivalent tuned-mass damper (m1/m_l = {m1:.3f}):",
        cols, rows)  # fmt: skip


RENDER = {"response": lambda b: response_table(b) + "\n" + den_hartog_table(b)}


def figure(batches, path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 3.6))
    ax, bx = fig.subplots(1, 2)
    for b in batches:
        r = [m["omega_ratio"] for m in b["members"]]
        label = "bare structure" if b["mass_ratio"] == 0 else f"μ = {b['mass_ratio']:g}"
        ax.plot(r, [m["structure_x"] * 1e3 for m in b["members"]], "o-", label=label)
        bx.plot(r, [m["structure_acc"] for m in b["members"]], "o-", label=label)
    w1 = omega1(LENGTH, DEPTH)
    fine = np.linspace(min(r), max(r), 200)
    ax.plot(fine, [FORCE / w1**2 * structure_response(LENGTH, DEPTH, w1, ZETA, 0.0, q * w1)
                   * 1e3 for q in fine], "k:", lw=1, label="bare, steady")  # fmt: skip
    ax.plot(r, [m["bare_ode"] * 1e3 for m in batches[0]["members"]], "k+", ms=9,
            label="bare, its equation of motion")  # fmt: skip
    ax.set_ylabel("structure |X|, per-period max [mm]")
    bx.set_ylabel("absolute acceleration [m/s²]")
    for a in (ax, bx):
        a.set_xlabel("ω/ω1 (ω_s = ω1)")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=6)
    ap.add_argument("--quick", action="store_true", help="H/dx = 3, 3 frequencies, 2 μ")
    ap.add_argument("--figure", default=os.path.join(DOCS, "damper-response.png"))
    add_arguments(ap, os.path.join(DOCS, "damper.md"))
    a = ap.parse_args(argv)
    if a.report:
        report(a.report, a.page, "damper_response", RENDER)
        with open(a.report) as f:
            figure(json.load(f)["response"], a.figure)
        return 0
    ratios, masses = (RATIOS[1::2], MASS_RATIOS[::3]) if a.quick else (RATIOS, MASS_RATIOS)
    rows, periods, steady = (3, 4, 2) if a.quick else (a.rows, PERIODS, STEADY)
    done = []
    if a.json and os.path.exists(a.json):
        with open(a.json) as f:
            done = [b for b in json.load(f).get("response", []) if b["rows"] == rows]
    for mu in masses:
        if any(b["mass_ratio"] == mu for b in done):
            continue
        done.append(batch(mu, ratios, rows, periods, steady))
        print(json.dumps(done[-1]), flush=True)
        if a.json:  # each batch kept as it finishes: a rerun goes on from here
            done.sort(key=lambda b: b["mass_ratio"])
            args = {k: v for k, v in vars(a).items() if k != "figure"}  # no machine path
            write_json(a.json, dict(meta("damper_response", argv, **args), response=done))
    print(response_table(done), den_hartog_table(done), sep="\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
