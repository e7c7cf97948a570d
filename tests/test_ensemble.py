"""The ensemble estimator (sphjax.ensemble): perturbed starts, tangent filters, gradients of
the ensemble-averaged loss against central differences."""

import dataclasses
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import scenes
from sphjax.config import ConfigError
from sphjax.driver import SimulationError, simulate
from sphjax.ensemble import (
    EnsembleObjective,
    _smooth,
    dropped_members,
    perturbed_states,
    standard_error,
    tangent_filter,
)
from sphjax.grad import Objective
from sphjax.integrate import prime
from sphjax.neighbours import allocate
from sphjax.probes import depth_at
from sphjax.state import initial_state

# A short tank (0.3 m, H/dx = 3: 45 particles) swayed at its first mode: cheap, and its
# exact tangent over a few hundred steps is not yet chaotic.
LENGTH, DEPTH = 0.3, 0.06


@pytest.fixture(scope="module")
def tank():
    scene, params = scenes.sloshing_tank(length=LENGTH, depth=DEPTH, rows=3, omega_ratio=1.0)
    return scene, params


def _observe(sc, p, s):
    return {"depth": depth_at(sc, s.x, jnp.asarray([0.02, 0.15], s.x.dtype))}


def _loss(records):
    return jnp.mean((records["depth"] - DEPTH) ** 2) * 1e4


def test_perturbed_starts_differ_by_the_asked_scale(tank):
    scene, params = tank
    s = perturbed_states(scene, params, 3, scale=1e-3, seed=1)
    x0 = initial_state(scene, params).x
    d = np.asarray(s.x - x0[None]) / scene.dx
    assert d.shape == (3,) + x0.shape
    assert 0.7e-3 < float(np.std(d)) < 1.3e-3  # N(0, 1) · 1e-3 dx, 270 draws
    assert not np.allclose(d[0], d[1])
    np.testing.assert_array_equal(perturbed_states(scene, params, 2, 0.0).x[1], x0)
    with pytest.raises(ConfigError, match="members"):
        perturbed_states(scene, params, 0)


def test_smoothing_keeps_uniform_fields_and_damps_particle_scale_ones(tank):
    scene, params = tank
    x = initial_state(scene, params).x
    nb = allocate(scene, x)
    ones = jnp.ones(x.shape[0], x.dtype)
    (u,) = _smooth(scene, x, nb.idx, [ones])
    np.testing.assert_allclose(np.asarray(u), 1.0, rtol=1e-6)
    # a checkerboard (the lattice's shortest wave) loses most of its amplitude in one pass
    i = np.round(np.asarray(x) / scene.dx - 0.5).astype(int)
    chess = jnp.asarray((-1.0) ** (i[:, 0] + i[:, 1]), x.dtype)
    (c,) = _smooth(scene, x, nb.idx, [chess])
    assert float(jnp.max(jnp.abs(c))) < 0.5


def test_the_filter_changes_derivatives_only(tank):
    """Records with a filter applied are bit for bit those without; the tangents are not."""
    scene, params = tank
    nb = allocate(scene, initial_state(scene, params).x)
    dt = jnp.asarray(2e-4, params.dtype)

    def run(mu, between):
        p = params.replace(mu=mu)
        s = prime(scene, p, initial_state(scene, p), nb)
        out = simulate(scene, p, s, nb, n_steps=200, dt=dt, observe=_observe, record_every=20,
                       between_records=between)  # fmt: skip
        return out[2]["depth"]

    filt = tangent_filter(scene, 40, "reset")
    mu = params.mu
    plain = jax.jit(lambda m: run(m, None))(mu)
    filtered = jax.jit(lambda m: run(m, filt))(mu)
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(filtered))
    tangent = lambda f: jax.jit(lambda m: jax.jvp(f, (m,), (jnp.ones_like(m),))[1])(mu)
    t_plain = tangent(lambda m: run(m, None))
    t_reset = tangent(lambda m: run(m, filt))
    # equal up to the first window end (step 40, records 0-1), different after it
    np.testing.assert_allclose(np.asarray(t_reset[:2]), np.asarray(t_plain[:2]), rtol=1e-5)
    assert not np.allclose(np.asarray(t_reset[-1]), np.asarray(t_plain[-1]), rtol=1e-2)


def test_without_a_filter_one_member_is_the_exact_gradient(tank):
    scene, params = tank
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20)
    exact = Objective(scene, params, _loss, **kw).forward_grad()
    ens = EnsembleObjective(
        scene, params, _loss, members=1, scale=0.0, estimator="tangent", filter="none", **kw
    )
    val, g = ens.value_and_grad()
    assert val == pytest.approx(exact[0], rel=1e-5)
    assert g["mu"] == pytest.approx(exact[1]["mu"], rel=1e-4)


def test_an_overflowed_list_is_enlarged_counted_and_changes_nothing(tank):
    """Ghost bands of capacity 1 overflow at once: the runs start again with a larger list,
    counted in ``reruns``, and give the losses and estimates of an objective that had room
    from the start (the enlarged list, so that it needs no re-run)."""
    scene, params = tank
    x0 = initial_state(scene, params).x
    small = allocate(scene, x0, band_capacity=(1,) * len(allocate(scene, x0).band_capacity))
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20, members=2)
    ens = EnsembleObjective(scene, params, _loss, neighbours=small, **kw)
    assert ens.reruns == 0
    val, g = ens.value_and_grad()
    assert ens.reruns == 1 and all(c > 1 for c in ens.first_list().band_capacity)
    ens.values()
    assert ens.reruns == 1  # the enlarged list has room
    roomy = EnsembleObjective(scene, params, _loss, neighbours=ens.first_list(), **kw)
    assert roomy.value_and_grad() == (pytest.approx(val, rel=1e-6), pytest.approx(g, rel=1e-5))
    assert roomy.reruns == 0


def test_an_evaluation_returns_what_it_ran_and_cost(tank):
    """``evaluate`` (the fit's protocol) returns all of one call and keeps nothing for later
    reading: the perturbation estimate from 2M runs about the values (not at them), their
    records, rows and losses, the members' estimates and their spread, and the re-run its
    overflowed list cost; the forward evaluation the M members at the values. The tangent
    estimator's one program, whose list overflows, is re-run whole by the one retry policy
    (its steps counted)."""
    from sphjax.neighbours import list_sizes

    scene, params = tank
    x0 = initial_state(scene, params).x
    bands = len(allocate(scene, x0).band_capacity)
    small = lambda: allocate(scene, x0, band_capacity=(1,) * bands)  # noqa: E731
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20, members=2)
    ens = EnsembleObjective(scene, params, _loss, neighbours=small(), **kw)
    ev = ens.evaluate()
    assert ens.last is None and ev.reruns == 1 and ev.rebuilds >= 0
    assert ev.rerun_steps == 0  # the lists overflowed at the start: no step advanced again
    assert not ev.at_values and ev.rows.shape == (4, 1) and ev.grads.shape == (2, 1)
    assert ev.records["depth"].shape[0] == 4 and ev.losses.shape == (4,)
    assert ev.grad["mu"] == pytest.approx(float(ev.grads.mean()), rel=1e-12)
    assert ev.spread["run_losses"] == ev.losses.tolist() and "grad_mu_se" in ev.spread
    assert ev.lists == list_sizes(ens.first_list())
    fwd = ens.evaluate(gradient=False)
    assert fwd.at_values and fwd.grad is None and fwd.spread == {} and fwd.reruns == 0
    assert fwd.records["depth"].shape[0] == 2 and fwd.value == pytest.approx(fwd.losses.mean())
    tangent = EnsembleObjective(scene, params, _loss, neighbours=small(), estimator="tangent",
                                window=20, **kw)  # fmt: skip
    ev = tangent.evaluate()
    assert ev.reruns == 1 and ev.rerun_steps == 300 and tangent.reruns == 1 and ev.at_values
    assert ev.grads.shape == (2, 1) and np.isfinite(ev.grad["mu"])


def test_an_overflow_mid_run_reruns_only_its_chunk(tank):
    """Ghost bands with exactly the start's populations fit at first and overflow once the
    liquid runs up a wall (in one of the fifteen chunks of 100 steps): that chunk alone is
    re-run with larger lists (100 steps advanced again, not the record), and the estimate is
    that of an objective with room from the start, to the float32 reordering of a list
    rebuilt mid-run. The chunks themselves change nothing: one chunk or fifteen give the
    same estimate."""
    from sphjax.neighbours import _band_counts

    scene, params = tank
    x0 = initial_state(scene, params).x
    tight = allocate(scene, x0, band_capacity=tuple(_band_counts(scene, x0)))
    kw = dict(names=("mu",), n_steps=1500, dt=2e-4, observe=_observe, record_every=20,
              members=2)  # fmt: skip
    ens = EnsembleObjective(scene, params, _loss, neighbours=tight, chunk_steps=100, **kw)
    val, g = ens.value_and_grad()
    assert ens.reruns == 1 and ens.last_rerun_steps == 100
    roomy = dict(neighbours=ens.first_list(), **kw)
    seen = []
    chunked = EnsembleObjective(
        scene, params, _loss, chunk_steps=100, progress=lambda d, t: seen.append((d, t)), **roomy
    ).value_and_grad()
    assert seen == [(k, 1500) for k in range(100, 1501, 100)]  # after each chunk
    whole = EnsembleObjective(scene, params, _loss, chunk_steps=1500, **roomy)
    assert whole.value_and_grad() == (chunked[0], pytest.approx(chunked[1], rel=1e-9))
    assert whole.reruns == 0
    assert chunked == (pytest.approx(val, rel=1e-5), pytest.approx(g, rel=1e-4))


def test_the_runs_list_rebuilds_are_counted(tank):
    """``last_rebuilds`` is the sum of the runs' own rebuild counts, as :func:`simulate`
    counts them for one run (the members here start alike, so they rebuild alike; a thin
    skin makes them rebuild within the test's 300 steps)."""
    scene, params = tank
    scene = dataclasses.replace(scene, skin=0.01)
    kw = dict(n_steps=300, dt=2e-4, observe=_observe, record_every=20)
    ens = EnsembleObjective(scene, params, _loss, names=("mu",), members=2, scale=0.0, **kw)
    assert ens.last_rebuilds is None
    ens.values()
    nb = ens.first_list()
    s = prime(scene, params, initial_state(scene, params), nb)
    kw["dt"] = jnp.asarray(kw["dt"], params.dtype)
    one = int(simulate(scene, params, s, nb, **kw)[3])
    assert one > 0
    assert ens.last_rebuilds == 2 * one


def test_members_that_give_one_loss_are_named(tank):
    """``agreeing()`` names the parameter rows at which the members, from their starts, gave
    one loss: both rows when the starts are one (scale 0: the runs are bit for bit alike),
    none when they differ by 10⁻³ dx (measured: the members' losses at one row 21 % apart)."""
    scene, params = tank
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20, members=2)
    same = EnsembleObjective(scene, params, _loss, scale=0.0, **kw)
    same.value_and_grad()
    rows = np.unique(same.last_rows, axis=0)
    assert rows.shape == (2, 1)
    np.testing.assert_array_equal(same.agreeing(), rows)
    apart = EnsembleObjective(scene, params, _loss, **kw)
    apart.value_and_grad()
    np.testing.assert_array_equal(apart.last_rows, same.last_rows)
    assert apart.agreeing().shape == (0, 1)
    assert len(apart.agreeing(rtol=0.5)) == 2  # a looser bar counts them one run


def test_estimator_options_are_checked(tank):
    scene, params = tank
    kw = dict(names=("mu",), n_steps=40, dt=2e-4, observe=_observe, record_every=20)
    with pytest.raises(ConfigError, match="window=30 steps must be a multiple"):
        EnsembleObjective(scene, params, _loss, window=30, **kw)
    with pytest.raises(ConfigError, match="filter='blur'"):
        EnsembleObjective(scene, params, _loss, filter="blur", **kw)
    with pytest.raises(ConfigError, match="estimator='adjoint'"):
        EnsembleObjective(scene, params, _loss, estimator="adjoint", **kw)
    with pytest.raises(ConfigError, match="sigma=0"):
        EnsembleObjective(scene, params, _loss, sigma=0.0, **kw)


def _spoilt(ens, members):
    """``ens``'s starts with particle 3 of each of ``members`` at a non-finite position: both
    runs of those members are blown up from their start (and their NaN positions go into
    their neighbour lists' builds)."""
    x = np.array(ens.starts.x)
    x[list(members), 3] = np.nan
    ens.starts = dataclasses.replace(ens.starts, x=jnp.asarray(x))


def test_a_pair_that_blows_up_is_left_out_of_the_estimate(tank):
    """Member 1 of four blows up (both its runs): the evaluation holds its runs and goes on,
    and its estimate is that of the three pairs left alone (their runs bit for bit those of
    the evaluation where none blew up, their estimates and standard error over them), and
    says which was left out; a forward evaluation's loss is the mean of the three others."""
    scene, params = tank
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20, members=4)
    ens = EnsembleObjective(scene, params, _loss, **kw)
    clean, clean_fwd = ens.evaluate(), ens.evaluate(gradient=False)
    assert clean.dropped == {} and "dropped" not in clean.notes()
    _spoilt(ens, [1])
    ev = ens.evaluate()
    keep, runs = [0, 2, 3], [0, 2, 3, 4, 6, 7]  # the pairs left, and their runs (up, down)
    assert sorted(ev.dropped) == [1] and ev.dropped[1].startswith("blow-up: non-finite")
    np.testing.assert_array_equal(ev.grads, clean.grads[keep])
    np.testing.assert_array_equal(ev.losses, clean.losses[runs])
    np.testing.assert_array_equal(ev.rows, clean.rows[runs])
    np.testing.assert_array_equal(ev.records["depth"], clean.records["depth"][runs])
    assert ev.grad["mu"] == pytest.approx(float(clean.grads[keep].mean()), rel=1e-12)
    assert ev.value == pytest.approx(float(clean.losses[runs].mean()), rel=1e-6)
    se = standard_error(clean.losses[runs], clean.grads[keep], ("mu",))["mu"]
    assert ev.spread["grad_mu_se"] == pytest.approx(se, rel=1e-12)
    notes = ev.notes()
    assert (notes["dropped"], notes["dropped_members"]) == (1, [1])
    assert notes["blowups"] == [ev.dropped[1]]
    fwd = ens.evaluate(gradient=False)
    assert sorted(fwd.dropped) == [1] and fwd.records["depth"].shape[0] == 3
    np.testing.assert_array_equal(fwd.losses, clean_fwd.losses[keep])
    assert fwd.value == pytest.approx(float(clean_fwd.losses[keep].mean()), rel=1e-6)


def test_with_the_loss_of_the_members_mean_a_blown_member_leaves_all_its_runs(tank):
    """``ensemble_loss="mean"``: a blown member leaves its 2d runs out, and the objective, its
    estimate and the members' jackknife estimates are those of an objective of the members
    left alone, bit for bit."""
    scene, params = tank
    mis = lambda r: (r["depth"] - DEPTH) * 100.0
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20,
              ensemble_loss="mean", misfit=mis, scale=0.2)  # fmt: skip
    four = EnsembleObjective(scene, params, _loss, members=4, **kw)
    three = EnsembleObjective(scene, params, _loss, members=3, **kw)
    three.starts = jax.tree.map(lambda a: a[np.array([0, 2, 3])], four.starts)
    _spoilt(four, [1])
    ev, alone = four.evaluate(), three.evaluate()
    assert sorted(ev.dropped) == [1] and alone.dropped == {}
    assert (ev.value, ev.grad) == (alone.value, alone.grad)
    np.testing.assert_array_equal(ev.grads, alone.grads)
    np.testing.assert_array_equal(ev.losses, alone.losses)


def test_too_many_blown_pairs_still_raise_and_the_share_is_checked(tank):
    """Beyond ``max_blown_share`` of the pairs, or with fewer than 2 left, the evaluation
    raises as a blow-up did before (with 0, the run's own message: at its step); the share
    is refused outside [0, 1) before any compute."""
    scene, params = tank
    kw = dict(names=("mu",), n_steps=300, dt=2e-4, observe=_observe, record_every=20, members=4)
    for bad in (1.0, -0.1, True, "half", math.nan):
        with pytest.raises(ConfigError, match=rf"max_blown_share={bad!r} must be in \[0, 1\)"):
            EnsembleObjective(scene, params, _loss, max_blown_share=bad, **kw)
    ens = EnsembleObjective(scene, params, _loss, max_blown_share=0.25, **kw)
    _spoilt(ens, [1, 2])
    says = r"2 of the 4 pairs blew up \(members \[1, 2\]\), more than max_blown_share=0.25"
    with pytest.raises(SimulationError, match=says):
        ens.evaluate()
    ens.max_blown_share = 0.0  # any blow-up ends the call, as the run reports it
    with pytest.raises(SimulationError, match=r"blow-up: non-finite .*: member 1, particle 3"):
        ens.evaluate()
    assert dropped_members({5: "why"}, 4, 0.5, "pairs") == {1: "why"}  # run 5: member 1
    assert dropped_members({}, 1, 0.5, "pairs") == {}
    with pytest.raises(SimulationError, match=r"fewer than 2 left \(raise .*\): why"):
        dropped_members({0: "why"}, 2, 0.5, "pairs")


def test_the_perturbation_estimate_follows_central_differences_of_the_ensemble_loss(tank):
    """Over 2 periods of the short tank (≈ 9000 steps, past the point where one member's
    exact tangent has grown by orders of magnitude): the perturbation estimate of
    d⟨L⟩/dlog μ (6 pairs, σ = 0.1) has the sign of paired central differences of ⟨L⟩ on
    starts of their own (12 pairs, log step 0.2) and lies within 3 combined standard errors
    of it. (With 8 pairs the reference resolved its slope by 2.97 standard errors only, on
    the compiled neighbour list's trajectories: the draws are chaos's.)"""
    scene, params = tank
    period = 2 * math.pi / float(params.omega)
    kw = dict(names=("mu",), t_end=2 * period, observe=_observe, record_every=40)
    mu = float(params.mu)
    ref = EnsembleObjective(scene, params, _loss, members=12, seed=1000, **kw)
    h = 0.2
    d = (ref.values([mu * math.exp(h)]) - ref.values([mu * math.exp(-h)])) / (2 * h)
    fd, fd_se = float(d.mean()), float(d.std(ddof=1) / math.sqrt(len(d)))
    assert abs(fd) > 3 * fd_se  # the reference resolves the slope
    ens = EnsembleObjective(scene, params, _loss, members=6, sigma=0.1, seed=0,
                            neighbours=ref.first_list(), **kw)  # fmt: skip
    _, g = ens.value_and_grad([mu])
    est, est_se = g["mu"] * mu, ens.standard_error()["mu"] * mu
    assert np.sign(est) == np.sign(fd)
    assert abs(est - fd) < 3 * math.hypot(est_se, fd_se)
    assert ens.runs == 12 and ens.last_grads.shape == (6, 1)


def test_the_loss_of_the_members_mean_and_its_central_differences(tank):
    """``ensemble_loss="mean"``: the objective is the mean square of the members' mean
    misfit, which is ⟨L⟩ less the members' spread about their mean (checked on the records
    themselves); its gradient estimate is the central difference of that objective over
    θ·e^(±σ), all members there from their own starts (checked against the objective
    evaluated at both ends: the same runs, so equal to rounding over 600 steps)."""
    scene, params = tank
    mis = lambda r: (r["depth"] - DEPTH) * 100.0  # _loss is the mean square of this
    kw = dict(names=("mu",), n_steps=600, dt=2e-4, observe=_observe, record_every=20)
    kw.update(members=3, scale=0.2)  # starts 0.2 dx apart: members that differ in 600 steps
    pooled = EnsembleObjective(scene, params, _loss, ensemble_loss="mean", misfit=mis, **kw)
    mu, sigma = float(params.mu), pooled.sigma
    own = pooled.values([mu])  # the members' own losses; the objective in last_value
    m = np.asarray(pooled.last_records["depth"]) * 100.0 - DEPTH * 100.0
    np.testing.assert_allclose(own, np.mean(m**2, axis=(1, 2)), rtol=1e-5)
    spread = float(np.mean(np.var(m, axis=0)))
    assert spread > 1e-3 * float(np.mean(own))  # the members differ (rounding: 1e-6)
    assert pooled.last_value == pytest.approx(float(np.mean(own)) - spread, rel=1e-4)
    assert pooled.last_value == pytest.approx(float(np.mean(np.mean(m, 0) ** 2)), rel=1e-5)
    up, down = pooled.value([mu * math.exp(sigma)]), pooled.value([mu * math.exp(-sigma)])
    val, g = pooled.value_and_grad([mu])
    fd = (up - down) / (2 * sigma * mu)
    assert g["mu"] == pytest.approx(fd, rel=1e-3, abs=1e-3 * abs(up) / (sigma * mu))
    assert val == pytest.approx((up + down) / 2, rel=1e-4)
    assert pooled.runs == 6 and pooled.last_grads.shape == (3, 1)
    assert math.isfinite(pooled.standard_error()["mu"])
    with pytest.raises(ConfigError, match="needs misfit="):
        EnsembleObjective(scene, params, _loss, ensemble_loss="mean", **kw)
    with pytest.raises(ConfigError, match="ensemble_loss='pool'"):
        EnsembleObjective(scene, params, _loss, ensemble_loss="pool", misfit=mis, **kw)


SHARDED = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, jax.numpy as jnp, numpy as np
    from sphjax import scenes
    from sphjax.ensemble import EnsembleObjective, ensemble_mesh
    from sphjax.probes import depth_at
    assert len(jax.devices()) == 2, jax.devices()
    scene, params = scenes.sloshing_tank(length=0.3, depth=0.06, rows=3, omega_ratio=1.0)
    obs = lambda sc, p, s: {"depth": depth_at(sc, s.x, jnp.asarray([0.02, 0.15], s.x.dtype))}
    loss = lambda r: jnp.mean((r["depth"] - 0.06) ** 2) * 1e4
    kw = dict(names=("mu",), n_steps=600, dt=2e-4, observe=obs, record_every=20, members=2)
    mesh = ensemble_mesh(4)
    assert mesh.size == 2 and ensemble_mesh(3) is None and ensemble_mesh(4, None) is None
    out = {}
    for name, m in (("one", None), ("two", mesh)):
        ens = EnsembleObjective(scene, params, loss, mesh=m, **kw)
        val, g = ens.value_and_grad()
        out[name] = np.r_[ens.last_losses, ens.last_grads[:, 0], ens.values()]
    np.savez(sys.argv[1], mu=float(params.mu), **out)
    """
)


def test_the_ensemble_shared_over_two_devices_equals_one_device(tmp_path):
    """The runs of an estimate (2 pairs: 4 runs) over two CPU devices, each advancing its
    own with its own rebuild decisions: the losses, the members' gradients and the forward
    values equal the one-device ones to float32 rounding (600 steps, before the chaos)."""
    out = tmp_path / "ens.npz"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED, str(out)], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(out)
    one, two = got["one"], got["two"]
    losses = np.r_[0:4, 6:8]
    np.testing.assert_allclose(two[losses], one[losses], rtol=1e-4)
    # a member's gradient is (L+ - L-)/(2σ μ): the losses' rounding over 2σ μ
    grads = slice(4, 6)
    np.testing.assert_allclose(
        two[grads], one[grads], atol=1e-4 * one[losses].max() / (0.2 * got["mu"])
    )
