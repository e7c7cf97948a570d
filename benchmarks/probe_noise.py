"""The wave probes' particle noise against their smoothing length.

The paper's tank (L = 1 m, H = 0.06 m, glycerine, no-slip walls) at H/dx = 15, with probes
at 1, 5 and 50 cm from the left wall read at once with the smoothing lengths ℓ = h, 2h, 4h
and 8h (:func:`sphjax.probes.depth_at`):

1. **Still**: the tank at rest for 1 s. The noise is the rms over t > 0.2 s of the depth
   about its own mean, and the bias the mean's offset from H.
2. **A slow wave**: swayed at ω/ω1 = 0.5 with A = 5 mm, ramped in over one period, for two
   periods. The noise is the rms of the second period's residual after a least-squares fit
   of the record's smooth part: a constant and the harmonics at ω, 2ω, 3ω and at the first
   mode's ω1.

Beside them, the smoothing's bias on the first mode's wave, 1 − exp(−k² ℓ² / 4), k = π/L.

    python benchmarks/probe_noise.py --json docs/probe-noise.json      # ≈ 10 min of one core
    python benchmarks/probe_noise.py --report docs/probe-noise.json    # docs/model-notes.md
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from docs_tables import DOCS, add_arguments, markdown_table, report_or_measure  # noqa: E402

from sphjax import scenes  # noqa: E402
from sphjax.config import Start  # noqa: E402
from sphjax.driver import run  # noqa: E402
from sphjax.probes import depth_at  # noqa: E402
from sphjax.tank import plan_case  # noqa: E402
from sphjax.theory import omega1  # noqa: E402

LENGTH, DEPTH, RHO, MU = 1.0, 0.06, 1261.0, 0.934
PROBES = (0.01, 0.05, 0.5)
FACTORS = (1, 2, 4, 8)  # ℓ / h


@dataclasses.dataclass(frozen=True)
class Depths:
    """The probes' depth at each smoothing length: ``depth`` [len(ells), P]."""

    ells: tuple[float, ...]

    def __call__(self, scene, params, s):
        xp = jnp.asarray(PROBES, s.x.dtype)
        return {"depth": jnp.stack([depth_at(scene, s.x, xp, ell) for ell in self.ells])}


def _case(rows: int, amplitude: float):
    return scenes.sloshing_tank(
        length=LENGTH, depth=DEPTH, rows=rows, rho0=RHO, mu=MU, amplitude=amplitude,
        omega_ratio=0.5, start=Start.RAMP, ramp_periods=1.0,
    )  # fmt: skip


def still(rows: int) -> dict:
    scene, params = _case(rows, 0.0)
    scene = scene.replace(sway=False, start=Start.TANK_REST)
    ells = tuple(f * scene.h for f in FACTORS)
    res = run(scene, params, t_end=1.0, record_every=20, observe=Depths(ells))
    t, d = np.asarray(res.records["t"]), np.asarray(res.records["depth"], np.float64)
    late = t > 0.2
    rows_out = []
    for i, ell in enumerate(ells):
        dev = d[late, i] - d[late, i].mean(axis=0)
        rows_out.append(dict(ell=ell, noise=list(np.sqrt(np.mean(dev**2, axis=0))),
                             bias=list(d[late, i].mean(axis=0) - DEPTH)))  # fmt: skip
    return dict(rows=rows, dx=scene.dx, h=scene.h, steps=res.n_steps, ells=rows_out)


def wave(rows: int) -> dict:
    scene, params = _case(rows, 0.005)
    ells = tuple(f * scene.h for f in FACTORS)
    w, w1 = float(params.omega), omega1(LENGTH, DEPTH)
    period = 2 * math.pi / w
    n_steps, dt, every = plan_case(scene, params, 2.0, 400, 1.0)
    res = run(scene, params, n_steps=n_steps, dt=dt, record_every=every, observe=Depths(ells))
    t, d = np.asarray(res.records["t"]), np.asarray(res.records["depth"], np.float64)
    sel = t > period
    ts = t[sel]
    cols = [np.ones_like(ts)]
    for f in (w, 2 * w, 3 * w, w1):
        cols += [np.sin(f * ts), np.cos(f * ts)]
    basis = np.stack(cols, axis=1)
    rows_out = []
    for i, ell in enumerate(ells):
        y = d[sel, i]
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        resid = y - basis @ coef
        amp = np.hypot(coef[1], coef[2])
        rows_out.append(dict(ell=ell, noise=list(np.sqrt(np.mean(resid**2, axis=0))),
                             amplitude=list(amp)))  # fmt: skip
    return dict(rows=rows, dx=scene.dx, h=scene.h, steps=res.n_steps, ells=rows_out)


def noise_table(entry) -> str:
    still_, wave_ = entry["still"], entry["wave"]
    k = math.pi / LENGTH
    rows = []
    for s, w in zip(still_["ells"], wave_["ells"]):
        ell = s["ell"]
        rows.append([f"{ell * 1e3:.1f} ({ell / still_['h']:.0f} h)",
                     *[f"{v * 1e3:.3f}" for v in s["noise"]],
                     *[f"{v * 1e3:.3f}" for v in w["noise"]],
                     *[f"{v * 1e3:.2f}" for v in w["amplitude"]],
                     f"{100 * (1 - math.exp(-(k * ell) ** 2 / 4)):.3f} %"])  # fmt: skip
    probes = [f"{p * 100:g} cm" for p in PROBES]
    cols = ["ℓ [mm]", *[f"still noise at {p} [mm]" for p in probes],
            *[f"wave noise at {p} [mm]" for p in probes],
            *[f"wave amplitude at {p} [mm]" for p in probes], "first mode's bias"]  # fmt: skip
    return markdown_table(
        f"The probes' rms noise at H/dx = {still_['rows']} (dx = {still_['dx'] * 1e3:g} mm, "
        f"h = {still_['h'] * 1e3:.2f} mm), still and in the slow wave, and the wave's "
        "amplitude at ω as each ℓ reads it:", cols, rows)  # fmt: skip


RENDER = {"probe_noise": noise_table}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=15)
    add_arguments(ap, os.path.join(DOCS, "model-notes.md"))
    a = ap.parse_args(argv)
    measure = lambda a: dict(still=still(a.rows), wave=wave(a.rows))
    report_or_measure("probe_noise", a, argv, RENDER, measure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
