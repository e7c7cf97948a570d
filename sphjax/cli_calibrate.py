"""``sphjax calibrate``: fit α (or μ, ω, A, c_s) of the tank case to reference wave heights.

    sphjax calibrate --reference ref.csv --alpha 0.1 --fit alpha --iterations 30

The case options are those of ``sphjax run``; the probes are the reference's. Writes the fit
(HDF5, atomic) and a figure (loss history, fitted against reference series); ``--json``
prints a machine-readable summary.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

from .config import ConfigError

__all__ = ["register", "cmd_calibrate"]


def register(subparsers) -> None:
    from .sloshing import add_case_arguments

    c = subparsers.add_parser(
        "calibrate", help="fit α, μ, ω, A or c_s to reference wave heights (Adam, gradients)"
    )
    add_case_arguments(c, output="sphjax-out/fit.h5")
    c.add_argument(
        "--reference",
        required=True,
        help="CSV (t or period column, then one column per probe) or HDF5 (t, elevation, "
        "probe_x; the layout sphjax run writes) reference wave heights",
    )
    c.add_argument(
        "--reference-probes",
        default="",
        help="map CSV columns to probe positions [m], e.g. 'H=0.05,B=1.68'",
    )
    c.add_argument("--fit", default="alpha", help="parameters to fit, comma-separated")
    c.add_argument("--omega", type=float, default=None, help="sway ω [rad/s] (over --omega-ratio)")
    c.add_argument("--mu", type=float, default=None, help="starting μ [Pa s] (over the liquid's)")
    c.add_argument("--iterations", type=int, default=30, help="Adam iterations")
    c.add_argument("--learning-rate", type=float, default=0.2, help="Adam step in log-parameter")
    c.add_argument("--t-end", type=float, default=None, help="run duration [s] (default: ref)")
    c.add_argument("--fit-from", type=float, default=0.0, help="ignore reference times before")
    c.add_argument("--records-per-period", type=int, default=100)
    c.add_argument(
        "--mode",
        choices=["auto", "reverse", "forward"],
        default="auto",
        help="gradient mode (auto: forward for up to 2 parameters)",
    )
    c.add_argument(
        "--remat",
        default="auto",
        help="checkpoint policy of reverse mode: none, steps, nested, levels (int) or auto "
        "(default: steps when every step's carry fits in 1 GiB, else nested)",
    )
    c.add_argument(
        "--statistic",
        choices=["series", "maxima"],
        default="series",
        help="fit a series reference as it is, or its per-period maxima (the paper's "
        "statistic; a maxima reference is fitted as maxima either way)",
    )
    c.add_argument(
        "--estimator",
        choices=["auto", "exact", "perturbation", "tangent"],
        default="auto",
        help="gradient of one run (exact; for runs up to a few thousand steps) or of the loss "
        "averaged over perturbed starts (perturbation: for whole records; tangent: windowed "
        "tangents, biased); auto: exact up to 3000 steps, else perturbation",
    )
    c.add_argument("--members", type=int, default=4, help="ensemble members (perturbed starts)")
    c.add_argument(
        "--sigma",
        type=float,
        default=0.1,
        help="perturbation estimator: the runs' step in log-parameter, θ·exp(±σ)",
    )
    c.add_argument(
        "--window-periods",
        type=float,
        default=0.05,
        help="tangent estimator: window [excitation periods] after which the tangent is reset",
    )
    c.add_argument("--seed", type=int, default=0, help="ensemble: the starts' seed")
    c.set_defaults(dt_factor=0.9)  # --dt-factor comes with the case options
    c.set_defaults(func=cmd_calibrate)


def _probe_map(text: str) -> dict:
    out = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, sep, x = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(x)
        except ValueError:
            raise ConfigError(
                f"--reference-probes {text!r}: give NAME=X pairs, e.g. 'H=0.05'"
            ) from None
    return out


def cmd_calibrate(a) -> int:
    from .calibrate import calibrate, load_reference, plot_fit, write_fit
    from .progress import Progress, format_seconds
    from .sloshing import case_from_args

    scene, params = case_from_args(a)
    if a.omega is not None:
        if not a.omega > 0:
            raise ConfigError(f"--omega {a.omega} must be > 0 [rad/s]")
        params = params.replace(omega=a.omega)
    if a.mu is not None:
        if not a.mu > 0:
            raise ConfigError(f"--mu {a.mu} must be > 0 [Pa s]")
        params = params.replace(mu=a.mu)
    names = tuple(s.strip() for s in a.fit.split(",") if s.strip())
    remat = int(a.remat) if a.remat.isdigit() else a.remat
    ref = load_reference(a.reference, probes=_probe_map(a.reference_probes), scene=scene)
    if not (isinstance(a.members, int) and a.members >= 1):
        raise ConfigError(f"--members {a.members}: give an int ≥ 1, e.g. --members 4")
    if not (math.isfinite(a.window_periods) and a.window_periods > 0):
        raise ConfigError(f"--window-periods {a.window_periods}: give a value > 0, e.g. 0.05")
    if not (math.isfinite(a.sigma) and 0 < a.sigma <= 1):
        raise ConfigError(f"--sigma {a.sigma}: give a value in (0, 1], e.g. 0.1")
    if a.statistic == "maxima":
        ref = ref.maxima(2 * math.pi / float(params.omega))

    bar = Progress("calibrate", unit="iterations", enabled=False)  # its rate, on our lines

    def log(entry):
        # one line per iteration (kept in logs), with the rate and ETA of the progress display
        done = entry["iteration"] + 1
        bar(done, a.iterations)
        if not a.json and done <= a.iterations:
            vals = " ".join(f"{n}={entry[n]:.6g}" for n in names)
            rate = bar.rate(done)
            eta = format_seconds((a.iterations - done) / rate) if rate else "?"
            print(
                f"  iter {entry['iteration']:3d}  loss {entry['loss']:.6g}  {vals}  "
                f"({format_seconds(time.perf_counter() - bar.t0)}, ETA {eta})",
                file=sys.stderr,
                flush=True,
            )

    fit = calibrate(
        scene,
        params,
        ref,
        names=names,
        iterations=a.iterations,
        learning_rate=a.learning_rate,
        t_end=a.t_end,
        fit_from=a.fit_from,
        records_per_period=a.records_per_period,
        remat=remat,
        dt_factor=a.dt_factor,
        mode=a.mode,
        log=log,
        allow_unstable=a.allow_unstable,
        rezone_interval=a.rezone_interval,
        estimator=a.estimator,
        members=a.members,
        sigma=a.sigma,
        window_periods=a.window_periods,
        seed=a.seed,
    )
    write_fit(a.output, fit, scene, params)
    figure = None
    if not a.no_figures:
        figure = os.path.splitext(a.output)[0] + ".png"
        plot_fit(figure, fit)
    summary = {
        "fitted": fit.values,
        "initial": fit.initial,
        "loss_initial": fit.history[0]["loss"],
        "loss": fit.loss,
        "rms_m": fit.rms,
        "iterations": len(fit.history) - 1,
        "estimator": fit.estimator,
        "members": fit.members,
        "reference": ref.path,
        "reference_kind": ref.kind,
        "probes": ref.probe_x.tolist(),
        "start": scene.start.value,
        "particles": scene.n_particles,
        "steps": fit.n_steps,
        "dt": fit.dt,
        "wall_time_s": fit.wall_time,
        "output": a.output,
        "figure": figure,
    }
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        vals = ", ".join(f"{n} = {v:.6g}" for n, v in fit.values.items())
        print(
            f"fitted {vals} (loss {summary['loss_initial']:.4g} → {fit.loss:.4g}, rms "
            f"{fit.rms * 1e3:.3g} mm) in {fit.wall_time:.0f} s → {a.output}"
        )
    return 0 if math.isfinite(fit.loss) else 1
