"""The paper's unstable case with and without stabilisers: sunflower oil, no-slip walls,
ω/ω1 = 1.0, at a resolution coarser than eq. 7 allows for its viscosity (forced through with
``allow_unstable``; the paper found the oil no-slip run unstable, §IV-A).

    python benchmarks/stabilisers.py                # H/dx = 9, 6 periods, four variants
    python benchmarks/stabilisers.py --rows 6 --periods 3

Variants: none, δ-SPH (δ = 0.1), particle shifting (A = 2), both, and the paper's rezoning
onto the lattice every 0.1 s. Printed per variant: how
far it ran (or where it blew up), the largest liquid volume error Σ V0/(1+δ) over the run
relative to the initial volume, the largest elevation at 5 cm from the wall, the wall time.
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np


def main():
    import sphjax as sj
    from sphjax import scenes
    from sphjax.probes import depth_at
    from sphjax.tank import plan_case as plan
    from sphjax.theory import liquid

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=9)
    ap.add_argument("--periods", type=float, default=6.0)
    ap.add_argument("--liquid", default="oil")
    ap.add_argument("--omega-ratio", type=float, default=1.0)
    a = ap.parse_args()
    liq = liquid(a.liquid)
    base, params = scenes.sloshing_tank(
        rows=a.rows, omega_ratio=a.omega_ratio, rho0=liq.rho, mu=liq.mu, wall_condition="no-slip"
    )
    variants = {
        "none": base,
        "δ-SPH 0.1": base.replace(density_diffusion=True),
        "shifting A=2": base.replace(shifting=True),
        "δ-SPH + shifting": base.replace(density_diffusion=True, shifting=True),
        "rezoning every 0.1 s": "rezone",
    }
    print(
        f"{a.liquid}, no-slip, ω/ω1 = {a.omega_ratio}, H/dx = {a.rows} "
        f"({base.n_particles} particles), {a.periods} periods\n"
    )
    print(
        "| stabiliser | outcome | t reached [s] | max volume error | max η(5 cm) [mm] | wall [s] |"
    )
    print("|---|---|---|---|---|---|")
    probe = jnp.asarray([0.05])
    s0 = sj.initial_state(base, params)
    v_ref = float(jnp.sum(base.volume / (1.0 + s0.delta)))  # the initial (compressed) volume

    def observe(sc, p, s):
        return {
            "volume": jnp.sum(sc.volume / (1.0 + s.delta)),
            "eta": depth_at(sc, s.x, probe)[0] - 0.06,
        }

    for name, scene in variants.items():
        n_steps, dt, rec = plan(base, params, a.periods)
        if scene == "rezone":
            scene = base.replace(rezone_every=max(1, round(0.1 / float(dt))))
        t0 = time.perf_counter()
        try:
            res = sj.run(
                scene,
                params,
                n_steps=n_steps,
                dt=dt,
                observe=observe,
                record_every=rec,
                allow_unstable=True,
            )
            outcome = "ran"
        except sj.SimulationError as e:
            res, outcome = e.result, "blew up: " + str(e).split(";")[0][9:80]
        r = res.records
        if r:
            verr = float(np.max(np.abs(r["volume"] / v_ref - 1)))
            emax = 1e3 * float(np.max(r["eta"]))
            t_end = float(r["t"][-1])
        else:
            verr, emax, t_end = float("nan"), float("nan"), 0.0
        print(
            f"| {name} | {outcome} | {t_end:.2f} | {verr:.2e} | {emax:.1f} "
            f"| {time.perf_counter() - t0:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
