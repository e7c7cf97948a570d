"""Fit Monaghan's α to a measured elevation series: Faltinsen, Rognebakke, Lukovsky &
Timokha (2000), J. Fluid Mech. 407, 201-234, Fig. 7 (tests/data/faltinsen_2000_sloshing.csv,
digitised as distributed with PySPH; about 1-2 % of each axis range).

Their tank: breadth 1.73 m, water depth 0.6 m, swayed horizontally with amplitude 0.032 m
and period 1.3 s (ω/ω1 ≈ 1.28); the elevation is measured 0.05 m from a wall. Deep water
(H/L = 0.35): a check of the sway forcing, the probe and the calibration, not of the paper's
shallow case.

The resolution a 2-core CPU allows: dx = 1.73/29 m (10 rows: depth 0.5966 m, 0.6 % shallow
so that the lattice fills the tank exactly; 290 particles), c_s = 10 √(gH) (half the scene
default: Ma ≈ 0.05 at the measured 0.3 m/s wall run-up speeds), tank height 1.1 m. The data
do not say which wall the probe is near nor how the motion started, so the script first
compares, at the starting α, the four combinations of start (tank-rest: x_T = A sin ωt with
the liquid moving with the tank; lab-rest: liquid at rest in the laboratory) and probe wall
(x = 0.05 or L − 0.05) and fits α with the best one.

    python benchmarks/fit_faltinsen.py --t-end 9.8 --iterations 0 \
        --grid 0.02,0.03,0.045,0.06,0.08,0.1          # ~6 min: the α grid (the result)
    python benchmarks/fit_faltinsen.py --t-end 9.8 --iterations 10   # Adam, ~10 min
    python benchmarks/fit_faltinsen.py --t-end 9.8 --iterations 15 --estimator perturbation \
        --members 4                                    # Adam on the ensemble-averaged loss

Measured (2-core CPU, 290 particles, 13 300 steps): the per-period maxima fit best with the
tank-rest start and the probe 0.05 m from the left wall (normalised misfit 0.103 at α = 0.1
against 0.11-0.17 for the other three); no start reproduces the phase of the series itself
(normalised misfit 1.6-2.1 > 1). Over the 10 s record the loss is rough in α (0.078, 0.097,
0.094, 0.098 at α = 0.09, 0.095, 0.1, 0.105) and its pointwise derivative (forward mode:
−145) does not describe it, so Adam from α = 0.1 climbs (loss 0.094 → 0.116 at α = 0.144);
the α grid gives the fit: α = 0.045, normalised misfit 0.061 (27 mm rms of the maxima,
whose rms is 112 mm).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

DATA = os.environ.get(
    "FALTINSEN_CSV",
    str(Path(__file__).resolve().parents[1] / "tests" / "data" / "faltinsen_2000_sloshing.csv"),
)
L, H, A, PERIOD, PROBE = 1.73, 0.6, 0.032, 1.3, 0.05


def merged(path):
    """(t, η): the digitised series with repeated times (3, on steep segments) averaged."""
    rows = np.loadtxt(path, delimiter=",", skiprows=1)
    t, i = np.unique(rows[:, 0], return_inverse=True)
    return t, np.bincount(i, rows[:, 1]) / np.bincount(i)


def case(start, columns, rows, height, alpha):
    from sphjax import scenes
    from sphjax.config import Viscosity

    dx = L / columns
    scene, params = scenes.sloshing_tank(
        length=L,
        depth=rows * dx,
        height=height,
        dx=dx,
        rho0=1000.0,
        mu=1e-3,
        amplitude=A,
        omega=2 * math.pi / PERIOD,
        start=start,
    )
    scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
    c_s = 10.0 * math.sqrt(9.81 * rows * dx)
    return scene, params.replace(alpha=alpha, c_s=c_s)


def scan(t, eta, a):
    """Normalised misfits at the starting α of the four (start, probe wall) combinations:
    one forward run per start, recording both probes."""
    import jax.numpy as jnp

    from sphjax.grad import Objective
    from sphjax.probes import depth_at
    from sphjax.tank import period_maxima

    out = []
    for start in ("tank-rest", "lab-rest"):
        scene, params = case(start, a.columns, a.rows, a.height, a.alpha)
        px = jnp.asarray([PROBE, L - PROBE], params.dtype)
        depth = a.rows * scene.dx
        dt = a.t_end / _steps(scene, params, a.t_end)
        ob = Objective(
            scene,
            params,
            lambda r: jnp.zeros(()),
            names=("alpha",),
            n_steps=_steps(scene, params, a.t_end),
            dt=dt,
            observe=lambda sc, p, s, px=px: {"depth": depth_at(sc, s.x, px)},
            record_every=_record_every(scene, params),
        )
        rec = ob.records()
        for j, x in enumerate((PROBE, L - PROBE)):
            sim = np.interp(t, ob.times, rec["depth"][:, j] - depth)
            series = float(np.mean((sim - eta) ** 2) / np.mean(eta**2))
            m_ref, _, _ = period_maxima(t, eta, PERIOD)
            m_sim, _, _ = period_maxima(ob.times, rec["depth"][:, j] - depth, PERIOD)
            k = min(len(m_ref), len(m_sim))
            maxima = float(np.mean((m_sim[:k] - m_ref[:k]) ** 2) / np.mean(m_ref[:k] ** 2))
            out.append({"start": start, "probe_x": x, "series": series, "maxima": maxima})
            print(
                f"  start {start:9s} probe x = {x:.2f} m, α = {a.alpha}: normalised misfit "
                f"series {series:.3g}, per-period maxima {maxima:.3g}",
                flush=True,
            )
    return out


def grid_scan(scene, params, ref, a):
    """The loss of the fit at a grid of α (forward runs only): over a 10 s record the loss
    is rough in α, so the gradient alone is not a reliable guide (see the report)."""
    import jax.numpy as jnp

    from sphjax.calibration import loss_function
    from sphjax.grad import Objective
    from sphjax.probes import depth_at
    from sphjax.tank import still_depth

    n = _steps(scene, params, a.t_end)
    r = _record_every(scene, params)
    dt = a.t_end / n
    times = (np.arange(1, n // r + 1) * r) * dt
    loss, _, _ = loss_function(ref, times, still_depth(scene), 0.0, PERIOD, 2e-3)
    px = jnp.asarray(ref.probe_x, params.dtype)
    ob = Objective(
        scene,
        params,
        loss,
        names=("alpha",),
        n_steps=n,
        dt=dt,
        observe=lambda sc, p, s: {"depth": depth_at(sc, s.x, px)},
        record_every=r,
    )
    rows = []
    for alpha in [float(v) for v in a.grid.split(",")]:
        rows.append((ob.value({"alpha": alpha}), alpha))
        print(f"  grid: α = {alpha:.4g}: loss {rows[-1][0]:.4g}", flush=True)
    best = min(rows)
    print(f"  grid: best α = {best[1]:.4g} (loss {best[0]:.4g})", flush=True)
    if a.iterations == 0:
        raise SystemExit(0)
    return rows


def _record_every(scene, params):
    from sphjax.integrate import stable_dt

    return max(1, round(PERIOD / 50 / (0.9 * float(stable_dt(scene, params)))))


def _steps(scene, params, t_end):
    from sphjax.integrate import stable_dt

    r = _record_every(scene, params)
    n = math.ceil(t_end / (0.9 * float(stable_dt(scene, params))))
    return math.ceil(n / r) * r


def main(argv=None):
    from sphjax.calibration import Reference, calibrate, plot_fit, write_fit
    from sphjax.tank import period_maxima

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--columns", type=int, default=29)
    ap.add_argument("--rows", type=int, default=10)
    ap.add_argument("--height", type=float, default=1.1)
    ap.add_argument("--alpha", type=float, default=0.1, help="starting α")
    ap.add_argument("--t-end", type=float, default=4.0)
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument(
        "--target",
        choices=["maxima", "series"],
        default="maxima",
        help="fit the per-period maxima (default: insensitive to a phase error of the "
        "start-up) or the whole series",
    )
    ap.add_argument(
        "--grid",
        default="",
        help="first evaluate the loss at these α, e.g. '0.02,0.05,0.1' (--iterations 0: only)",
    )
    ap.add_argument(
        "--estimator",
        choices=["auto", "exact", "perturbation", "tangent"],
        default="auto",
        help="calibrate's gradient estimator (auto: the ensemble perturbation estimate over "
        "records of more than 3000 steps)",
    )
    ap.add_argument("--members", type=int, default=4, help="ensemble members (pairs of runs)")
    ap.add_argument("--output", default="sphjax-out/faltinsen-fit.h5")
    ap.add_argument("--json", default=None, help="also write the summary to this file")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    t, eta = merged(DATA)
    sel = t <= a.t_end
    t, eta = t[sel], eta[sel]
    print(f"{os.path.normpath(DATA)}: {len(t)} samples, t ≤ {t[-1]:.2f} s")
    options = scan(t, eta, a)
    best = min(options, key=lambda o: o[a.target])
    start, x = best["start"], best["probe_x"]
    print(f"the data fit best with start = {start}, probe at x = {x:.2f} m")
    if a.target == "series":
        ref = Reference(DATA, "series", t, eta[:, None], np.array([x]), ("H",))
    else:
        m, _, _ = period_maxima(t, eta, PERIOD)
        ref = Reference(
            DATA, "maxima", np.arange(len(m), dtype=float), m[:, None], np.array([x]), ("H",)
        )
    scene, params = case(start, a.columns, a.rows, a.height, a.alpha)

    def log(e):
        print(f"  iter {e['iteration']:2d} loss {e['loss']:.5g} alpha {e['alpha']:.5g}", flush=True)

    if a.grid:
        grid_scan(scene, params, ref, a)
    fit = calibrate(
        scene,
        params,
        ref,
        names=("alpha",),
        iterations=a.iterations,
        t_end=a.t_end,
        records_per_period=50,
        log=log,
        temperature=2e-3,
        estimator=a.estimator,
        members=a.members,
    )
    write_fit(a.output, fit, scene, params)
    plot_fit(os.path.splitext(a.output)[0] + ".png", fit)
    m_fit, _, _ = period_maxima(fit.t, fit.fitted[:, 0], PERIOD)
    m_ref, _, _ = period_maxima(t, eta, PERIOD)
    summary = {
        "alpha": fit.values["alpha"],
        "alpha_start": a.alpha,
        "target": a.target,
        "loss_start": fit.history[0]["loss"],
        "loss": fit.loss,
        "rms_m": fit.rms,
        "maxima_reference_m": m_ref.tolist(),
        "maxima_fitted_m": m_fit.tolist(),
        "series_rms_misfit_m": float(
            np.sqrt(np.mean((np.interp(t, fit.t, fit.fitted[:, 0]) - eta) ** 2))
        ),
        "reference_rms_m": float(np.sqrt(np.mean(eta**2))),
        "start": start,
        "probe_x": x,
        "options": options,
        "particles": scene.n_particles,
        "dx": scene.dx,
        "steps": fit.n_steps,
        "t_end": a.t_end,
        "wall_time_s": time.perf_counter() - t0,
        "estimator": fit.estimator,
        "members": fit.members,
    }
    summary["command"] = "python benchmarks/fit_faltinsen.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    summary["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    summary["history"] = fit.history
    print(json.dumps(summary, indent=2))
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump(summary, f, indent=1)
        os.replace(a.json + ".tmp", a.json)


if __name__ == "__main__":
    main()
