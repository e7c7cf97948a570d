"""Calibration of the viscosity factor over whole records: a synthetic twin and interFoam.

Both fit the factor m = μ/μ_liquid of the paper's tank (no-slip walls, tank-rest start) to
the per-period maxima of the elevation at 1, 5 and 50 cm from the left wall over 10 periods,
with ``sphjax.calibrate`` and its ensemble perturbation estimator (``estimator=
"perturbation"``: ``--members`` pairs of runs at m·e^(±σ) from starts perturbed by 10⁻³ dx).

    python benchmarks/studies/calibration_studies.py twin   # glycerine, H/dx = 6, ω/ω1 = 1.0
    python benchmarks/studies/calibration_studies.py interfoam   # glycerine 1.0 → 1.1, oil 0.9
    python benchmarks/studies/calibration_studies.py twin --rows 3 --seeds 1   # a quicker look
    python benchmarks/studies/calibration_studies.py interfoam --rows 3 --liquids glycerine
    python benchmarks/studies/calibration_studies.py collect --rows 3   # twin fits stopped
                                                                        # early, from their logs
    python benchmarks/studies/calibration_studies.py scan --liquids oil --oil-rows 12 \
        --m 1,2 --seed 0
    python benchmarks/studies/calibration_studies.py interfoam --liquids oil --oil-rows 12 \
        --members 2 --m-start 4 --sigma 0.3   # a fit from the scan's best m, smoothed wider:
                                              # its own rows

``twin``: the reference is the same scene at m = 1 from a start of its own (perturbed by
10⁻³ dx, seeds 101, 102, 103: a statistical twin, not a bit-identical one); the fit starts
at m = 3. Reported: the fitted m per reference, its spread, iterations, cost.

``interfoam``: glycerine fitted to the interFoam maxima at ω/ω1 = 1.0
(tests/data/interfoam_glycerine_noslip_w1.0.csv), the misfit before and after; then a run
at ω/ω1 = 1.1 with the fitted m and its misfit against the 1.1 data (not fitted to it);
then oil at ω/ω1 = 0.9 fitted the same way (``--oil-rows``).

``scan``: no fit; one run per value of ``--m`` from the start of ``--seed``, its loss, misfit
and mean per-period maxima against the interFoam record: whether the record moves with m
more than with the start, before a fit is spent on it (processes with other seeds add rows).

Each fit appends its iterations to ``OUT/<name>.jsonl`` as they come and its summary to the
JSON (``--json``, default docs/calibration-studies.json), so an interrupted study keeps what
it measured; it also keeps ``OUT/<name>-checkpoint.json`` (calibrate's ``checkpoint``), from
which the same command, run again, resumes the fit (its wall time then adds the resumed
part to the logged one; the time between the parts does not count). Both are also kept in
the JSON under "in_progress" until the fit ends, with the record fitted, so a fit resumes
from a fresh clone of the repository too, against the same record (a twin's reference run
is not bit-identical on another CPU). ``python
benchmarks/studies/calibration_studies.py --report FILE`` writes the tables of
docs/calibration-twin.md, calibration-interfoam.md and calibration-oil.md from that JSON
(:data:`PAGES`). Costs: wall seconds of each fit and of one gradient
against one forward run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
PROBES = {"eta_1cm": 0.01, "eta_5cm": 0.05, "eta_50cm": 0.5}
PROBE_X = (0.01, 0.05, 0.5)


def tank(liquid, rows, ratio):
    from sphjax import scenes
    from sphjax.theory import liquid as table

    lq = table(liquid)
    return scenes.sloshing_tank(rows=rows, omega_ratio=ratio, rho0=lq.rho, mu=lq.mu)


def twin_reference(scene, params, periods, seed):
    """Per-period maxima of one run of ``scene`` from a start perturbed by 10⁻³ dx."""
    import jax
    import jax.numpy as jnp

    from sphjax.calibration import Reference
    from sphjax.driver import run
    from sphjax.ensemble import perturbed_states
    from sphjax.probes import depth_at
    from sphjax.tank import period_maxima, still_depth

    period = 2 * math.pi / float(params.omega)
    state = jax.tree.map(lambda a: a[0], perturbed_states(scene, params, 1, 1e-3, seed))
    px = jnp.asarray(PROBE_X, params.dtype)

    def observe(sc, p, s):
        return {"depth": depth_at(sc, s.x, px)}

    r = run(scene, params, t_end=periods * period, state=state, observe=observe,
            record_every=50, dt_factor=0.9)  # fmt: skip
    eta = r.records["depth"] - still_depth(scene)
    m, _, _ = period_maxima(r.records["t"], eta, period)
    k = np.arange(len(m), dtype=float)
    cols = tuple(f"{x:g}" for x in PROBE_X)
    return Reference(
        f"twin(seed={seed})", "maxima", k, np.asarray(m, float), np.asarray(PROBE_X), cols
    )


RECORDS = {  # liquid: (entry name, the interFoam record fitted, its ω/ω1)
    "glycerine": ("glycerine_1.0", DATA / "interfoam_glycerine_noslip_w1.0.csv", 1.0),
    "oil": ("oil_0.9", DATA / "interfoam_oil_noslip_w0.9.csv", 0.9),
}


def fitted_liquids(a) -> list[str]:
    """The liquids of ``--liquids``, in the order of :data:`RECORDS`."""
    return [liquid for liquid in RECORDS if liquid in a.liquids.split(",")]


def against(path, liquid, rows, ratio):
    """(scene, params, period, reference): the tank of ``liquid`` at H/dx = ``rows`` and
    ω/ω1 = ``ratio``, and the interFoam record at ``path`` as its per-period maxima."""
    from sphjax.calibration import load_reference

    scene, params = tank(liquid, rows, ratio)
    period = 2 * math.pi / float(params.omega)
    return scene, params, period, load_reference(path, probes=PROBES, scene=scene).maxima(period)


def record(a, liquid):
    """(entry name, record path, ω/ω1, H/dx) of ``liquid``'s interFoam case: H/dx from
    ``--rows`` for glycerine and ``--oil-rows`` for oil."""
    return (*RECORDS[liquid], a.oil_rows if liquid == "oil" else a.rows)


def method(liquid) -> dict:
    """What ``calibrate`` needs for a liquid beyond the scene: oil is rezoned every 0.1 s, the
    paper's method (and the default of ``sphjax run --liquid oil``). At H/dx = 3 and 6 eq. 7
    refuses it, but rezoned it ran the 10 periods at ω/ω1 = 0.9 (without rezoning it blew up
    at t ≈ 8.3 s at both)."""
    return dict(rezone_interval=0.1, allow_unstable=True) if liquid == "oil" else {}


def fit(name, scene, params, ref, m0, a, out, **extra):
    from sphjax.calibration import calibrate, gradient_note, rerun_note

    log_path, ck = fit_files(out, name)
    mu_liquid = float(params.mu)

    def log(entry):
        entry = dict(entry, m=entry["mu"] / mu_liquid, t_wall=time.perf_counter() - t0)
        with open(log_path, "a") as f:
            f.write(json.dumps(entry) + "\n")
        print(f"  {name} iter {entry['iteration']}: m = {entry['m']:.4f}, loss "
              f"{entry['loss']:.4g}{gradient_note(entry, ('mu',))} ({entry['t_wall']:.0f} s"
              f"{rerun_note(entry)})",
              flush=True)  # fmt: skip
        keep_progress(a.json, name, log_path, ck, ref)  # calibrate writes ck before it logs

    # a fit interrupted before its end resumes from its checkpoint when run again, or from
    # the copy of it kept in the JSON when OUT is gone (a fresh clone); its wall time goes
    # on from the logged one
    restore_progress(a.json, name, log_path, ck)
    resume = os.path.exists(ck)
    logged = read_log(log_path) if resume else []
    t0 = time.perf_counter() - (logged[-1]["t_wall"] if logged else 0.0)
    if not resume and os.path.exists(log_path):
        os.remove(log_path)  # the log of an earlier fit that ended: this one starts its own
    res = calibrate(
        scene, params.replace(mu=mu_liquid * m0), ref, names=("mu",), iterations=a.iterations,
        learning_rate=a.learning_rate, estimator="perturbation", members=a.members,
        sigma=a.sigma, log=log, tol=a.tol, average_last=a.average_last, checkpoint=ck,
        resume=resume, ensemble_loss=a.ensemble_loss, **extra,
    )  # fmt: skip
    os.remove(ck)
    keep_progress(a.json, name, None, None)  # done: its result is the record now
    return res, time.perf_counter() - t0


def read_log(log_path) -> list[dict]:
    """The entries of the per-iteration log ``log_path`` ([] without one)."""
    if not os.path.exists(log_path):
        return []
    with open(log_path) as f:
        return [json.loads(line) for line in f if line.strip()]


def fit_files(out, name):
    """(per-iteration log, checkpoint) of fit ``name`` in the folder ``out``."""
    return os.path.join(out, name + ".jsonl"), os.path.join(out, name + "-checkpoint.json")


def progress_file(path) -> str:
    """Where the fits in progress of the studies JSON ``path`` are kept: in
    ``benchmarks/progress/NAME``, not in docs/, which holds finished figures only."""
    return os.path.join(ROOT, "benchmarks", "progress", os.path.basename(path))


def keep_progress(path, name, log_path, ck, ref=None):
    """Fit ``name`` so far, its logged iterations, its checkpoint and the record ``ref`` it
    fits, into :func:`progress_file` of the JSON ``path`` under "in_progress" (tens of kB,
    most of it the start's series in the checkpoint), so that a fit whose OUT is lost
    resumes from the repository;
    ``log_path`` None: drop it (the fit is done)."""
    path = progress_file(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    kept = entry(path, "in_progress")
    kept.pop(name, None)
    if log_path is not None:
        with open(ck) as g:
            kept[name] = dict(log=read_log(log_path), checkpoint=json.load(g))
        if ref is not None:
            kept[name]["reference"] = reference_json(ref)
    save(path, "in_progress", kept)


def reference_json(ref) -> dict:
    """A record of per-period maxima as JSON (:func:`kept_reference` reads it back)."""
    return dict(path=Path(ref.path).name, values=np.asarray(ref.values).tolist(),
                probe_x=np.asarray(ref.probe_x).tolist(), columns=list(ref.columns))  # fmt: skip


def kept_reference(path, name):
    """The record that fit ``name``, in progress in the JSON ``path``, was started with
    (:func:`keep_progress`), or None."""
    from sphjax.calibration import Reference

    r = entry(progress_file(path), "in_progress").get(name, {}).get("reference")
    if r is None:
        return None
    values = np.asarray(r["values"], float)
    k = np.arange(len(values), dtype=float)
    return Reference(r["path"], "maxima", k, values, np.asarray(r["probe_x"]), tuple(r["columns"]))


def restore_progress(path, name, log_path, ck):
    """The log and checkpoint of fit ``name`` from the JSON ``path`` (:func:`keep_progress`)
    back into OUT, unless OUT has a checkpoint of its own."""
    if os.path.exists(ck):
        return
    path = progress_file(path)
    kept = entry(path, "in_progress").get(name)
    if kept is None:
        return
    from sphjax.io import atomic_path

    lines = "".join(json.dumps(e) + "\n" for e in kept["log"])
    for target, text in ((ck, json.dumps(kept["checkpoint"])), (log_path, lines)):
        with atomic_path(target) as tmp, open(tmp, "w") as f:
            f.write(text)
    print(f"  {name}: resumed from the {len(kept['log'])} iterations kept in {path}", flush=True)


def misfit(scene, params, ref, members, **extra):
    """Ensemble-mean rms misfit [m] of the per-period maxima at ``params`` (no fit)."""
    from sphjax.calibration import calibrate

    # iterations=0: forward runs only, no gradient
    r = calibrate(scene, params, ref, names=("mu",), iterations=0, estimator="perturbation",
                  members=members, **extra)  # fmt: skip
    return r.rms, r.loss


def entry(path, key) -> dict:
    """The entry ``key`` of the studies JSON ``path`` ({} when either is missing)."""
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f).get(key, {})


def save(path, key, value):
    """Entry ``key`` of the studies JSON ``path`` set to ``value``, with the command, XLA
    flags and jax version; written atomically (:func:`sphjax.io.atomic_path`). The file's
    ``xla_flags`` are those it was first written with; an entry that ran with others carries
    its own (the twin's, :func:`save_twin`), which its table's header then names."""
    import jax

    from sphjax.io import atomic_path

    data = {}
    if os.path.exists(path):
        with open(path) as f:
            data = json.load(f)
    data.setdefault("command", "python benchmarks/studies/calibration_studies.py")
    data.setdefault("xla_flags", os.environ.get("XLA_FLAGS", ""))
    data["jax_version"] = jax.__version__
    data[key] = value
    with atomic_path(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(data, f, indent=1)


def twin_key(a) -> str:
    """The twin study's entry: ``twin_rows{H/dx}``, ``_mean`` when it fits the loss of the
    members' mean (``--ensemble-loss mean``)."""
    return f"twin_rows{a.rows}" + ("_mean" if a.ensemble_loss == "mean" else "")


def twin_name(a, seed) -> str:
    """One reference's fit: ``twin-rows{H/dx}[-mean]-seed{S}``, its files' stem in OUT and
    its key under "in_progress"."""
    return twin_key(a).replace("_", "-") + f"-seed{seed}"


def twin(a):
    import jax

    scene, params = tank("glycerine", a.rows, 1.0)
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    rows = other_seeds(a, seeds)
    for seed in seeds:
        name = twin_name(a, seed)
        # a fit in progress keeps the reference it started with: a chaotic run is not
        # bit-identical on another CPU, and calibrate's checkpoint refuses another record
        ref = kept_reference(a.json, name)
        if ref is None:
            ref = twin_reference(scene, params, a.periods, seed)
        res, wall = fit(name, scene, params, ref, 3.0, a, a.out)
        m = res.values["mu"] / float(params.mu)
        rows.append(dict(seed=seed, m_fitted=m, error=m - 1.0, iterations=len(res.history) - 1,
                         loss_initial=res.history[0]["loss"], loss=res.loss, rms_m=res.rms,
                         wall_s=wall, steps=res.n_steps, members=a.members,
                         ensemble_loss=a.ensemble_loss, averaged=a.average_last,
                         m_path=[e["mu"] / float(params.mu) for e in res.history],
                         devices=jax.device_count(),  # the runs' share: mesh "auto"
                         reference_maxima=np.asarray(ref.values).tolist()))  # fmt: skip
        print(f"twin seed {seed}: m = {m:.4f} ({(m - 1) * 100:+.1f} %)", flush=True)
        save_twin(a, scene, rows)


def other_seeds(a, seeds) -> list[dict]:
    """The twin entry's rows of the references outside ``seeds``: a run over some seeds
    (``twin`` or ``collect``) keeps the others' rows, finished or stopped, as they are."""
    return [r for r in entry(a.json, twin_key(a)).get("rows", []) if r["seed"] not in seeds]


def save_twin(a, scene, rows):
    """The twin study's entry: its rows by seed, the mean fitted m and its spread."""
    rows = sorted(rows, key=lambda r: r["seed"])
    ms = [r["m_fitted"] for r in rows]
    save(a.json, twin_key(a), dict(rows=rows, mean=float(np.mean(ms)), spread=float(np.std(ms)),
         periods=a.periods, particles=scene.n_particles,
         xla_flags=os.environ.get("XLA_FLAGS", "")))  # fmt: skip


def stopped_row(path, a, average=0) -> dict:
    """What the per-iteration log ``path`` of a fit stopped before its end says: its last
    iterate (m and μ), the first and last loss, the iterations, the wall time and m by
    iteration, marked as stopped. ``average`` K ≥ 2: m and μ are the geometric mean of the
    last K iterates instead (``averaged``: K, ``m_last``: the last one; ``loss`` stays the
    last logged one, for the caller to measure anew)."""
    log = read_log(path)
    last = log[-1]
    row = dict(m_fitted=last["m"], mu=last["mu"], loss_initial=log[0]["loss"],
               loss=last["loss"], iterations=last["iteration"], wall_s=last["t_wall"],
               stopped=f"stopped after iteration {last['iteration']} of {a.iterations}",
               m_path=[e["m"] for e in log])  # fmt: skip
    if average > 1:  # the geometric mean of the last K iterates, as calibrate's
        k = min(average, len(log) - 1)  # (the start is no iterate)
        scale = math.exp(np.mean([math.log(e["m"]) for e in log[-k:]])) / last["m"]
        row.update(m_fitted=last["m"] * scale, mu=last["mu"] * scale, averaged=k,
                   m_last=last["m"])  # fmt: skip
    return row


def collect(a):
    """The twin rows of fits that were stopped before their end, from their logs
    (``OUT/twin-rows<R>[-mean]-seed<S>.jsonl``): the last logged iterate, marked as
    stopped; the entry's rows of other seeds are kept."""
    scene, _ = tank("glycerine", a.rows, 1.0)
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    rows = other_seeds(a, seeds)
    for seed in seeds:
        path = os.path.join(a.out, twin_name(a, seed) + ".jsonl")
        if not os.path.exists(path):
            continue
        row = stopped_row(path, a)
        row.pop("mu")
        rows.append(dict(seed=seed, error=row["m_fitted"] - 1.0, rms_m=None,
                         members=a.members, **row))  # fmt: skip
    save_twin(a, scene, rows)


def interfoam(a):
    out = entry(a.json, "interfoam")  # what earlier invocations measured (a liquid at a time)
    g11 = DATA / "interfoam_glycerine_noslip_w1.1.csv"
    for liquid in fitted_liquids(a):
        key, path, ratio, rows = record(a, liquid)
        scene, params, period, ref = against(path, liquid, rows, ratio)
        extra = method(liquid)
        variant = fit_variant(a)  # a fit from another start or σ: a name and rows of its own
        name = f"interfoam-{key}-rows{rows}{variant}"
        if a.from_log:  # a fit stopped before its end: its last iterate, from its log
            log_path, ck = fit_files(a.out, name)
            restore_progress(a.json, name, log_path, ck)
            row = stopped_row(log_path, a, a.average_last)
            fitted = params.replace(mu=row.pop("mu"))
            rms_loss = misfit(scene, fitted, ref, a.members, **extra)
            row["rms_m"] = rms_loss[0]
            if row.get("averaged"):  # measured at the mean
                row["loss"] = rms_loss[1]
        else:
            res, wall = fit(name, scene, params, ref, a.m_start, a, a.out, **extra)
            fitted = params.replace(mu=res.values["mu"])
            row = dict(m_fitted=res.values["mu"] / float(params.mu), averaged=res.averaged,
                       m_last=res.last["mu"] / float(params.mu),
                       loss_initial=res.history[0]["loss"], loss=res.loss, rms_m=res.rms,
                       iterations=len(res.history) - 1, wall_s=wall,
                       m_path=[h["mu"] / float(params.mu) for h in res.history],
                       warnings=list(res.warnings))  # fmt: skip
        if variant:  # the table says which fit this is
            row.update(m_start=a.m_start, sigma=a.sigma)
        # an averaged fit is a row of its own beside the last iterate's, and each resolution
        # has rows of its own; what they share (the misfit at m = 1, here and at 1.1) is
        # measured once per resolution (a fit from another start: here at its start)
        tail = "_averaged" if row.get("averaged", 1) > 1 else ""
        before = out.get(entry_key(key, rows), out.get(entry_key(key, rows, True), {}))
        same = before.get("members") == a.members
        initial = before["rms_m_initial"] if same and a.m_start == 1.0 else None
        if initial is None:  # at the fit's start, as its loss before: m = 1 unless --m-start
            start = params.replace(mu=float(params.mu) * a.m_start)
            initial = misfit(scene, start, ref, a.members, **extra)[0]
        out[entry_key(key, rows, tail, variant)] = dict(
            rows=rows, rms_m_initial=initial, members=a.members,
            rezone_interval=extra.get("rezone_interval"), particles=scene.n_particles, **row,
        )  # fmt: skip
        if key == "glycerine_1.0":
            s11, p11, _, r11 = against(g11, "glycerine", rows, 1.1)
            both = (entry_key(TRANSFER, rows), entry_key(TRANSFER, rows, True))
            t11 = next((out[k] for k in both if k in out), {}) if same else {}
            at_1 = (
                (t11["rms_m_at_1"], t11["loss_at_1"]) if t11 else misfit(s11, p11, r11, a.members)
            )
            out[entry_key(TRANSFER, rows, tail, variant)] = dict(
                zip(("rms_m_at_1", "loss_at_1"), at_1),
                **dict(zip(("rms_m_fitted", "loss_fitted"),
                           misfit(s11, p11.replace(mu=fitted.mu), r11, a.members))),
            )  # fmt: skip
        save(a.json, "interfoam", out)
        print(json.dumps(out, indent=1), flush=True)


def scan(a):
    """Whether a record can determine m at all, before a fit is spent on it: the loss, the
    rms misfit and the per-period maxima of one run (start perturbed by ``--seed``) at each
    ``--m`` value, without fitting. Rows are kept per case, resolution, m and seed, so
    processes with other seeds (or other m) add to the same entry; the spread over seeds is
    the runs' chaos, which a change of m must exceed to be seen."""
    from sphjax.calibration import calibrate
    from sphjax.tank import period_maxima

    for liquid in fitted_liquids(a):
        key, path, ratio, rows = record(a, liquid)
        scene, params, period, ref = against(path, liquid, rows, ratio)
        for m in (float(v) for v in a.m.split(",")):
            t0 = time.perf_counter()
            r = calibrate(scene, params.replace(mu=float(params.mu) * m), ref, names=("mu",),
                          iterations=0, estimator="perturbation", members=1, seed=a.seed,
                          **method(liquid))  # fmt: skip
            maxima = period_maxima(r.t, r.fitted, period)[0]  # every whole period, as ref
            row = dict(m=m, seed=a.seed, loss=r.loss, rms_m=r.rms, steps=r.n_steps,
                       rebuilds=r.history[-1].get("rebuilds"),
                       reruns=r.history[-1].get("reruns", 0),  # after a list overflow
                       rerun_steps=r.history[-1].get("rerun_steps", 0),  # of those re-runs
                       maxima_mm=(maxima.mean(axis=0) * 1e3).tolist(),
                       reference_mm=(np.asarray(ref.values).mean(axis=0) * 1e3).tolist(),
                       wall_s=time.perf_counter() - t0)  # fmt: skip
            with_rows = entry(a.json, "scan")
            case = with_rows.setdefault(entry_key(key, rows), dict(rows=rows, runs=[]))
            case["particles"] = scene.n_particles
            case["runs"] = [x for x in case["runs"] if (x["m"], x["seed"]) != (m, a.seed)]
            case["runs"].append(row)
            save(a.json, "scan", with_rows)
            print(f"scan {key} H/dx = {rows} m = {m:g} seed {a.seed}: loss {r.loss:.4g}, rms "
                  f"{r.rms * 1e3:.2f} mm ({row['wall_s']:.0f} s)", flush=True)  # fmt: skip


def scan_markdown(entry) -> str:
    lines = [
        "| case | H/dx | m | seed | loss | rms misfit [mm] | mean maxima 1 / 5 / 50 cm [mm] "
        "| interFoam [mm] | steps | list rebuilds | re-runs (list overflow) | wall [min] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, e in sorted(entry.items(), key=lambda kv: (kv[0].split("_")[0], kv[1]["rows"])):
        for r in sorted(e["runs"], key=lambda x: (x["m"], x["seed"])):
            mx = " / ".join(f"{v:.1f}" for v in r["maxima_mm"])
            rebuilds = "-" if r.get("rebuilds") is None else r["rebuilds"]
            reruns = r.get("reruns", "-")  # not kept by the earlier rows
            if r.get("rerun_steps"):  # the steps run again (a chunk's; the earlier: the whole)
                reruns = f"{reruns} ({r['rerun_steps']} steps)"
            rf = " / ".join(f"{v:.1f}" for v in r["reference_mm"])
            lines.append(
                f"| {label(key, r)} | {e['rows']} | {r['m']:g} | {r['seed']} | {r['loss']:.4g} "
                f"| {r['rms_m'] * 1e3:.2f} | {mx} | {rf} | {r['steps']} "
                f"| {rebuilds} | {reruns} | {r['wall_s'] / 60:.0f} |"
            )
    return "\n".join(lines)


def twin_markdown(entry) -> str:
    lines = [
        "| reference seed | fitted m (true 1, start 3) | error | iterations | loss start → end "
        "| rms misfit of the maxima [mm] | wall [min] | members (pairs) | CPU devices |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in entry["rows"]:
        rms = "-" if r["rms_m"] is None else f"{r['rms_m'] * 1e3:.2f}"
        its = f"{r['iterations']} ({r['stopped']})" if r.get("stopped") else r["iterations"]
        lines.append(
            f"| {r['seed']} | **{r['m_fitted']:.4f}** | {r['error'] * 100:+.1f} % | "
            f"{its} | {r['loss_initial']:.4g} → {r['loss']:.4g} | {rms} | "
            f"{r['wall_s'] / 60:.0f} | {r['members']} | {r.get('devices', '-')} |"
        )
        if r.get("m_path"):
            path = ", ".join(f"{m:.3f}" for m in r["m_path"])
            lines.append(f"| | m by iteration: {path} | | | | | | | |")
    n = len(entry["rows"])
    stopped = sum(bool(r.get("stopped")) for r in entry["rows"])
    lines.append(
        f"\n{n} reference(s), {entry['particles']} particles, {entry['periods']:g} periods: "
        f"mean fitted m {entry['mean']:.4f}, spread (std) {entry['spread']:.4f}"
        + (f" ({stopped} stopped: its last iterate)." if stopped else ".")
    )
    return "\n".join(lines)


TRANSFER = "glycerine_1.1_transfer"


def entry_key(case, rows, averaged=False, variant="") -> str:
    """The "interfoam" entry's key of a fit (``case`` "glycerine_1.0", "oil_0.9") or of the
    glycerine transfer run (:data:`TRANSFER`) at H/dx = ``rows``: "glycerine_1.0_rows6",
    "…_rows6_averaged" for the fit of the mean of the last K iterates, "…_rows6-from4-sigma0.3…"
    for a fit from another start or σ (:func:`fit_variant`)."""
    return f"{case}_rows{rows}{variant}" + ("_averaged" if averaged else "")


def fit_variant(a) -> str:
    """'' for the interFoam fits' defaults (start m = 1, σ = 0.1), else what differs, as
    '-from4-sigma0.3': the part of a fit's name and entry key that keeps it from resuming, or
    overwriting, the default fit of the same case."""
    if a.m_start == 1.0 and a.sigma == 0.1:
        return ""
    return f"-from{a.m_start:g}-sigma{a.sigma:g}"


def interfoam_markdown(entry) -> str:
    lines = [
        "| fit | H/dx | fitted m | rms misfit before → after [mm] | loss before → after "
        "| iterations | wall [min] |",
        "|---|---|---|---|---|---|---|",
    ]
    fits = sorted((k for k in entry if not k.startswith(TRANSFER)),
                  key=lambda k: (k.split("_")[0], entry[k]["rows"], k))  # fmt: skip
    for key in fits:
        r = entry[key]
        before = r.get("rms_m_initial")
        b = f"{before * 1e3:.2f}" if before is not None else "-"
        its = f"{r['iterations']} ({r['stopped']})" if r.get("stopped") else r["iterations"]
        lines.append(
            f"| {label(key, r)} | {r['rows']} | **{r['m_fitted']:.4f}** | "
            f"{b} → {r['rms_m'] * 1e3:.2f} | {r['loss_initial']:.4g} → {r['loss']:.4g} | "
            f"{its} | {r['wall_s'] / 60:.0f} |"
        )
        if r.get("m_path") and not (r.get("averaged", 1) > 1 and key[:-9] in entry):
            path = ", ".join(f"{m:.3f}" for m in r["m_path"])
            lines.append(f"| | m by iteration: {path} | | | | | |")
    rows = sorted({entry[k]["rows"] for k in fits if k.startswith("glycerine_1.0")})
    for n in rows:
        last, avg = entry.get(entry_key(TRANSFER, n)), entry.get(entry_key(TRANSFER, n, True))
        if not (last or avg):
            continue
        at_1 = (last or avg)["rms_m_at_1"]
        parts = [f"{at_1 * 1e3:.2f} mm at m = 1"]
        if last:
            parts.append(f"{last['rms_m_fitted'] * 1e3:.2f} mm at the fitted m (the last iterate)")
        if avg:
            k = entry[entry_key("glycerine_1.0", n, True)]["averaged"]
            parts.append(f"{avg['rms_m_fitted'] * 1e3:.2f} mm at the mean of the last {k}")
        lines.append(f"\nTransfer to ω/ω1 = 1.1 at H/dx = {n} (not fitted): rms misfit "
                     + ", ".join(parts) + ".")  # fmt: skip
    return "\n".join(lines)


def label(key, r) -> str:
    """The table's name of an interFoam fit: 'glycerine ω/ω1 = 1.0', '… (mean of last 8)'."""
    liquid, ratio = key.split("_")[:2]
    tail = f" (mean of last {r['averaged']})" if r.get("averaged", 1) > 1 else ""
    if "m_start" in r:  # a fit from another start or σ than the defaults
        tail += f" (from m = {r['m_start']:g}, σ = {r['sigma']:g})"
    return f"{liquid} ω/ω1 = {ratio}{tail}"


RENDER = {
    "twin_rows3": twin_markdown,
    "twin_rows6": twin_markdown,
    "twin_rows3_mean": twin_markdown,
    "twin_rows6_mean": twin_markdown,
    "interfoam": interfoam_markdown,
    "scan": scan_markdown,
}

# The page under docs/ of each table: the twins, the interFoam fits, the oil scan at H/dx = 12.
PAGES = {
    "twin_rows3": "calibration-twin.md",
    "twin_rows6": "calibration-twin.md",
    "twin_rows3_mean": "calibration-twin.md",
    "twin_rows6_mean": "calibration-twin.md",
    "interfoam": "calibration-interfoam.md",
    "scan": "calibration-oil.md",
}


def main(argv=None):
    import sys

    if argv is None and "--report" in sys.argv:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        import docs_tables

        src = sys.argv[sys.argv.index("--report") + 1]
        with open(src) as f:
            held = json.load(f)
        pages = [p for p in dict.fromkeys(PAGES.values()) if any(PAGES.get(k) == p for k in held)]
        if not pages:
            raise SystemExit(f"{src} holds none of the tables {', '.join(RENDER)}")
        for page in pages:  # each page once, with the tables the JSON holds for it
            render = {k: fn for k, fn in RENDER.items() if PAGES[k] == page}
            docs_tables.report(
                src, str(ROOT / "docs" / page), "calibration_studies", render, "studies"
            )
        return
    from sphjax.devices import xla_flags_problem

    if problem := xla_flags_problem():  # a device count XLA would drop: say so, run nothing
        sys.exit(f"calibration_studies: {problem}")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["twin", "interfoam", "collect", "scan"])
    ap.add_argument("--rows", type=int, default=6)
    ap.add_argument("--oil-rows", type=int, default=6)
    ap.add_argument("--liquids", default="glycerine,oil", help="interfoam: which fits to run")
    ap.add_argument("--periods", type=float, default=10.0)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=101, help="twin: seeds from this one on")
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--m-start", type=float, default=1.0,
                    help="interfoam: the fit's start, m = μ/μ_liquid (default 1)")  # fmt: skip
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--learning-rate", type=float, default=0.2)
    ap.add_argument("--tol", type=float, default=0.0)
    ap.add_argument(
        "--ensemble-loss",
        choices=["members", "mean"],
        default="members",
        help="calibrate's ensemble_loss: the mean of the members' losses, or the loss of "
        "their mean maxima",
    )
    ap.add_argument(
        "--average-last",
        type=int,
        default=0,
        metavar="K",
        help="the fitted m is the geometric mean of the last K iterates (calibrate's "
        "average_last; with --from-log, of the last K logged ones)",
    )
    ap.add_argument(
        "--from-log",
        action="store_true",
        help="interfoam: fit nothing; take each fit's last iterate from its log (a fit stopped "
        "before its end) and measure the misfits there",
    )
    ap.add_argument("--m", default="1,2", help="scan: the values of m, comma-separated")
    ap.add_argument("--seed", type=int, default=0, help="scan: the start's perturbation")
    ap.add_argument("--out", default="sphjax-out/calibration")
    ap.add_argument("--json", default=str(ROOT / "docs" / "calibration-studies.json"))
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    {"twin": twin, "interfoam": interfoam, "collect": collect, "scan": scan}[a.what](a)


if __name__ == "__main__":
    main()
