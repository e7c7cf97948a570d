"""The host driver: overflow re-runs, time-step choice and refusal, blow-up detection.

Compilation dominates this file: every list capacity and every chunk length is a new
program, so the overflow test's reference run reuses the list capacities of the re-run.
"""

import re

import jax.numpy as jnp
import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.driver import choose_dt
from sphjax.neighbours import allocate, rebuild


@pytest.fixture(scope="module")
def tank():
    return scenes.sloshing_tank(length=0.18, depth=0.03, height=0.1, rows=5, omega_ratio=1.0)


def test_overflowed_chunk_is_rerun_with_larger_capacity(tank):
    """Ghost bands of capacity 1 overflow at once: the chunk is re-run with enlarged lists and
    ends where a run that had room from the start ends. The reference run gets lists of the
    enlarged capacities (rebuilt for the initial lattice), so it needs no retry and reuses
    the re-run's compiled programs."""
    scene, params = tank
    x0 = sj.initial_state(scene, params).x
    small = allocate(scene, x0, band_capacity=(1,) * len(allocate(scene, x0).band_capacity))
    res = sj.run(scene, params, n_steps=60, chunk_steps=20, neighbours=small)
    assert res.n_retries >= 1
    assert not bool(res.neighbours.overflowed)
    assert all(c > 1 for c in res.neighbours.band_capacity)
    ref = sj.run(
        scene, params, n_steps=60, chunk_steps=20, neighbours=rebuild(scene, x0, res.neighbours)
    )
    assert ref.n_retries == 0
    np.testing.assert_allclose(np.asarray(res.state.x), np.asarray(ref.state.x), atol=1e-6)


def test_t_end_is_reached_exactly_with_a_stable_step(tank):
    """The tank's numbers written out: dx = 0.03 m / 5 rows = 6 mm, h = 1.33 dx = 7.98 mm,
    c_s = 10 · 2√(gH) = 20 √(9.81 · 0.03) = 10.85 m/s, so the acoustic limit is
    0.25 h / c_s = 1.839e-4 s; the viscous one (0.0625 h² ρ0/μ with μ = 0.934 Pa s,
    ρ0 = 1261 kg/m³: 5.4e-3 s) and the force one are ~30 times longer. 0.01 s is 54.4 such
    steps: 55 of 0.01/55 s. At half the step, 108.8: 109; with the sound speed doubled,
    the same."""
    scene, params = tank
    acoustic = 0.25 * 1.33 * 0.006 / (20.0 * np.sqrt(9.81 * 0.03))
    assert acoustic == pytest.approx(1.839e-4, rel=1e-3)
    assert float(sj.stable_dt(scene, params)) == pytest.approx(acoustic, rel=1e-5)
    res = sj.run(scene, params, t_end=0.01)
    assert res.n_steps == 55
    assert float(res.dt) == pytest.approx(0.01 / 55, rel=1e-6)
    assert float(res.state.t) == pytest.approx(0.01, rel=1e-5)
    assert choose_dt(scene, params, t_end=0.01, dt_factor=0.5)[0] == 109
    stiffer = params.replace(c_s=2 * params.c_s)
    n, dt = choose_dt(scene, stiffer, t_end=0.01)
    assert n == 109 and float(dt) == pytest.approx(0.01 / 109, rel=1e-6)


def test_dt_beyond_the_stability_limit_is_refused_before_compute(tank):
    scene, params = tank
    limit = float(sj.stable_dt(scene, params))
    with pytest.raises(sj.ConfigError, match="exceeds the stable step"):
        sj.run(scene, params, n_steps=10, dt=2 * limit)


def test_blow_up_is_reported_at_its_exact_step_with_particle(tank):
    scene, params = tank
    limit = float(sj.stable_dt(scene, params))
    kw = dict(dt=40 * limit, allow_unstable_dt=True, chunk_steps=100)
    with pytest.raises(sj.SimulationError, match=r"blow-up: .* at step \d+ .*particle \d+") as e:
        sj.run(scene, params, n_steps=400, **kw)
    step = int(re.search(r"at step (\d+)", str(e.value)).group(1))
    assert 0 < step <= 400
    # the chunk that blew up was advanced twice: once, and once more to find the step
    assert e.value.result.rerun_steps == 100
    # The step before is still sane; the reported one is not (the chunk is re-run from its
    # start, deterministically, to find it).
    sj.run(scene, params, n_steps=step - 1, **kw)
    with pytest.raises(sj.SimulationError, match=f"at step {step} "):
        sj.run(scene, params, n_steps=step, **kw)


def test_blow_up_in_a_batch_names_the_member(tank):
    scene, params = tank
    limit = float(sj.stable_dt(scene, params))
    batch = sj.stack_params([params, params])
    with pytest.raises(sj.SimulationError, match=r"at step \d+ .*: member 1, particle \d+"):
        sj.run(scene, batch, n_steps=300, dt=[limit, 40 * limit], allow_unstable_dt=True)


def test_records_follow_record_every(tank):
    scene, params = tank
    obs = lambda sc, p, s: {"ymax": jnp.max(s.x[:, 1])}
    res = sj.run(scene, params, n_steps=40, record_every=10, observe=obs, chunk_steps=20)
    assert res.records["ymax"].shape == (4,)
    np.testing.assert_allclose(res.records["t"], np.arange(1, 5) * 10 * float(res.dt), rtol=1e-5)


def test_chunks_are_bounded_apart_from_snapshots(tank):
    """Chunks of ``chunk_steps`` between snapshots every ``snapshot_every`` steps: the
    snapshots and the run are those of one chunk per snapshot, and no chunk is longer."""
    scene, params = tank
    obs = lambda sc, p, s: {"ymax": jnp.max(s.x[:, 1])}
    snap = lambda s, nb: {"y": s.x[:, 1]}
    kw = dict(n_steps=130, record_every=10, observe=obs, snapshot=snap)
    ref = sj.run(scene, params, chunk_steps=60, **kw)
    res = sj.run(scene, params, chunk_steps=20, snapshot_every=60, **kw)
    assert (ref.longest_chunk, res.longest_chunk) == (60, 20)
    assert res.snapshots["y"].shape == ref.snapshots["y"].shape == (3, scene.n_particles)
    np.testing.assert_allclose(res.snapshots["y"], ref.snapshots["y"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.records["ymax"], ref.records["ymax"], rtol=0, atol=1e-6)
    assert res.rerun_steps == ref.rerun_steps == 0
    assert 0 < res.compile_time < res.wall_time  # a 20-step chunk is a program of its own
    with pytest.raises(sj.ConfigError, match="snapshot_every=15 must be a positive multiple"):
        sj.run(scene, params, chunk_steps=20, snapshot_every=15, **kw)


def test_chunk_bound_keeps_whole_records():
    from sphjax.driver import CHUNK_PARTICLE_STEPS, chunk_bound

    k = chunk_bound(15_000, 500)
    assert k % 500 == 0 and 0 < k * 15_000 <= CHUNK_PARTICLE_STEPS
    assert chunk_bound(15_000, 500, members=16) == 500  # one record at least


@pytest.mark.parametrize("block", [1, None])
def test_members_that_blow_up_are_held_and_the_others_go_on(tank, block):
    """``on_blowup="hold"``: of a batch of four, member 1 (Δt 8× the stable step: its list
    overflows on the way, at step ~12) and member 3 (4×: at step ~41) blow up and are held
    at the start of their chunk, their records NaN from there; members 0 and 2 end as the
    batch of the two alone does (bit for bit in blocks of one, to rounding vmapped), with
    the same lists: neither the blown members' NaN positions nor their overflow reach them
    (no enlargement)."""
    scene, params = tank
    limit = float(sj.stable_dt(scene, params))
    obs = lambda sc, p, s: {"ymax": jnp.max(s.x[:, 1]), "x": s.x}
    kw = dict(n_steps=120, record_every=20, chunk_steps=20, observe=obs, member_block=block,
              allow_unstable_dt=True)  # fmt: skip
    other = params.replace(alpha=2 * params.alpha)
    four = sj.stack_params([params, params, other, params])
    res = sj.run(scene, four, dt=[limit, 8 * limit, limit, 4 * limit], on_blowup="hold", **kw)
    two = sj.run(scene, sj.stack_params([params, other]), dt=[limit, limit], **kw)
    assert sorted(res.blown) == [1, 3]
    assert re.match(r"blow-up: .* between steps 40 and 60 .*: member 3, particle \d+", res.blown[3])
    np.testing.assert_array_equal(res.member_steps, [120, 0, 120, 40])
    y = res.records["ymax"]
    assert np.all(np.isnan(y[1])) and np.all(np.isfinite(y[3, :2])) and np.all(np.isnan(y[3, 2:]))
    assert np.all(np.isfinite(y[[0, 2]])) and np.isfinite(np.asarray(res.state.x)).all()
    sane, alone = res.records["x"][[0, 2]], two.records["x"]
    if block == 1:
        np.testing.assert_array_equal(sane, alone)
    else:  # a held member still shares its block's rebuild decision
        np.testing.assert_allclose(sane, alone, rtol=0, atol=1e-6)
    assert res.n_retries == two.n_retries == 0
    assert res.neighbours.width == two.neighbours.width


def test_on_blowup_is_checked_before_compute(tank, tmp_path):
    scene, params = tank
    batch = sj.stack_params([params, params])
    with pytest.raises(sj.ConfigError, match="on_blowup='skip' must be one of"):
        sj.run(scene, batch, n_steps=20, on_blowup="skip")
    with pytest.raises(sj.ConfigError, match="applies to a batch"):
        sj.run(scene, params, n_steps=20, on_blowup="hold")
    with pytest.raises(sj.ConfigError, match="give n_steps=40"):
        sj.run(scene, batch, n_steps=30, record_every=20, on_blowup="hold")
    with pytest.raises(sj.ConfigError, match="writes no checkpoint"):
        sj.run(scene, batch, n_steps=20, on_blowup="hold", checkpoint=tmp_path / "c.h5")
