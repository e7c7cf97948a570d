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

    python benchmarks/studies/ensemble_gradient.py              # three m, ~1.5 h of one core
    python benchmarks/studies/ensemble_gradient.py --m 1 --periods 2 --fd-members 4   # a quick look

Writes the JSON (``--json``, default docs/ensemble-gradient.json) and its table beside it
(docs/ensemble-gradient.md) after each m; ``--report FILE.json`` rewrites the table only.
More members for an m already measured: run again with another ``--seed`` (and
``--fd-from`` the first JSON, to reuse its reference), then pool the files:

    python benchmarks/studies/ensemble_gradient.py --m 2 --seed 1 --members 12 \
        --fd-from docs/ensemble-gradient.json --json more.json
    python benchmarks/studies/ensemble_gradient.py --merge docs/ensemble-gradient.json more.json \
        --json docs/ensemble-gradient.json

Pooling uses the members' counts, means and standard deviations, so it is exact: the pooled
standard error is the one the union of the members would have.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs_tables

import docs_tables  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "tests" / "data"
REFERENCE = DATA / "interfoam_glycerine_noslip_w1.0.csv"
PROBES = {"eta_1cm": 0.01, "eta_5cm": 0.05, "eta_50cm": 0.5}


def reference_maxima(path, period):
    """The interFoam series as per-period maxima (a :class:`Reference` of kind "maxima")."""
    from sphjax.calibration import Reference, load_reference
    from sphjax.tank import period_maxima

    ref = load_reference(path, probes=PROBES)
    m, _, _ = period_maxima(ref.t, ref.values, period)
    return Reference(
        str(path), "maxima", np.arange(len(m), dtype=float), m, ref.probe_x, ref.columns
    )


def build(rows, ratio, periods, members, seed, records_per_period, neighbours=None, **kw):
    import jax.numpy as jnp

    from sphjax import scenes
    from sphjax.calibration import loss_function
    from sphjax.driver import choose_dt
    from sphjax.ensemble import EnsembleObjective
    from sphjax.probes import depth_at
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
    loss, _, _ = loss_function(ref, times, depth, 0.0, period, temperature)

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

<!-- written by `python benchmarks/studies/ensemble_gradient.py` from docs/ensemble-gradient.json;
do not edit -->

Glycerine, no-slip, ω/ω1 = 1.0, H/dx = {rows} ({particles} particles), {periods:g} periods
({steps} steps), tank-rest start; the loss of a member is the calibration loss against the
interFoam per-period maxima at 1, 5 and 50 cm. d⟨L⟩/dlog m: the reference is the paired
central difference of ⟨L⟩ (its step h in log m in brackets, {fd_members} members on starts of
their own); an estimate is compared with the reference of its own step (σ = h) where one was
measured (JSON: the estimate's ``agrees`` and ``fd_h``); the table sets each estimate beside
every reference of its m. Each estimate pools the members of its seeds ({seeds}). ± one
standard error over the members. "agrees": the sign matches and the two differ by at most 2
combined standard errors. Cost:
seconds of one estimate per member over seconds of one forward run of one member, in the same
process. XLA flags: `{xla}`.

| m = μ/μ0 | FD reference (h) | estimator | estimate | members | cost per member | agrees |
|---|---|---|---|---|---|---|
"""


def report(data, path):
    """The markdown table of a results JSON (``data``) into ``path``."""
    res = data["results"]
    if not res:
        return
    a = data["args"]
    seeds = sorted({s for r in res for e in r["estimates"] for s in e.get("seeds", [0])})
    head = HEADER.format(rows=a["rows"], particles=res[0]["particles"], periods=a["periods"],
                         steps=res[0]["steps"], fd_members=a["fd_members"],
                         seeds=", ".join(map(str, seeds)),
                         xla=data["xla_flags"] or "default")  # fmt: skip
    lines = []
    for r in sorted(res, key=lambda r: r["m"]):
        refs = references(r)
        for ref in refs:
            fd = f"| {r['m']:g} | {ref['fd']:.4f} ± {ref['fd_se']:.4f} ({ref['fd_h']:g}) "
            if not r["estimates"]:
                lines.append(fd + "| — | | | | |")
            for e in r["estimates"]:
                ok = agrees(e["grad"], e["grad_se"], ref["fd"], ref["fd_se"])
                lines.append(
                    fd + f"| {e['estimator']} | {e['grad']:.4f} ± {e['grad_se']:.4f} "
                    f"| {e['members']} | {e['cost_per_member_run']:.2f} | {'yes' if ok else 'no'} |"
                )
    with open(path + ".tmp", "w") as f:
        f.write(head + "\n".join(lines) + "\n")
    os.replace(path + ".tmp", path)


REFERENCE_KEYS = ("fd", "fd_se", "fd_h", "fd_members", "loss_at_plus_h", "loss_at_minus_h",
                  "forward_s_per_run", "fd_samples")  # fmt: skip


def references(row) -> list[dict]:
    """The row's central differences: its own, then those of other steps (``references``)."""
    return [{k: row[k] for k in REFERENCE_KEYS if k in row}] + row.get("references", [])


def reference_for(row, estimator) -> dict:
    """The reference an estimate is compared with: the one whose step h equals the
    perturbation estimator's σ (for one parameter the estimator is a central difference of
    step σ on starts of its own, so that is what it estimates), else the row's own."""
    kind, _, arg = estimator.partition(":")
    refs = references(row)
    if kind == "perturbation":
        same = [r for r in refs if math.isclose(r["fd_h"], float(arg or 0.1))]
        if same:
            return same[0]
    return refs[0]


def agrees(grad, se, fd, fd_se):
    """The sign matches and the two differ by at most 2 combined standard errors."""
    return bool(np.sign(grad) == np.sign(fd) and abs(grad - fd) <= 2 * math.hypot(se, fd_se))


def pooled(parts):
    """(n, mean, standard error) of the union of groups given as (n, mean, standard error)."""
    n = sum(k for k, _, _ in parts)
    mean = sum(k * g for k, g, _ in parts) / n
    # each group's sum of squares about its mean, (k − 1) s², with s = se √k
    ss = sum((k - 1) * k * se**2 + k * (g - mean) ** 2 for k, g, se in parts)
    return n, mean, math.sqrt(ss / (n - 1) / n)


def merge(files):
    """The results of several JSON files, pooled: per m, the estimates of one estimator over
    their seeds (a seed counted once); the reference of the first file that computed it, and
    those of other steps h beside it (``references``)."""
    datas = [json.load(open(f)) for f in files]
    rows = {}
    for d in datas:
        for r in d["results"]:
            row = rows.setdefault(r["m"], {k: v for k, v in r.items() if k != "estimates"})
            if "fd_from" in row and "fd_from" not in r:
                row.update({k: v for k, v in r.items() if k != "estimates"})
            for ref in references(r) if "fd_from" not in r else []:
                if all(not math.isclose(ref["fd_h"], o["fd_h"]) for o in references(row)):
                    row.setdefault("references", []).append(ref)
            for e in r["estimates"]:
                row.setdefault("parts", {}).setdefault(e["estimator"], {})
                for s in e.get("seeds", [0]):
                    row["parts"][e["estimator"]].setdefault(s, e)
    out = dict(datas[0], results=[])
    for _, row in sorted(rows.items()):
        row["estimates"] = []
        for name, by_seed in row.pop("parts", {}).items():
            es = list({id(e): e for e in by_seed.values()}.values())
            n, g, se = pooled([(e["members"], e["grad"], e["grad_se"]) for e in es])
            cost = sum(e["cost_per_member_run"] * e["members"] for e in es) / n
            ref = reference_for(row, name)
            row["estimates"].append(dict(
                estimator=name, members=n, grad=g, grad_se=se, cost_per_member_run=cost,
                seeds=sorted(by_seed), runs=sum(e["runs"] for e in es), fd_h=ref["fd_h"],
                agrees=agrees(g, se, ref["fd"], ref["fd_se"]), parts=es,
            ))  # fmt: skip
        out["results"].append(row)
    out["merged_from"] = [os.path.basename(f) for f in files]
    return out


COMPILE_SECONDS = [0.0]  # tracing, lowering and XLA compilation since the first timed call


def _on_duration(event: str, duration: float, **_) -> None:
    if event.startswith("/jax/core/compile/"):
        COMPILE_SECONDS[0] += duration


@functools.cache
def _listen() -> None:
    """Count JAX's compile events into COMPILE_SECONDS from now on (once per process)."""
    import jax

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def timed(f, *args):
    """(f(*args), wall seconds, seconds of it spent compiling)."""
    _listen()
    c0, t0 = COMPILE_SECONDS[0], time.perf_counter()
    out = f(*args)
    return out, time.perf_counter() - t0, COMPILE_SECONDS[0] - c0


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
    ap.add_argument("--json", default=str(Path(__file__).resolve().parents[2] / "docs" /
                                          "ensemble-gradient.json"))  # fmt: skip
    ap.add_argument("--report", default=None, help="only rewrite the table of this JSON")
    ap.add_argument("--seed", type=int, default=0, help="seed of the estimates' members")
    ap.add_argument("--fd-from", default=None, help="reuse the references of this JSON")
    ap.add_argument("--merge", nargs="+", default=None, help="pool these JSON into --json")
    a = ap.parse_args(argv)
    if a.report:
        with open(a.report) as f:
            report(json.load(f), os.path.splitext(a.report)[0] + ".md")
        return
    if a.merge:
        out = merge(a.merge)
        docs_tables.write_json(a.json, out)
        report(out, os.path.splitext(a.json)[0] + ".md")
        return
    known = {}
    if a.fd_from:
        with open(a.fd_from) as f:
            known = {r["m"]: r for r in json.load(f)["results"]}
    estimators = parse_estimators(a.estimators)
    out = dict(command="python benchmarks/studies/ensemble_gradient.py", args=vars(a),
               xla_flags=os.environ.get("XLA_FLAGS", ""), results=[])  # fmt: skip
    case = (a.rows, a.omega_ratio, a.periods)
    nb = None
    for m in (float(v) for v in a.m.split(",")):
        row = {"m": m}
        if m in known:  # the reference computed before, with its timing
            row.update({k: v for k, v in known[m].items() if k != "estimates"})
            row["fd_from"] = os.path.basename(a.fd_from)
        else:
            nb = reference(row, a, case, m, nb)
        row["estimates"] = []
        for name, kw, only in estimators:
            if only is not None and m not in only:
                continue
            obj, mu0 = build(*case, a.members, a.seed, a.records_per_period, nb, **kw)
            (val, g), t_g, c_g = timed(obj.value_and_grad, [mu0 * m])
            nb = obj.first_list()
            t_g -= c_g  # an overflow re-run, if any, is counted
            se = obj.standard_error()
            t_fwd = row["forward_s_per_run"]
            # d/dlog m = μ d/dμ
            est = dict(estimator=name, members=a.members, seeds=[a.seed], runs=obj.runs,
                       loss=val, grad=g["mu"] * mu0 * m, grad_se=se["mu"] * mu0 * m,
                       samples=(obj.last_grads[:, 0] * mu0 * m).tolist(), cost_s=t_g,
                       compile_s=c_g,
                       cost_per_member_run=t_g / (a.members * t_fwd))  # fmt: skip
            est["agrees"] = agrees(est["grad"], est["grad_se"], row["fd"], row["fd_se"])
            row["estimates"].append(est)
            print(f"   {name}: {est['grad']:.4f} ± {est['grad_se']:.4f} ({obj.runs} runs, "
                  f"{est['cost_per_member_run']:.2f} × a forward run per member; agrees "
                  f"within 2 SE: {est['agrees']})", flush=True)  # fmt: skip
        out["results"].append(row)
        docs_tables.write_json(a.json, out)
        report(out, os.path.splitext(a.json)[0] + ".md")


def reference(row, a, case, m, nb):
    """The paired central difference of ⟨L⟩ at m into ``row``, on starts of their own
    (seed 1000); returns the neighbour list its runs left."""
    fd, mu0 = build(*case, a.fd_members, 1000, a.records_per_period, nb)
    lp, t_p, c_p = timed(fd.values, [mu0 * m * math.exp(a.h)])
    lm, t_m, c_m = timed(fd.values, [mu0 * m * math.exp(-a.h)])
    t_fwd = min(t_p - c_p, t_m - c_m)  # one forward ensemble of fd_members runs
    d = (lp - lm) / (2 * a.h)
    row.update(
        steps=fd.n_steps, particles=fd.scene.n_particles, fd_members=a.fd_members,
        fd=float(d.mean()), fd_se=float(d.std(ddof=1) / math.sqrt(a.fd_members)),
        fd_h=a.h, loss_at_plus_h=float(lp.mean()), loss_at_minus_h=float(lm.mean()),
        forward_s_per_run=t_fwd / a.fd_members, compile_s=c_p + c_m, fd_samples=d.tolist(),
    )  # fmt: skip
    print(f"m = {m}: FD d<L>/dlog m = {row['fd']:.4f} ± {row['fd_se']:.4f} "
          f"({a.fd_members} pairs, {fd.n_steps} steps, {t_fwd / a.fd_members:.1f} s a run)",
          flush=True)  # fmt: skip
    return fd.first_list()


if __name__ == "__main__":
    main()
