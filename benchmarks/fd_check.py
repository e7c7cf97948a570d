"""Reverse- and forward-mode gradients of a loss of a whole run against central differences.

A laminar glycerine run in a tiny tank (0.18 m × 0.03 m, 5 rows, 150 particles, no-slip
walls), float64. For α the scene uses Monaghan's artificial viscosity instead of Cleary's μ.
Two losses: ``moment`` (default), the mean square of the liquid's first moment about mid-tank
(∝ the first-mode amplitude), smooth in the positions; ``probe``, the mean square elevation
at the wall probe x = 0 and mid-tank (sphjax.probes.depth_at, whose weight is truncated at
3ℓ with a jump of e⁻⁹ of its peak, which FD sees and AD does not).

    python benchmarks/fd_check.py                  # 10⁴ steps, Gaussian and Wendland C2
    python benchmarks/fd_check.py --steps 1000 --kernel gaussian --loss probe
    python benchmarks/fd_check.py --steps 1000 --json docs/fd-check.json
    python benchmarks/fd_check.py --report docs/fd-check.json   # docs/gradient-checks.md's table

``--json FILE`` writes the table's figures with the command, XLA_FLAGS and jax version;
``--report FILE`` rewrites the table of ``docs/gradient-checks.md`` from it, running nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import docs_tables
import jax
import jax.numpy as jnp

from sphjax import scenes
from sphjax.config import Viscosity
from sphjax.grad import Objective, central_difference
from sphjax.kernels import Kernel
from sphjax.probes import depth_at

DEPTH = 0.03
PAGE = os.path.join(docs_tables.DOCS, "gradient-checks.md")
PROBES = (0.0, 0.09)


def observe(scene, params, state):
    x = state.x
    return {
        "depth": depth_at(scene, x, jnp.asarray(PROBES, x.dtype)),
        "m": jnp.mean((x[:, 0] - 0.09) * x[:, 1]) * 1e6,
    }


def probe_loss(records):
    eta = (records["depth"] - DEPTH) * 1e3  # mm
    return jnp.mean(eta**2)


def moment_loss(records):
    return jnp.mean(records["m"] ** 2)


LOSSES = {"moment": moment_loss, "probe": probe_loss}


def case(name: str, kernel: Kernel, steps: int, loss, record_every: int = 10):
    """The objective of the tiny glycerine tank with parameter ``name`` traced."""
    scene, params = scenes.sloshing_tank(
        length=0.18, depth=DEPTH, height=0.1, rows=5, kernel=kernel, dtype=jnp.float64
    )
    if name == "alpha":
        scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
        params = params.replace(alpha=0.5)
    return Objective(
        scene,
        params,
        loss,
        names=(name,),
        n_steps=steps,
        observe=observe,
        record_every=record_every,
    )


def check(name, kernel, steps, loss, rel_step=1e-3):
    """(reverse, forward, FD 4-point, FD 2-point) derivatives and the loss."""
    ob = case(name, kernel, steps, loss)
    x0 = float(getattr(ob.params, name))
    val, g = ob.value_and_grad()
    _, gf = ob.forward_grad()

    def f(x):
        return ob.value({name: x})

    fd4 = central_difference(f, x0, rel_step, richardson=True)
    fd2 = central_difference(f, x0, rel_step, richardson=False)
    return val, g[name], gf[name], fd4, fd2


def table(rows) -> str:
    """The markdown table of the checks (``--json``'s ``checks``)."""
    lines = [
        "| kernel | parameter | steps | loss | reverse | forward | FD 4-point | "
        "rel err (4-pt) | rel err (2-pt) | rev vs fwd | time [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        g, gf, fd4, fd2 = r["reverse"], r["forward"], r["fd4"], r["fd2"]
        lines.append(
            f"| {r['kernel']} | {r['parameter']} | {r['steps']} | {r['loss']:.6g} | {g:.8g} "
            f"| {gf:.8g} | {fd4:.8g} | {abs(g - fd4) / abs(fd4):.2e} "
            f"| {abs(g - fd2) / abs(fd2):.2e} | {abs(g - gf) / abs(g):.1e} | {r['time_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--kernel", choices=["gaussian", "wendland-c2", "both"], default="both")
    ap.add_argument("--params", default="alpha,mu,omega")
    ap.add_argument("--rel-step", type=float, default=1e-3)
    ap.add_argument("--loss", choices=sorted(LOSSES), default="moment")
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(a.report, a.page, "fd_check", {"checks": table})
        return
    kernels = [Kernel.GAUSSIAN, Kernel.WENDLAND_C2] if a.kernel == "both" else [Kernel(a.kernel)]
    rows = []
    with jax.enable_x64(True):
        for kernel in kernels:
            for name in a.params.split(","):
                t0 = time.perf_counter()
                val, g, gf, fd4, fd2 = check(name, kernel, a.steps, LOSSES[a.loss], a.rel_step)
                rows.append(
                    dict(kernel=kernel.value, parameter=name, steps=a.steps, loss=float(val),
                         reverse=float(g), forward=float(gf), fd4=float(fd4), fd2=float(fd2),
                         time_s=time.perf_counter() - t0)
                )  # fmt: skip
                print(table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    print(table(rows))
    if a.json:
        docs_tables.write_json(
            a.json, dict(docs_tables.meta("fd_check", argv, **vars(a)), checks=rows)
        )


if __name__ == "__main__":
    main()
