"""Frequency sweeps: one vmapped program equals the single runs, sharded equals
unsharded, the CLI end to end, bad input refused before compute; the glycerine response
(paper Fig. 4) as a slow test.

The fast tests share one tiny tank (L = 0.12 m, H = 0.03 m, H/dx = 3: 36 particles, a gentle
A = 2 mm sway) and one batch of three frequencies, so the compiled chunk is reused across
tests.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.cli import main
from sphjax.io import read_result, write_result
from sphjax.sweep import (
    pad_batch,
    read_sweep,
    run_sweep,
    sweep_params,
)
from sphjax.tank import ProbeDepths, plan_batch

TANK = dict(length=0.12, depth=0.03, height=0.1, rows=3, amplitude=0.002)
RATIOS = (1.6, 1.8, 2.0)  # short periods: one period is ≈ 1000 steps
PROBES = (0.01, 0.05, 0.09)
SWEEP = dict(periods=1, records_per_period=20, mesh=None, member_block=None)  # None: vmapped
CLI_TANK = ["--length", "0.12", "--depth", "0.03", "--tank-height", "0.1", "--rows", "3"]
CLI_TANK += ["--amplitude", "0.002"]
CLI_SWEEP = ["--omega-ratios", "1.6,1.8,2.0", "--periods", "1", "--records-per-period", "20"]
CLI_SWEEP += ["--probes", "0.01,0.05,0.09", "--devices", "1"]


@pytest.fixture(scope="module")
def tiny():
    scene, params = scenes.sloshing_tank(**TANK)
    batch = sweep_params(scene, params, RATIOS)
    return scene, params, batch, run_sweep(scene, batch, PROBES, **SWEEP)


def test_vmapped_sweep_equals_the_single_runs(tiny):
    """Each member of the batch against the same member run alone, with the same step count
    and Δt. The programs differ only in when the lists are rebuilt (the batch rebuilds when
    any member needs it), which changes the order of the neighbour sums: float32 rounding,
    ≈ 1e-7 relative per step. Over ≈ 1.4k steps of a sloshing wave the measured difference
    is ≈ 1e-6 m (2e-4 of dx = 1 cm); we allow 2e-5 m of elevation, 0.2 % of dx and 0.1 % of
    the ≈ 10-20 mm wave heights."""
    scene, params, batch, sw = tiny
    assert sw.eta.shape[0] == 3 and sw.maxima.shape == (3, 1, 3)
    assert np.all(np.isfinite(sw.maxima))  # the records within each member's steps: below
    n_rec = sw.t.shape[1]
    every = sw.steps // n_rec
    depth = TANK["depth"]
    # One list with room to spare for the three runs: the default (tight) one overflows as
    # the wave runs up a wall, and every enlargement, like every fresh list, is a recompile.
    from sphjax.neighbours import _band_counts, allocate

    x0 = sj.initial_state(scene, params).x
    caps = tuple(2 * c + 8 for c in _band_counts(scene, x0))
    roomy = allocate(scene, x0, capacity_multiplier=2.0, band_capacity=caps)
    for i, r in enumerate(RATIOS):
        p = params.replace(omega=float(np.asarray(batch.omega)[i]))
        n = int(sw.member_steps[i])
        one = sj.run(
            scene,
            p,
            n_steps=n,
            dt=float(sw.dt[i]),
            observe=ProbeDepths(PROBES),
            record_every=every,
            chunk_steps=n,
            neighbours=roomy,
        )
        assert one.n_retries == 0
        m = n // every
        np.testing.assert_allclose(one.records["t"], sw.t[i, :m], rtol=1e-6)
        np.testing.assert_allclose(one.records["depth"] - depth, sw.eta[i, :m], atol=2e-5)
        assert np.all(np.isnan(sw.t[i, m:])) and np.all(np.isnan(sw.eta[i, m:]))  # held
        assert sw.omega_ratio[i] == pytest.approx(r, rel=1e-6)
    # Each member ran its own period at its own stable step: steps ∝ period (to a record of
    # rounding, and the longest to a chunk), Δt within the stable step and within 10 % of it.
    limit = np.asarray(sj.stable_dt(scene, batch))
    assert np.all(sw.dt <= limit * (1 + 1e-6)) and np.all(sw.dt > 0.9 * limit)
    np.testing.assert_allclose(sw.member_steps * sw.dt, sw.period, rtol=1e-6)
    np.testing.assert_allclose(sw.t[np.arange(3), sw.member_steps // every - 1], sw.period,
                               rtol=1e-5)  # fmt: skip
    assert sw.member_steps[2] < 0.9 * sw.member_steps[0]  # the fastest member took fewer


def test_common_member_steps_run_the_longest_count_for_all(tiny):
    """``member_steps="common"``: every member takes the longest member's step count, its Δt
    shrunk to fit its period (Δt ∝ period), with no record held; the same elevations as
    the members' own counts to within what Δt changes (float32 rounding and the time
    discretisation over one gentle period: 0.1 mm of the ≈ 0.3-0.7 mm maxima)."""
    scene, params, batch, own = tiny
    sw = run_sweep(scene, batch, PROBES, **dict(SWEEP, member_steps="common"))
    assert np.all(sw.member_steps == sw.steps) and np.all(np.isfinite(sw.t))
    np.testing.assert_allclose(sw.dt * np.asarray(RATIOS), sw.dt[0] * RATIOS[0], rtol=1e-6)
    np.testing.assert_allclose(sw.t[:, -1], sw.period, rtol=1e-5)
    np.testing.assert_allclose(sw.mean, own.mean, atol=1e-4)


def test_members_are_dealt_to_devices_so_their_steps_balance():
    from sphjax.sweep import balanced_order

    counts = np.array([800, 400, 700, 300, 0, 0])
    order = balanced_order(counts, 2)
    assert sorted(order.tolist()) == list(range(6))
    assert counts[order[:3]].sum() == counts[order[3:]].sum() == 1100
    assert balanced_order(counts, 1).tolist() == [0, 2, 1, 3, 4, 5]


@pytest.mark.parametrize("block", [1, None])
def test_a_member_that_has_taken_its_steps_is_held(tiny, block):
    """``run(member_steps=...)``: each member ends at its own step count (its clock reads
    steps × Δt), its later records NaN, in blocks of one (skipped) and vmapped (selected);
    chunks of 28 steps, so that one member stops inside a chunk."""
    scene, _, batch, _ = tiny
    steps = np.array([70, 35, 14])
    dt = np.array([1e-4, 2e-4, 3e-4])
    res = sj.run(scene, batch, n_steps=70, dt=dt, record_every=7, chunk_steps=28,
                 member_steps=steps, member_block=block)  # fmt: skip
    np.testing.assert_allclose(np.asarray(res.state.t), steps * dt, rtol=1e-5)
    t = res.records["t"]
    assert t.shape == (3, 10)
    for i, n in enumerate(steps):
        np.testing.assert_allclose(t[i, : n // 7], 7 * dt[i] * np.arange(1, n // 7 + 1), rtol=1e-5)
        assert np.all(np.isnan(t[i, n // 7 :]))
    np.testing.assert_array_equal(res.member_steps, steps)


@pytest.mark.parametrize(
    "steps, n, message",
    [
        ([1, 2], 70, "3 integers"),
        ([0.5, 1, 1], 70, "3 integers"),
        ([7, 7, 99999], 70, "between 0 and"),
        ([7, 7, 7], 72, "give n_steps=77"),
    ],
)
def test_bad_member_steps_are_refused_before_compute(steps, n, message):
    scene, params = scenes.sloshing_tank(**TANK)
    batch = sweep_params(scene, params, RATIOS)
    with pytest.raises(sj.ConfigError, match=message):
        sj.run(scene, batch, n_steps=n, dt=1e-5, record_every=7, member_steps=steps)


def test_common_duration_runs_the_slowest_period_for_all(tiny):
    scene, params, batch, _ = tiny
    two = sweep_params(scene, params, (1.6, 2.0))
    n, dt, every, chunk = plan_batch(scene, two, 1.0, "common", 20, 1.0, 40)
    np.testing.assert_allclose(dt, dt[0])  # one end time, one Δt
    period = 2 * np.pi / np.asarray(two.omega)
    assert n * dt[0] == pytest.approx(period.max(), rel=1e-6)
    assert n % chunk == 0 and chunk % every == 0
    assert n // every >= 20 * period.max() / period.min()  # 20 records per fastest period


def test_padding_to_the_device_count():
    scene, params = scenes.sloshing_tank(**TANK)
    batch = sweep_params(scene, params, (0.9, 1.0, 1.1))
    padded, b = pad_batch(batch, 2)
    assert b == 3 and np.asarray(padded.omega).shape == (4,)
    assert np.asarray(padded.omega)[3] == np.asarray(padded.omega)[2]


SHARDED = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    import numpy as np
    from sphjax import scenes
    from sphjax.sweep import device_mesh, run_sweep, sweep_params
    assert len(jax.devices()) == 2, jax.devices()
    scene, params = scenes.sloshing_tank(**{tank})
    batch = sweep_params(scene, params, {ratios})
    sw = run_sweep(scene, batch, {probes}, periods=1, records_per_period=20,
                   mesh=device_mesh())
    np.savez(sys.argv[1], eta=sw.eta, t=sw.t, n_devices=sw.n_devices)
    """
)


def test_sharded_over_two_host_devices_equals_unsharded(tiny, tmp_path):
    """Three members over two CPU devices (padded to four, the padding dropped). Each device
    takes its own rebuild decisions, so the neighbour order may differ from the one-device
    run: float32 rounding only, the same 2e-5 m as the single-run comparison."""
    _, _, _, sw = tiny
    out = tmp_path / "sharded.npz"
    code = SHARDED.format(tank=TANK, ratios=RATIOS, probes=PROBES)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", code, str(out)], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(out)
    assert int(got["n_devices"]) == 2
    assert got["eta"].shape == sw.eta.shape
    np.testing.assert_allclose(got["t"], sw.t, rtol=1e-6)
    np.testing.assert_allclose(got["eta"], sw.eta, atol=2e-5)


def test_the_sweep_command_splits_a_cpu_host_into_a_device_per_core():
    """``sphjax sweep`` asks JAX for one CPU device per core it may run on (at most one per
    member; ``--devices`` when given), and keeps the user's own XLA_FLAGS split."""
    from sphjax.devices import cpu_devices

    cores = len(os.sched_getaffinity(0))
    assert cpu_devices(8, None) == min(cores, 8)
    assert cpu_devices(1, None) == 1
    assert cpu_devices(8, 3) == 3
    code = (
        "from sphjax.devices import split_cpu; import jax; split_cpu(3); print(jax.device_count())"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    for flags, want in ((None, "3"), ("--xla_force_host_platform_device_count=2", "2")):
        e = dict(env, **({"XLA_FLAGS": flags} if flags else {}), JAX_PLATFORMS="cpu")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert proc.stdout.split()[-1] == want, (flags, proc.stdout)


_WAIT_AT_A_COLLECTIVE = """
import sys, time
import sphjax.devices as dv
dv.RENDEZVOUS_FLAGS["xla_cpu_collective_call_warn_stuck_timeout_seconds"] = int(sys.argv[1])
dv.split_cpu(2)
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, PartitionSpec as P
def nap(i):  # device 0 reaches the all-reduce 3 s after device 1
    if int(i) == 0:
        time.sleep(3.0)
    return np.float32(0)
def f(x):
    z = jax.pure_callback(nap, jax.ShapeDtypeStruct((), jnp.float32), jax.lax.axis_index("m"))
    return jax.lax.psum(x + z, "m")
mesh = Mesh(np.array(jax.devices()[:2]), ("m",))
print(jax.jit(jax.shard_map(f, mesh=mesh, in_specs=P("m"), out_specs=P()))(jnp.ones(2)))
"""


def test_split_devices_do_not_warn_of_an_ordinary_wait():
    """The devices sphjax splits meet at collectives with XLA's stuck warning moved to
    :data:`sphjax.devices.RENDEZVOUS_FLAGS` (10 minutes): a device 3 s late is reported with
    the warning set to 1 s, and not with the default."""
    from sphjax.devices import RENDEZVOUS_FLAGS

    assert RENDEZVOUS_FLAGS["xla_cpu_collective_call_warn_stuck_timeout_seconds"] >= 600
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    said = {}
    for warn in (1, 600):
        proc = subprocess.run([sys.executable, "-c", _WAIT_AT_A_COLLECTIVE, str(warn)],
                              capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        said[warn] = "may be stuck" in proc.stderr
    assert said == {1: True, 600: False}, said


def test_sweep_over_two_processes_equals_unsharded(tiny, tmp_path):
    """Several hosts, as two processes on this one (``sphjax sweep --distributed``: CPU
    collectives over gloo, one device each): the mesh spans both processes, every process
    gathers each chunk's outputs, process 0 writes, and the result equals the one-device run
    to float32 rounding."""
    import socket

    _, _, _, sw = tiny
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        address = f"localhost:{sock.getsockname()[1]}"
    out = tmp_path / "two-processes.h5"
    args = ["sweep", *CLI_TANK, *CLI_SWEEP[:-2], "--output", str(out), "--no-figures"]
    args += ["--json", "--distributed", "--coordinator", address, "--num-processes", "2"]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    # Both processes compile: with the persistent cache one of them could load a program
    # while the other compiles it, and reach the first collective more than gloo's 30 s
    # ahead on a loaded machine (seen once: "Gloo context initialization failed").
    env["SPHJAX_COMPILE_CACHE"] = "off"
    code = "import sys; from sphjax.cli import main; sys.exit(main(sys.argv[1:]))"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, *args, "--process-id", str(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    # gloo prints a line of its own on stdout; process 1 prints no summary and writes nothing
    assert "{" not in outs[1][0]
    summary = json.loads(outs[0][0][outs[0][0].index("{") :])
    assert len(summary["devices"]) == 2
    got = read_sweep(out)["records"]
    assert got["elevation"].shape == sw.eta.shape
    np.testing.assert_allclose(got["t"], sw.t, rtol=1e-6)
    np.testing.assert_allclose(got["elevation"], sw.eta, atol=2e-5)


def test_cli_sweep_writes_hdf5_json_and_figure_and_plot_redraws(tiny, tmp_path, capsys):
    _, _, _, sw = tiny
    out = tmp_path / "s.h5"
    rc = main(["sweep", *CLI_TANK, *CLI_SWEEP, "--output", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert [m["omega_ratio"] for m in summary["members"]] == pytest.approx(RATIOS)
    assert summary["sphjax_version"] == sj.__version__
    assert set(summary["members"][0]["probes"]) == {"0.01", "0.05", "0.09"}
    data = read_sweep(out)
    assert data["sphjax_version"] == sj.__version__
    assert data["params"]["omega"].shape == (3,)
    assert data["records"]["elevation"].shape == sw.eta.shape
    np.testing.assert_allclose(data["stats"]["mean"], sw.mean, atol=2e-5)
    np.testing.assert_allclose(data["stats"]["mean"], data["stats"]["maxima"].mean(axis=1))
    fig = tmp_path / "s-response.png"
    assert fig.stat().st_size > 0
    fig.unlink()
    assert main(["plot", str(out)]) == 0
    assert fig.stat().st_size > 0


def test_a_sweep_over_the_roll_amplitude_reports_the_loads(tmp_path, capsys):
    """``--omega-ratios 1.8,1.8 --roll-degs 1,3 --amplitude 0``: two members of one ω rolled
    by 1° and 3°; each reports its base shear and the energy the tank puts in per cycle,
    both larger for the larger roll (in the summary, the HDF5 and the loads figure); the
    batch's members match a roll list given to the library."""
    out = tmp_path / "r.h5"
    argv = ["sweep", *CLI_TANK[:-2], "--amplitude", "0", "--omega-ratios", "1.8,1.8",
            "--roll-degs", "1,3", "--periods", "1", "--records-per-period", "20",
            "--probes", "0.01,0.09", "--devices", "1", "--output", str(out), "--json"]  # fmt: skip
    assert main(argv) == 0
    members = json.loads(capsys.readouterr().out)["members"]
    assert [m["roll"] for m in members] == pytest.approx([np.radians(1), np.radians(3)])
    small, large = (m["loads"] for m in members)
    assert 0 < small["tank_work"] < large["tank_work"]
    assert 0 < small["force_x"] < large["force_x"]
    data = read_sweep(out)
    np.testing.assert_allclose(data["stats"]["tank_work"], [small["tank_work"],
                                                            large["tank_work"]])  # fmt: skip
    assert (tmp_path / "r-loads.png").stat().st_size > 0
    scene, params = scenes.sloshing_tank(**{**TANK, "amplitude": 0.0, "roll": 0.02})
    batch = sweep_params(scene, params, (1.8, 1.8), rolls=(0.01, 0.03), pivot_heights=(0.0, -0.1))
    np.testing.assert_allclose(np.asarray(batch.roll), [0.01, 0.03])
    np.testing.assert_allclose(np.asarray(batch.pivot), [[0.06, 0.0], [0.06, -0.1]])
    with pytest.raises(sj.ConfigError, match="heaves: the scene does not heave"):
        sweep_params(scene, params, (1.8,), heaves=(0.001,))


def test_plot_redraws_a_run_result(tmp_path, capsys):
    """`sphjax plot` on a `sphjax run` file (written here without compute)."""
    scene, params = scenes.sloshing_tank(**TANK)
    x = scene.lattice()
    n = len(x)
    t = np.linspace(0.01, 1.0, 50)
    eta = 1e-3 * np.sin(6 * t)[:, None] * np.ones(3)
    snaps = {
        "t": np.array([0.5, 1.0]),
        "x": np.stack([x, x]),
        "v": np.zeros((2, n, 2)),
        "delta": np.zeros((2, n)),
        "vort": np.ones((2, n)),
    }
    path = tmp_path / "r.h5"
    write_result(
        path,
        scene,
        params,
        records={"t": t, "elevation": eta, "probe_x": np.asarray(PROBES)},
        snapshots=snaps,
        meta={"liquid": "glycerine", "wall": "no-slip", "omega_ratio": 1.2},
    )
    assert read_result(path)["meta"]["omega_ratio"] == 1.2
    assert main(["plot", str(path), "--output", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig-probes.png").stat().st_size > 0
    assert (tmp_path / "fig-vorticity.png").stat().st_size > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--omega-ratios", ""], "at least one"),
        (["--omega-ratios=-1,1"], "must be finite and > 0"),
        (["--omega-ratios", "0.9,x"], "give numbers"),
        (["--omega-ratios", "0.9,1.1,1.3", "--amplitudes", "0.01,0.02"], "has 2 values"),
        (["--omega-ratios", "0.9,1.1", "--mus", "1,1,1"], "has 3 values"),
        (["--omega-ratios", "0.9,1.1", "--amplitudes=-0.01"], "must be finite and > 0"),
        (["--mus", "1.0", "--alphas", "0.1"], "do not combine"),
        (["--mus", "0.0001"], "cannot be stable"),
        (["--periods", "0.5"], "must be ≥ 1"),
        (["--duration", "common", "--member-block", "0"], "must be ≥ 1"),
        (["--probes", "0.01,0.5"], "outside the tank"),
        (["--omega-ratios", "0.9,1.1", "--alphas", "0.1,0.2,0.3"], "has 3 values"),
    ],
)
def test_bad_sweep_input_is_refused_before_compute(args, message, tmp_path, capsys):
    rc = main(["sweep", *CLI_TANK, "--output", str(tmp_path / "x.h5"), *args])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not (tmp_path / "x.h5").exists()


def test_plot_refuses_a_missing_or_foreign_file(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "none.h5")]) == 2
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    assert main(["plot", str(bad)]) == 2
    assert "not an HDF5 file" in capsys.readouterr().err


@pytest.mark.slow
def test_glycerine_response_peaks_near_the_first_mode(tmp_path):
    """The default sweep (glycerine, no-slip, H/dx = 6, 10 periods per member, 8 frequencies
    over 0.5-2.0, each member its own step count): the mean per-period maximum at 5 cm from
    the wall peaks at ω/ω1 = 1.1 ± 0.05 (the paper: near 1.1; the grid's neighbours are 1.0
    and 1.25), and the curve is smooth (no member blew up): every value finite and below
    10 cm, and no interior member more than twice, or less than half, both of its
    neighbours (an isolated spike or dip). Measured (2026-12, 2 cores, `sphjax sweep`):
    24.2 mm at 1.1 against 22.0 at 1.25 and 18.7 at 1.0, 9.1 min wall."""
    from sphjax.cli_sweep import QUICK_ROWS
    from sphjax.sweep import DEFAULT_RATIOS

    scene, params = scenes.sloshing_tank(rows=QUICK_ROWS)
    batch = sweep_params(scene, params, DEFAULT_RATIOS)
    sw = run_sweep(scene, batch, (0.01, 0.05, 0.5), periods=10)
    assert np.all(np.isfinite(sw.mean)) and np.all(np.isfinite(sw.std))
    at5 = sw.mean[:, 1]
    peak = sw.omega_ratio[int(np.argmax(at5))]
    assert abs(peak - 1.1) <= 0.05, (sw.omega_ratio, at5)
    for i in range(1, len(at5) - 1):
        lo, hi = min(at5[i - 1], at5[i + 1]), max(at5[i - 1], at5[i + 1])
        assert 0.5 * lo <= at5[i] <= 2.0 * hi, (i, at5)
    assert np.all(sw.mean < 0.1)  # below 10 cm: nothing blew up into a jet


@pytest.mark.slow
def test_an_overflow_in_one_member_reruns_only_that_chunk(tiny):
    """Ghost bands with exactly the initial populations (no room): they fit at the start and
    overflow once a member's liquid runs up a wall. The chunk where any member overflows is
    re-run for the batch with larger lists, the chunks before it are kept (the progress count
    never goes back), and the result matches the sweep with room to spare (the same float32
    reordering bound as above)."""
    from sphjax.neighbours import _band_counts, allocate

    scene, params, batch, sw = tiny
    n_rec = sw.t.shape[1]
    every = sw.steps // n_rec
    x0 = sj.initial_state(scene, params).x
    small = allocate(scene, x0, band_capacity=tuple(_band_counts(scene, x0)))
    import jax
    import jax.numpy as jnp

    nb = jax.tree.map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), small)
    seen = []
    res = sj.run(
        scene,
        batch,
        n_steps=sw.steps,
        dt=sw.dt,
        observe=ProbeDepths(PROBES),
        record_every=every,
        chunk_steps=4 * every,
        neighbours=nb,
        member_steps=sw.member_steps,
        progress=lambda done, total: seen.append(done),
    )
    assert res.n_retries >= 1
    assert seen == sorted(seen) and seen[-1] == sw.steps
    np.testing.assert_allclose(res.records["depth"] - TANK["depth"], sw.eta, atol=2e-5)


def test_a_member_that_blows_up_is_held_and_the_others_finish(tiny, monkeypatch, capsys):
    """A blow-up of one member (injected at the second chunk into the member moving fastest)
    no longer ends the sweep: the member is held, named with its message in ``blown``, its
    statistics are NaN, and the others' maxima are those of the sweep without it (to the
    rounding of the vmapped batch's shared rebuilds, 2e-5 m as above). With
    ``on_blowup="raise"`` the sweep ends as before."""
    import jax.numpy as jnp

    import sphjax.driver as driver

    scene, params, batch, clean = tiny
    real, calls = driver._diagnose_members, []

    def injected(scene_, state, when, running):
        found = real(scene_, state, when, running)
        calls.append(1)
        if len(calls) == 2:
            speed = np.asarray(jnp.max(jnp.abs(state.v), axis=(1, 2)))
            speed = np.where(np.asarray(running), speed, -1.0)
            found = {**found, int(np.argmax(speed)): "blow-up: injected " + when}
        return found

    monkeypatch.setattr(driver, "_diagnose_members", injected)
    sw = run_sweep(scene, batch, PROBES, **SWEEP)
    ((i, message),) = sw.blown.items()
    assert "injected" in message
    assert np.all(np.isnan(sw.maxima[i])) and np.isnan(sw.loads["force_x"][i])
    others = [j for j in range(len(RATIOS)) if j != i]
    assert np.all(np.isfinite(sw.maxima[others]))
    np.testing.assert_allclose(sw.maxima[others], clean.maxima[others], rtol=0, atol=2e-5)
    whole, checks = driver._diagnose, []

    def injected_whole(scene_, state, when, b):  # the check of the whole batch, "raise"
        checks.append(1)
        return "blow-up: injected " + when if len(checks) == 2 else whole(scene_, state, when, b)

    monkeypatch.setattr(driver, "_diagnose", injected_whole)
    with pytest.raises(sj.SimulationError, match="injected"):
        run_sweep(scene, batch, PROBES, **SWEEP, on_blowup="raise")
