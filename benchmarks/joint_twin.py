"""A synthetic twin fitted jointly: one μ to references at several frequencies at once.

    python benchmarks/joint_twin.py --json docs/joint-twin.json   # H/dx = 6, 3 seed sets
    python benchmarks/joint_twin.py --rows 3 --seed-sets 1 --iterations 4   # a quick look
    python benchmarks/joint_twin.py --report docs/joint-twin.json   # the table, run nothing

The paper's tank (glycerine, no-slip walls, tank-rest start) at H/dx = ``--rows``. A seed set
k is one reference per ω/ω1 of ``--ratios`` (default 1.0, 0.9, 1.1): the per-period maxima at
1, 5 and 50 cm over ``--periods`` periods of one run at m = μ/μ_glycerine = 1 from a start
perturbed by 10⁻³ dx, of seed ``--first-seed`` + k + 100 j for the j-th ratio (so the
references at ω/ω1 = 1.0 are those of the single-record twin fits of
``benchmarks/studies/calibration_studies.py twin``: seeds 101, 102, 103). The fit starts at
m = 3 and fits μ to all of a set's references at once (``sphjax.calibrate`` with
``JointReference``s, the perturbation estimator over ``--members`` pairs of runs per
reference, the members' loss, m the geometric mean of the last ``--average-last``
iterates), and reports m per seed set, its error, and the sets' spread against the single
record fits' (from ``--single``, the single fits' JSON): joint fitting should bring each m
within 3 % and the spread down by at least √(references).

Each set's references are kept in ``OUT/set<k>-references.json`` once made (a chaotic run is
not bit-identical on another CPU, and the fit's checkpoint refuses another record), its
iterations in ``OUT/set<k>.jsonl``, its checkpoint in ``OUT/set<k>-checkpoint.json`` and,
once finished, its result in ``OUT/set<k>-result.json``: the same command, run again,
resumes where it stopped. ``--json`` is written after each set. The
table goes into the region ``<!-- joint_twin: joint_twin -->`` of ``--page``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import docs_tables  # noqa: E402

ROOT = docs_tables.ROOT
PROBE_X = (0.01, 0.05, 0.5)
SCRIPT = "joint_twin"


def tank(rows: int, ratio: float):
    """The paper's glycerine tank at H/dx = ``rows`` and ω/ω1 = ``ratio``."""
    from sphjax import scenes
    from sphjax.theory import liquid

    lq = liquid("glycerine")
    return scenes.sloshing_tank(rows=rows, omega_ratio=ratio, rho0=lq.rho, mu=lq.mu)


def twin_reference(rows: int, ratio: float, periods: float, seed: int):
    """Per-period maxima at the probes of one run at m = 1 from a start of ``seed``."""
    import jax

    from sphjax.calibration import Reference
    from sphjax.driver import run
    from sphjax.ensemble import perturbed_states
    from sphjax.tank import ProbeDepths, period_maxima, still_depth

    scene, params = tank(rows, ratio)
    period = 2 * math.pi / float(params.omega)
    state = jax.tree.map(lambda a: a[0], perturbed_states(scene, params, 1, 1e-3, seed))
    r = run(scene, params, t_end=periods * period, state=state, observe=ProbeDepths(PROBE_X),
            record_every=50, dt_factor=0.9)  # fmt: skip
    m, _, _ = period_maxima(r.records["t"], r.records["depth"] - still_depth(scene), period)
    k = np.arange(len(m), dtype=float)
    cols = tuple(f"{x:g}" for x in PROBE_X)
    return Reference(f"twin(ratio={ratio:g}, seed={seed})", "maxima", k, np.asarray(m, float),
                     np.asarray(PROBE_X), cols)  # fmt: skip


def references(a, k: int):
    """Set k's references (made once, then read from OUT), with their ratios and seeds."""
    from sphjax.calibration import Reference

    ratios = [float(r) for r in a.ratios.split(",")]
    seeds = [a.first_seed + k + 100 * j for j in range(len(ratios))]
    path = os.path.join(a.out, f"set{k}-references.json")
    if os.path.exists(path):
        with open(path) as f:
            kept = json.load(f)
        refs = [Reference(r["path"], "maxima", np.arange(len(r["values"]), dtype=float),
                          np.asarray(r["values"]), np.asarray(r["probe_x"]), tuple(r["columns"]))
                for r in kept]  # fmt: skip
        return refs, ratios, seeds
    refs = [twin_reference(a.rows, r, a.periods, s) for r, s in zip(ratios, seeds)]
    rows = [dict(path=r.path, values=r.values.tolist(), probe_x=r.probe_x.tolist(),
                 columns=list(r.columns)) for r in refs]  # fmt: skip
    docs_tables.write_json(path, rows)
    return refs, ratios, seeds


def fit_set(a, k: int) -> dict:
    """The joint fit of set k, resumed from its checkpoint where one is left."""
    from sphjax.calibration import JointReference, calibrate, gradient_note

    refs, ratios, seeds = references(a, k)
    scene, params = tank(a.rows, ratios[0])
    mu = float(params.mu)
    log_path = os.path.join(a.out, f"set{k}.jsonl")
    ck = os.path.join(a.out, f"set{k}-checkpoint.json")
    resume = os.path.exists(ck)
    logged = [json.loads(s) for s in open(log_path)] if resume and os.path.exists(log_path) else []
    t0 = time.perf_counter() - (logged[-1]["t_wall"] if logged else 0.0)

    def log(entry):
        entry = dict(entry, m=entry["mu"] / mu, t_wall=time.perf_counter() - t0)
        with open(log_path, "a") as f:
            f.write(json.dumps(entry) + "\n")
        shares = ", ".join(f"{entry.get(f'ref{j}_share', math.nan):.2f}" for j in range(len(refs)))
        print(f"  set {k} iter {entry['iteration']}: m = {entry['m']:.4f}, loss "
              f"{entry['loss']:.4g}{gradient_note(entry, ('mu',))}, shares {shares} "
              f"({entry['t_wall']:.0f} s)", flush=True)  # fmt: skip

    if not resume and os.path.exists(log_path):
        os.remove(log_path)
    entries = [JointReference(r, omega_ratio=x) for r, x in zip(refs, ratios)]
    res = calibrate(
        scene, params.replace(mu=a.m_start * mu), entries, names=("mu",),
        iterations=a.iterations, learning_rate=a.learning_rate, estimator="perturbation",
        members=a.members, sigma=a.sigma, log=log, average_last=a.average_last,
        checkpoint=ck, resume=resume,
    )  # fmt: skip
    os.remove(ck)
    m = res.values["mu"] / mu
    return dict(
        set=k, seeds=seeds, ratios=ratios, m_fitted=m, error=m - 1.0,
        iterations=len(res.history) - 1, loss_initial=res.history[0]["loss"], loss=res.loss,
        rms_m=res.rms, wall_s=time.perf_counter() - t0, steps=res.n_steps,
        m_path=[e["mu"] / mu for e in res.history],
        parts=[dict(ratio=x, seed=s, loss_initial=p.loss_initial, loss=p.loss,
                    rms_initial_m=p.rms_initial, rms_m=p.rms)
               for x, s, p in zip(ratios, seeds, res.parts)],
    )  # fmt: skip


def single_spread(path: str, rows: int):
    """The spread (std) of the single-record twin fits at H/dx = ``rows``, or None."""
    if not os.path.exists(path):
        return None
    with open(path) as f:
        entry = json.load(f).get(f"twin_rows{rows}")
    return None if entry is None else float(entry["spread"])


def measure(a) -> dict:
    os.makedirs(a.out, exist_ok=True)
    sets = []
    for k in range(a.seed_sets):
        done = os.path.join(a.out, f"set{k}-result.json")  # a finished set is not fitted again
        if os.path.exists(done):
            with open(done) as f:
                sets.append(json.load(f))
        else:
            sets.append(fit_set(a, k))
            docs_tables.write_json(done, sets[-1])
        print(f"set {k}: m = {sets[-1]['m_fitted']:.4f} ({sets[-1]['error'] * 100:+.1f} %)",
              flush=True)  # fmt: skip
        entry = summarise(a, sets)
        if a.json:
            data = docs_tables.meta(SCRIPT, **vars(a))
            docs_tables.write_json(a.json, dict(data, joint_twin=entry))
    return summarise(a, sets)


def summarise(a, sets) -> dict:
    ms = [s["m_fitted"] for s in sets]
    single = single_spread(a.single, a.rows)
    n = len(a.ratios.split(","))
    return dict(sets=sets, rows=a.rows, periods=a.periods, members=a.members,
                mean=float(np.mean(ms)), spread=float(np.std(ms)), single_spread=single,
                target_spread=None if single is None else single / math.sqrt(n))  # fmt: skip


def table(entry) -> str:
    rows = []
    for s in entry["sets"]:
        parts = "; ".join(f"{p['ratio']:g}: {p['rms_initial_m'] * 1e3:.2f} → "
                          f"{p['rms_m'] * 1e3:.2f}" for p in s["parts"])  # fmt: skip
        rows.append([", ".join(map(str, s["seeds"])), f"**{s['m_fitted']:.4f}**",
                     f"{s['error'] * 100:+.1f} %", s["iterations"],
                     f"{s['loss_initial']:.4g} → {s['loss']:.4g}", parts,
                     f"{s['wall_s'] / 60:.0f}"])  # fmt: skip
    single, n = entry.get("single_spread"), len(entry["sets"][0]["ratios"])
    tail = (f"{len(entry['sets'])} seed set(s): mean m {entry['mean']:.4f}, spread "
            f"{entry['spread']:.4f}")  # fmt: skip
    if single is not None:
        tail += (f" (the single-record fits at ω/ω1 = 1.0: {single:.4f}; √{n} smaller: "
                 f"{entry['target_spread']:.4f})")  # fmt: skip
    caption = (
        f"H/dx = {entry['rows']}, {entry['periods']:g} periods, {entry['members']} members "
        "a reference, m from 3"
    )
    cols = [
        "seeds",
        "fitted m (true 1)",
        "error",
        "iterations",
        "loss start → end",
        "rms misfit of the maxima by ω/ω1 [mm]",
        "wall [min]",
    ]
    return docs_tables.markdown_table(caption, cols, rows) + "\n" + tail + "\n"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=6)
    ap.add_argument("--ratios", default="1.0,0.9,1.1")
    ap.add_argument("--seed-sets", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=101)
    ap.add_argument("--periods", type=float, default=10.0)
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--m-start", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--learning-rate", type=float, default=0.2)
    ap.add_argument("--average-last", type=int, default=6)
    ap.add_argument("--out", default="sphjax-out/joint-twin", help="references, logs, checkpoints")
    ap.add_argument(
        "--single",
        default=os.path.join(ROOT, "docs", "calibration-studies.json"),
        help="the single-record twin fits' JSON (their spread)",
    )
    docs_tables.add_arguments(ap, os.path.join(ROOT, "docs", "calibration-twin.md"))
    a = ap.parse_args(argv)
    if a.report:
        docs_tables.report(a.report, a.page, SCRIPT, {"joint_twin": table})
        return
    entry = measure(a)
    print(table(entry), flush=True)


if __name__ == "__main__":
    main()
