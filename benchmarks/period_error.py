"""The first sloshing mode's period against resolution and amplitude.

The paper's tank (L = 1 m, H = 0.06 m) with free-slip walls, glycerine, not swayed, starts
flat with the first mode's linear velocity field at its maximum (the standing wave
η = a cos(kx) sin(ω1 t), k = π/L: u = ∇φ, φ = (a ω1/k) cosh(ky)/sinh(kH) cos(kx)) and
oscillates freely for 3 periods. The period is taken from the wall probe's zero crossings
(a straight line through their times: half a period apart) and set against linear theory's
T1 = 2π/√(g k tanh kH). The weakly nonlinear correction of Tadjbakhsh & Keller (1960),
ω = ω1 [1 + (ka)² (9T⁻⁴ − 12T⁻² − 3 − 2T²)/64], T = tanh kH, is given beside: 0.04 % at
a/H = 1 % here, 0.6 % at 4 %.

    python benchmarks/period_error.py --rows 6 9 15 --json docs/period-error.json  # ≈ 25 min
    python benchmarks/period_error.py --sound-speed-only --json docs/period-error.json
    python benchmarks/period_error.py --variants-only --rows 6 9 --json docs/period-error.json
    python benchmarks/period_error.py --variants-only --variant "3 μ" --rows 6 9 --json FILE
    python benchmarks/period_error.py --diagnostics-only --json docs/period-error.json
    python benchmarks/period_error.py --report docs/period-error.json  # docs/model-notes.md

``--diagnostics-only`` measures the period a second and a third way, with δ-SPH on: the first
of two damped sinusoids (near ω1 and ω3) fitted by least squares to the wall probe, and the
same fitted to the liquid's horizontal force on the tank (a global measure, free of any
probe), over 3 and 6 periods, at several amplitudes and with half the time step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from docs_tables import DOCS, add_arguments, markdown_table, meta, report, write_json  # noqa: E402

from sphjax import initial_state, scenes  # noqa: E402
from sphjax.config import GhostPressure, Viscosity, WallCondition  # noqa: E402
from sphjax.driver import run  # noqa: E402
from sphjax.kernels import Kernel  # noqa: E402
from sphjax.tank import ProbeDepths, TankLoads  # noqa: E402
from sphjax.theory import G, omega1  # noqa: E402

LENGTH, DEPTH, RHO, MU = 1.0, 0.06, 1261.0, 0.934
ROWS = (9, 15)
AMPLITUDES = (0.005, 0.01, 0.04)  # a/H
PERIODS = 3


def nonlinear_ratio(a: float, length: float = LENGTH) -> float:
    """ω/ω1 of Tadjbakhsh & Keller's standing wave of amplitude a [m] in a tank ``length``."""
    k = math.pi / length
    t = math.tanh(k * DEPTH)
    return 1 + (k * a) ** 2 * (9 / t**4 - 12 / t**2 - 3 - 2 * t**2) / 64


def first_mode_period(t, s, period: float, length: float = LENGTH) -> float:
    """2π/ω1' [s] of the first of two damped sinusoids, started near ω1 (``period``) and
    ω3, and a constant, fitted by least squares to the series ``s`` after a quarter period:
    the first mode's own period, which the zero crossings of a signal also holding the third
    mode only approximate."""
    from scipy.optimize import least_squares

    keep = t > period / 4
    t, s = t[keep], s[keep]
    k3 = 3 * math.pi / length
    w1, w3 = 2 * math.pi / period, math.sqrt(G * k3 * math.tanh(k3 * DEPTH))

    def model(p):
        a, b, g, w, a3, b3, g3, ww3, c = p
        return (np.exp(-g * t) * (a * np.sin(w * t) + b * np.cos(w * t))
                + np.exp(-g3 * t) * (a3 * np.sin(ww3 * t) + b3 * np.cos(ww3 * t)) + c)  # fmt: skip

    sd, best = 1.4 * float(np.std(s)), None
    for quarter in range(4):  # four starting phases; the best fit kept
        c, q = math.cos(quarter * math.pi / 2), math.sin(quarter * math.pi / 2)
        p0 = [sd * c, sd * q, 0.0, w1, 0.1 * sd, 0.1 * sd, 0.0, w3, float(np.mean(s))]
        r = least_squares(lambda p: model(p) - s, p0, x_scale="jac", max_nfev=20000)
        best = r if best is None or r.cost < best.cost else best
    return 2 * math.pi / best.x[3]


def period_case(rows: int, a_over_h: float, sound_speed_factor: float = 20.0,
                changes=None, periods: int = PERIODS, dt_factor: float | None = None,
                fitted: bool = False) -> dict:  # fmt: skip
    """The free first mode's period at H/dx = ``rows`` and amplitude ``a_over_h`` over
    ``periods``; ``changes``: to the scene (the discretisation's variants), ``mu_factor``:
    μ's and ``length``: the tank's [m]; ``dt_factor``: the time step's (default the run's).
    ``fitted``: also the period of :func:`first_mode_period` fitted to the wall probe
    (``probe_fit``) and to the liquid's horizontal force on the tank (``force_fit``), as
    errors against linear theory."""
    changes = dict(changes or {})
    mu = MU * changes.pop("mu_factor", 1.0)
    length = changes.pop("length", LENGTH)
    scene, params = scenes.sloshing_tank(
        length=length, depth=DEPTH, rows=rows, rho0=RHO, mu=mu, amplitude=0.0, omega=1.0,
        wall_condition=WallCondition.FREE_SLIP,
    )  # fmt: skip
    params = params.replace(c_s=sound_speed_factor * math.sqrt(9.81 * DEPTH))
    scene = scene.replace(sway=False, **changes)
    s = initial_state(scene, params)
    k, w1, a = math.pi / length, omega1(length, DEPTH), a_over_h * DEPTH
    x, y = np.asarray(s.x[:, 0], np.float64), np.asarray(s.x[:, 1], np.float64)
    amp = a * w1 / math.sinh(k * DEPTH)
    u = -amp * np.cosh(k * y) * np.sin(k * x)
    v = amp * np.sinh(k * y) * np.cos(k * x)
    s = dataclasses.replace(s, v=np.stack([u, v], axis=1).astype(s.v.dtype))
    period = 2 * math.pi / w1
    observe = TankLoads((0.0,)) if fitted else ProbeDepths((0.0,))
    steps = {} if dt_factor is None else dict(dt_factor=dt_factor)
    res = run(scene, params, t_end=periods * period, record_every=10, state=s,
              observe=observe, **steps)  # fmt: skip
    t = np.asarray(res.records["t"], np.float64)
    eta = np.asarray(res.records["depth"], np.float64)[:, 0]
    eta = eta - np.mean(eta[t > period / 2])
    i = np.flatnonzero(np.sign(eta[:-1]) != np.sign(eta[1:]))
    tc = t[i] - eta[i] * (t[i + 1] - t[i]) / (eta[i + 1] - eta[i])
    half = np.polyfit(np.arange(len(tc)), tc, 1)[0]
    measured = 2 * half
    out = dict(rows=rows, a_over_h=a_over_h, c_s_factor=sound_speed_factor, dx=scene.dx,
               steps=res.n_steps,
               crossings=len(tc), period=measured, linear=period,
               error=measured / period - 1, nonlinear=1 / nonlinear_ratio(a, length) - 1,
               peak=float(np.max(np.abs(eta))))  # fmt: skip
    if fitted:
        fx = np.asarray(res.records["force"], np.float64)[:, 0]
        out.update(periods=periods, dt_factor=dt_factor,
                   probe_fit=first_mode_period(t, eta, period, length) / period - 1,
                   force_fit=first_mode_period(t, fx, period, length) / period - 1)  # fmt: skip
    return out


def period_table(cases) -> str:
    rows = [[c["rows"], f"{100 * c['a_over_h']:g} %", f"{c['period']:.4f}",
             f"{c['linear']:.4f}", f"{100 * c['error']:+.2f} %", f"{100 * c['nonlinear']:+.3f} %",
             f"{c['peak'] * 1e3:.2f}"] for c in cases]  # fmt: skip
    cols = ["H/dx", "a/H", "T measured [s]", "T1 linear [s]", "error", "nonlinear shift",
            "peak η at the wall [mm]"]  # fmt: skip
    return markdown_table(
        "The free first mode's period (free-slip, glycerine) against linear theory, with "
        "Tadjbakhsh & Keller's nonlinear shift of the period:", cols, rows)  # fmt: skip


def sound_speed_table(cases) -> str:
    rows = [[f"{c['c_s_factor']:g}", c["rows"], f"{100 * c['a_over_h']:g} %",
             f"{100 * c['error']:+.2f} %"] for c in cases]  # fmt: skip
    return markdown_table("The same error against the sound speed c_s = F √(gH):",
                          ["F", "H/dx", "a/H", "error"], rows)  # fmt: skip


# The discretisation's choices the error was measured against (a/H = 1 %): the default is
# the Gaussian at h = 1.33 dx, hydrostatic ghost pressure, Cleary's viscosity, no shifting.
VARIANTS = {
    "default": {},
    "Wendland C2": dict(kernel=Kernel.WENDLAND_C2),
    "h = 1.0 dx": dict(h_factor=1.0),
    "h = 1.7 dx": dict(h_factor=1.7),
    "mirrored ghost pressure": dict(ghost_pressure=GhostPressure.MIRROR),
    "Morris viscosity": dict(viscosity=Viscosity.MORRIS),
    "particle shifting": dict(shifting=True),
    "μ / 3": dict(mu_factor=1 / 3),  # the stability bound's limit at H/dx = 6 (eq. 7)
    "3 μ": dict(mu_factor=3.0),
    # the tank's length: kH from the paper's 0.19 to 1.57, the deeper tanks of the tests
    "L = 0.5 m (kH = 0.38)": dict(length=0.5),
    "L = 0.24 m (kH = 0.79)": dict(length=0.24),
    "L = 0.12 m (kH = 1.57)": dict(length=0.12),
    "L = 0.24 m, μ / 3": dict(length=0.24, mu_factor=1 / 3),
    "L = 0.24 m, 3 μ": dict(length=0.24, mu_factor=3.0),
}


def variant_cases(rows_list, keep=None, names=None, kept=()) -> list:
    """:data:`VARIANTS` (or those ``names``) at each H/dx of ``rows_list``, a/H = 1 %, added
    to ``kept`` (a case of the same variant and H/dx replaced); ``keep(cases)`` after each
    (so that a long run keeps what it measured)."""
    out = list(kept)
    for name in names or VARIANTS:
        for rows in rows_list:
            out = [c for c in out if (c["variant"], c["rows"]) != (name, rows)]
            out.append(dict(period_case(rows, 0.01, changes=VARIANTS[name]), variant=name))
            print(out[-1], flush=True)
            if keep:
                keep(out)
    order = {n: i for i, n in enumerate(VARIANTS)}
    return sorted(out, key=lambda c: (order.get(c["variant"], len(order)), c["rows"]))


def variants_table(cases) -> str:
    rows_list = sorted({c["rows"] for c in cases})
    by = {(c["variant"], c["rows"]): c for c in cases}
    rows = [
        [name]
        + [f"{100 * by[name, r]['error']:+.2f} %" if (name, r) in by else "—" for r in rows_list]
        for name in dict.fromkeys(c["variant"] for c in cases)
    ]
    return markdown_table(
        "The same error (a/H = 1 %) against the discretisation's choices and the tank's "
        "length, one at a time:",
        ["variant"] + [f"H/dx = {r}" for r in rows_list], rows)  # fmt: skip


# The period measured three ways (δ-SPH on): (H/dx, a/H, periods, dt factor).
DIAGNOSTICS = [(6, 0.01, 3, None), (6, 0.0025, 6, None), (6, 0.01, 6, None), (6, 0.01, 6, 0.5),
               (6, 0.04, 6, None), (12, 0.005, 6, None), (12, 0.01, 6, None)]  # fmt: skip


def diagnostic_cases(keep=None) -> list:
    out = []
    for rows, amp, periods, dtf in DIAGNOSTICS:
        out.append(period_case(rows, amp, changes=dict(density_diffusion=True), periods=periods,
                               dt_factor=dtf, fitted=True))  # fmt: skip
        print(out[-1], flush=True)
        if keep:
            keep(out)
    return out


def diagnostics_table(cases) -> str:
    rows = [[c["rows"], f"{100 * c['a_over_h']:g} %", c["periods"],
             "½" if c["dt_factor"] == 0.5 else "1", f"{100 * c['error']:+.2f} %",
             f"{100 * c['probe_fit']:+.2f} %", f"{100 * c['force_fit']:+.2f} %",
             f"{100 * c['nonlinear']:+.3f} %"] for c in cases]  # fmt: skip
    cols = ["H/dx", "a/H", "periods", "Δt", "probe, crossings", "probe, fitted",
            "force, fitted", "nonlinear shift"]  # fmt: skip
    return markdown_table(
        "The first mode's period error with δ-SPH (δ = 0.1), measured three ways:", cols, rows
    )


RENDER = {"period": period_table, "sound_speed": sound_speed_table, "variants": variants_table,
          "diagnostics": diagnostics_table}  # fmt: skip
SOUND_SPEED_FACTORS = (10.0, 20.0, 40.0)


def _add_to_json(path, key, cases, argv) -> None:
    """Add ``cases`` under ``key`` (with their command) to the JSON at ``path``."""
    with open(path) as f:
        data = json.load(f)
    write_json(path, {**data, key: cases, key + "_command": meta("period_error", argv)["command"]})


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="*", default=list(ROWS))
    ap.add_argument(
        "--sound-speed-only", action="store_true",
        help="only the c_s cases (H/dx = 6, a/H = 1 %%), added to --json's file",
    )  # fmt: skip
    ap.add_argument(
        "--variants-only", action="store_true",
        help="only the discretisation's variants (a/H = 1 %%) at --rows, added to --json's file",
    )  # fmt: skip
    ap.add_argument(
        "--variant", action="append", default=[],
        help="--variants-only: this variant alone (repeatable), the file's others kept",
    )  # fmt: skip
    ap.add_argument(
        "--diagnostics-only", action="store_true",
        help="only the period measured three ways (δ-SPH on), added to --json's file",
    )  # fmt: skip
    add_arguments(ap, os.path.join(DOCS, "model-notes.md"))
    a = ap.parse_args(argv)
    if a.report:
        report(a.report, a.page, "period_error", RENDER)
        return 0
    if a.sound_speed_only:
        cs = [period_case(6, 0.01, f) for f in SOUND_SPEED_FACTORS]
        print(sound_speed_table(cs))
        if a.json:
            _add_to_json(a.json, "sound_speed", cs, argv)
        return 0
    if a.diagnostics_only:
        keep = (lambda cs: _add_to_json(a.json, "diagnostics", cs, argv)) if a.json else None
        print(diagnostics_table(diagnostic_cases(keep)))
        return 0
    if a.variants_only:
        keep = (lambda vs: _add_to_json(a.json, "variants", vs, argv)) if a.json else None
        names = a.variant or None
        for n in names or ():
            if n not in VARIANTS:
                ap.error(f"--variant {n!r}: one of {', '.join(map(repr, VARIANTS))}")
        kept = ()
        if names and a.json and os.path.exists(a.json):
            with open(a.json) as f:
                kept = json.load(f).get("variants", ())
        vs = variant_cases(a.rows, keep, names, kept)
        if keep:
            keep(vs)
        print(variants_table(vs))
        return 0
    cases = []
    for rows in a.rows:
        for amp in AMPLITUDES:
            cases.append(period_case(rows, amp))
            print(cases[-1], flush=True)
            if a.json:  # each case kept as it finishes
                write_json(a.json, dict(meta("period_error", argv, **vars(a)), period=cases))
    print(period_table(cases))
    return 0


if __name__ == "__main__":
    sys.exit(main())
