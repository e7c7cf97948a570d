"""The paper's unstable case with and without stabilisers: sunflower oil, no-slip walls,
ω/ω1 = 1.0, at a resolution coarser than eq. 7 allows for its viscosity (forced through with
``allow_unstable``; the paper found the oil no-slip run unstable, §IV-A).

    python benchmarks/stabilisers.py                # H/dx = 9, 6 periods, four variants
    python benchmarks/stabilisers.py --rows 6 --periods 3
    python benchmarks/stabilisers.py --rows 3 --periods 3 --json docs/stabilisers.json
    python benchmarks/stabilisers.py --report docs/stabilisers.json   # docs/extremes.md's table

Variants: none, δ-SPH (δ = 0.1), particle shifting (A = 2), both, and the paper's rezoning
onto the lattice every 0.1 s. Printed per variant: how
far it ran (or where it blew up), the largest liquid volume error Σ V0/(1+δ) over the run
relative to the initial volume, the largest elevation at 5 cm from the wall, the wall time.
``--json FILE`` writes the table's figures (with the command, XLA_FLAGS and jax version);
``--report FILE`` rewrites the table of ``docs/extremes.md`` from such a file, running nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import docs_tables
import jax.numpy as jnp
import numpy as np

PAGE = os.path.join(docs_tables.DOCS, "extremes.md")


def table(entry: dict) -> str:
    """The markdown table of one study (``--json``'s ``stabilisers`` entry)."""
    lines = [
        "| stabiliser | outcome | t reached [s] | max volume error | max η(5 cm) [mm] | wall [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in entry["variants"]:
        if r["error"] is None:
            outcome = "ran"
        else:  # where and when, without the particle's details
            why = r["error"].removeprefix("blow-up: ").split(": particle")[0]
            outcome = f"**blew up** ({why})"
        lines.append(
            f"| {r['name']} | {outcome} | {r['t_reached_s']:.2f} | {r['volume_error']:.2e} "
            f"| {r['eta_max_mm']:.1f} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=9)
    ap.add_argument("--periods", type=float, default=6.0)
    ap.add_argument("--liquid", default="oil")
    ap.add_argument("--omega-ratio", type=float, default=1.0)
    docs_tables.add_arguments(ap, PAGE)
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(a.report, a.page, "stabilisers", {"stabilisers": table})
        return

    import sphjax as sj
    from sphjax import scenes
    from sphjax.probes import depth_at
    from sphjax.tank import plan_case as plan
    from sphjax.theory import liquid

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
    probe = jnp.asarray([0.05])
    s0 = sj.initial_state(base, params)
    v_ref = float(jnp.sum(base.volume / (1.0 + s0.delta)))  # the initial (compressed) volume

    def observe(sc, p, s):
        return {
            "volume": jnp.sum(sc.volume / (1.0 + s.delta)),
            "eta": depth_at(sc, s.x, probe)[0] - 0.06,
        }

    rows = []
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
            error = None
        except sj.SimulationError as e:
            res, error = e.result, str(e).split(";")[0]
        r = res.records
        if r:
            verr = float(np.max(np.abs(r["volume"] / v_ref - 1)))
            emax = 1e3 * float(np.max(r["eta"]))
            t_end = float(r["t"][-1])
        else:
            verr, emax, t_end = float("nan"), float("nan"), 0.0
        rows.append(
            dict(
                name=name,
                error=error,
                t_reached_s=t_end,
                volume_error=verr,
                eta_max_mm=emax,
                wall_s=time.perf_counter() - t0,
            )
        )
        print(f"{name}: {'ran' if error is None else error}", file=sys.stderr, flush=True)
    entry = dict(
        liquid=a.liquid,
        rows=a.rows,
        particles=base.n_particles,
        periods=a.periods,
        omega_ratio=a.omega_ratio,
        variants=rows,
    )
    print(table(entry))
    if a.json:
        docs_tables.write_json(
            a.json, dict(docs_tables.meta("stabilisers", argv, **vars(a)), stabilisers=entry)
        )


if __name__ == "__main__":
    main()
