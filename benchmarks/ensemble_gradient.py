"""The ensemble gradient estimator over whole runs, against central differences of ⟨L⟩.

The paper's tank with glycerine (no-slip walls, ω/ω1 = 1.0, tank-rest start), H/dx = 3,
10 periods (≈ 6.7·10⁴ steps). The loss of one member is the calibration loss: the mean
square misfit of the soft per-period maxima at 1, 5 and 50 cm from the left wall against the
interFoam maxima of the same case (tests/data/interfoam_glycerine_noslip_w1.0.csv),
normalised by their mean square. ⟨L⟩ is its mean over M members whose starts differ by
10⁻³ dx (:func:`sphjax.ensemble.perturbed_states`). The parameter is the viscosity factor
m = μ/μ_glycerine, differentiated in log m.

At each m, the script computes

- the reference: the central difference [⟨L⟩(m e^h) − ⟨L⟩(m e^−h)] / 2h, the two ensembles
  sharing their starts (paired), with the standard error of the mean of the members'
  differences;
- the estimates of d⟨L⟩/dlog m by filtered forward-mode tangents
  (:class:`sphjax.ensemble.EnsembleObjective`), for each filter asked, with their standard
  error over the members, and the cost of one estimate against one forward ensemble.

    python benchmarks/ensemble_gradient.py              # three m, ~1.5 h of one core
    python benchmarks/ensemble_gradient.py --m 1 --periods 2 --fd-members 4   # a quick look

Writes the JSON (``--json``, default docs/ensemble-gradient.json) and its table beside it
(docs/ensemble-gradient.md) after each m; ``--report FILE.json`` rewrites the table only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
REFERENCE = DATA / "interfoam_glycerine_noslip_w1.0.csv"
PROBES = {"eta_1cm": 0.01, "eta_5cm": 0.05, "eta_50cm": 0.5}


def reference_maxima(path, period):
    """The interFoam series as per-period maxima (a :class:`Reference` of kind "maxima")."""
    from sphjax.calibrate import Reference, load_reference
    from sphjax.tank import period_maxima

    ref = load_reference(path, probes=PROBES)
    m, _, _ = period_maxima(ref.t, ref.values, period)
    return Reference(
        str(path), "maxima", np.arange(len(m), dtype=float), m, ref.probe_x, ref.columns
    )


def build(rows, ratio, periods, members, seed, records_per_period, neighbours=None, **kw):
    import jax.numpy as jnp

    from sphjax import scenes
    from sphjax.calibrate import _loss_fn
    from sphjax.ensemble import EnsembleObjective
    from sphjax.probes import depth_at
    from sphjax.run import choose_dt
    from sphjax.tank import still_depth

    scene, params = scenes.sloshing_tank(rows=rows, omega_ratio=ratio)
    period = 2 * math.pi / float(params.omega)
    t_end = periods * period
    n0, dt0 = choose_dt(scene, params, t_end=t_end, dt_factor=0.9)
    rec = max(1, round(period / records_per_period / float(np.asarray(dt0))))
    n = int(math.ceil(n0 / rec)) * rec
    dt = t_end / n
    ref = reference_maxima(REFERENCE, period)
    probe_x = jnp.asarray(ref.probe_x, params.dtype)
    depth = still_depth(scene)
    times = np.arange(1, n // rec + 1) * rec * dt
    temperature = 0.02 * float(np.max(np.abs(ref.values)))
    loss, _, _ = _loss_fn(ref, times, depth, 0.0, period, temperature)

    def observe(sc, p, s):
        return {"depth": depth_at(sc, s.x, probe_x)}

    if "window_periods" in kw:
        kw["window"] = max(1, round(kw.pop("window_periods") * records_per_period)) * rec
    obj = EnsembleObjective(
        scene, params, loss, names=("mu",), members=members, n_steps=n, dt=dt,
        observe=observe, record_every=rec, seed=seed, neighbours=neighbours, **kw,
    )  # fmt: skip
    return obj, float(params.mu)


def parse_estimators(text):
    """'perturbation:0.1,reset:0.05@1' → [(name, options, only at these m or None)]: a spec
    ending in @m1;m2 is measured at those m only."""
    out = []
    for full in (t for t in text.split(",") if t):
        spec, _, at = full.partition("@")
        only = [float(v) for v in at.split(";")] if at else None
        kind, _, arg = spec.partition(":")
        if kind == "perturbation":
            out.append((spec, dict(estimator="perturbation", sigma=float(arg or 0.1)), only))
        elif kind in ("reset", "smooth", "none"):
            out.append((spec, dict(estimator="tangent", filter=kind,
                                   window_periods=float(arg or 0.1)), only))  # fmt: skip
        else:
            raise SystemExit(f"unknown estimator {spec!r}")
    return out


HEADER = """# The ensemble gradient estimator against central differences

<!-- written by `python benchmarks/ensemble_gradient.py` from docs/ensemble-gradient.json;
do not edit -->

Glycerine, no-slip, ω/ω1 = 1.0, H/dx = {rows} ({particles} particles), {periods:g} periods
({steps} steps), tank-rest start; the loss of a member is the calibration loss against the
interFoam per-period maxima at 1, 5 and 50 cm. d⟨L⟩/dlog m: the reference is the paired
central difference of ⟨L⟩ (step {h:g} in log m, {fd_members} members on starts of their own);
each estimate uses {members} members (seed 0). ± one standard error over the members.
"agrees": the sign matches and the two differ by at most 2 combined standard errors. Cost:
seconds of one estimate per member over seconds of one forward run of one member, in the same
process. XLA flags: `{xla}`.

| m = μ/μ0 | FD reference | estimator | estimate | runs | cost per member | agrees |
|---|---|---|---|---|---|---|
"""


def report(data, path):
    """The markdown table of a results JSON (``data``) into ``path``."""
    res = data["results"]
    if not res:
        return
    a = data["args"]
    head = HEADER.format(rows=a["rows"], particles=res[0]["particles"], periods=a["periods"],
                         steps=res[0]["steps"], h=a["h"], fd_members=a["fd_members"],
                         members=a["members"], xla=data["xla_flags"] or "default")  # fmt: skip
    lines = []
    for r in res:
        for e in r["estimates"]:
            lines.append(
                f"| {r['m']:g} | {r['fd']:.4f} ± {r['fd_se']:.4f} | {e['estimator']} "
                f"| {e['grad']:.4f} ± {e['grad_se']:.4f} | {e['runs']} "
                f"| {e['cost_per_member_run']:.2f} | {'yes' if e['agrees'] else 'no'} |"
            )
    with open(path + ".tmp", "w") as f:
        f.write(head + "\n".join(lines) + "\n")
    os.replace(path + ".tmp", path)


def timed(f, *args):
    """(f(*args), wall seconds, seconds of it spent compiling)."""
    from sphjax.run import _COMPILE_SECONDS

    c0, t0 = _COMPILE_SECONDS[0], time.perf_counter()
    out = f(*args)
    return out, time.perf_counter() - t0, _COMPILE_SECONDS[0] - c0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=3)
    ap.add_argument("--omega-ratio", type=float, default=1.0)
    ap.add_argument("--periods", type=float, default=10.0)
    ap.add_argument("--members", type=int, default=6, help="members of each estimate")
    ap.add_argument("--fd-members", type=int, default=12, help="members of the reference")
    ap.add_argument("--m", default="1,0.5,2", help="viscosity factors m = μ/μ0")
    ap.add_argument("--h", type=float, default=0.2, help="central-difference step in log m")
    ap.add_argument(
        "--estimators", default="perturbation:0.1,reset:0.05@1",
        help="perturbation:σ, reset:W, smooth:W or none:W (W in periods), comma-separated; "
        "a suffix @m1;m2 measures one at those m only",
    )  # fmt: skip
    ap.add_argument("--records-per-period", type=int, default=100)
    ap.add_argument("--json", default=str(Path(__file__).resolve().parents[1] / "docs" /
                                          "ensemble-gradient.json"))  # fmt: skip
    ap.add_argument("--report", default=None, help="only rewrite the table of this JSON")
    a = ap.parse_args(argv)
    if a.report:
        with open(a.report) as f:
            report(json.load(f), os.path.splitext(a.report)[0] + ".md")
        return
    estimators = parse_estimators(a.estimators)
    out = dict(command="python benchmarks/ensemble_gradient.py", args=vars(a),
               xla_flags=os.environ.get("XLA_FLAGS", ""), results=[])  # fmt: skip
    case = (a.rows, a.omega_ratio, a.periods)
    nb = None
    for m in (float(v) for v in a.m.split(",")):
        row = {"m": m}
        # the reference: paired central differences on starts of their own (seed 1000)
        fd, mu0 = build(*case, a.fd_members, 1000, a.records_per_period, nb)
        lp, t_p, c_p = timed(fd.values, [mu0 * m * math.exp(a.h)])
        lm, t_m, c_m = timed(fd.values, [mu0 * m * math.exp(-a.h)])
        t_fwd = min(t_p - c_p, t_m - c_m)  # one forward ensemble of fd_members runs
        nb = fd.first_list()
        d = (lp - lm) / (2 * a.h)
        row.update(
            steps=fd.n_steps, particles=fd.scene.n_particles, fd_members=a.fd_members,
            fd=float(d.mean()), fd_se=float(d.std(ddof=1) / math.sqrt(a.fd_members)),
            fd_h=a.h, loss_at_plus_h=float(lp.mean()), loss_at_minus_h=float(lm.mean()),
            forward_s_per_run=t_fwd / a.fd_members, compile_s=c_p + c_m,
        )  # fmt: skip
        print(f"m = {m}: FD d<L>/dlog m = {row['fd']:.4f} ± {row['fd_se']:.4f} "
              f"({a.fd_members} pairs, {fd.n_steps} steps, {t_fwd / a.fd_members:.1f} s a run)",
              flush=True)  # fmt: skip
        row["estimates"] = []
        for name, kw, only in estimators:
            if only is not None and m not in only:
                continue
            obj, _ = build(*case, a.members, 0, a.records_per_period, nb, **kw)
            (val, g), t_g, c_g = timed(obj.value_and_grad, [mu0 * m])
            t_g -= c_g  # an overflow re-run, if any, is counted
            se = obj.standard_error()
            # d/dlog m = μ d/dμ
            est = dict(estimator=name, members=a.members, runs=obj.runs, loss=val,
                       grad=g["mu"] * mu0 * m, grad_se=se["mu"] * mu0 * m, cost_s=t_g,
                       compile_s=c_g,
                       cost_per_member_run=t_g / (a.members * t_fwd / a.fd_members))  # fmt: skip
            est["agrees"] = bool(
                np.sign(est["grad"]) == np.sign(row["fd"])
                and abs(est["grad"] - row["fd"]) <= 2 * math.hypot(est["grad_se"], row["fd_se"])
            )
            row["estimates"].append(est)
            print(f"   {name}: {est['grad']:.4f} ± {est['grad_se']:.4f} ({obj.runs} runs, "
                  f"{est['cost_per_member_run']:.2f} × a forward run per member; agrees "
                  f"within 2 SE: {est['agrees']})", flush=True)  # fmt: skip
        out["results"].append(row)
        tmp = a.json + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(out, fh, indent=1)
        os.replace(tmp, a.json)
        report(out, os.path.splitext(a.json)[0] + ".md")


if __name__ == "__main__":
    main()
