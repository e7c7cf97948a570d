"""JAX transforms agree with plain evaluation: jit, vmap (and the batched driver), dtypes,
trace counts and reverse-mode gradients.

Mostly on a tiny swaying tank (80 particles, 0.1 m × 0.02 m of glycerine, no-slip walls,
Cleary viscosity), where a step costs well under a millisecond and compiles in a few seconds;
the dtype and gradient tests use a periodic channel of 40 particles, cheaper still to compile.
Compilation dominates the cost of this file, so tests share compiled functions where they can.
"""

from __future__ import annotations

import importlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax
from sphjax import initial_state, scenes
from sphjax.driver import simulate, stack_params
from sphjax.forces import rates
from sphjax.integrate import prime
from sphjax.neighbours import allocate

# The driver's module holds its compiled scan, whose cache the trace-count test inspects.
run_module = importlib.import_module("sphjax.driver")

EPS32 = float(np.finfo(np.float32).eps)
N_STEPS = 200  # ~0.034 s of simulated time: each member's sway has moved the liquid


def _tiny():
    """Sloshing tank 0.1 m long, 0.02 m deep (4 rows, dx = 5 mm), swayed with A = 3 mm."""
    return scenes.sloshing_tank(length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.003)


def _members(params):
    """Three parameter sets that differ in the traced sway frequency ω [rad/s]."""
    return [params.replace(omega=w) for w in (10.0, 15.0, 20.0)]


def _common_dt(scene, members):
    """One fixed step for every member: 0.9 of the smallest stable step."""
    return 0.9 * min(float(sphjax.stable_dt(scene, p)) for p in members)


def _assert_max_rel(a, b, scale, tol, what):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    err = float(np.max(np.abs(a - b))) / scale
    assert err <= tol, f"{what}: max |difference| / scale = {err:.3g} > {tol:.3g}"


def _assert_states_close(s_ref, s, scene, t_end, what, accel=9.81):
    """Final states agree to float32 rounding accumulated over a run of t_end seconds.

    - positions: x ~ L has a float32 spacing of ~6e-8 L; the run adds up ~N_STEPS roundings,
      so 1e-5 L (1e-6 m in the tank, yet 1/20 of the smallest member's displacement there);
    - velocities: each step cancels forces of size ``accel`` against each other (pressure
      gradient against gravity, ~g, in the tank), so rounding leaves ~accel·ε32 per unit
      time: ~accel t ε32 accumulated (2e-8 m/s in the tank); we allow 16 accel t ε32;
    - δ: 1e-5 of its largest value (the hydrostatic δ ≈ 2e-3; float32 resolves it to 1e-10).
    """
    _assert_max_rel(s_ref.x, s.x, scene.length, 1e-5, f"{what} x")
    _assert_max_rel(s_ref.v, s.v, accel * t_end, 16 * EPS32, f"{what} v")
    d = np.asarray(s_ref.delta)
    _assert_max_rel(d, s.delta, float(np.max(np.abs(d))), 1e-5, f"{what} delta")


def _moving_state(scene, params, seed=0):
    """A state off the lattice and in motion, so that every term of the rates is non-zero."""
    rng = np.random.default_rng(seed)
    s = initial_state(scene, params)
    x = s.x + jnp.asarray(rng.uniform(-0.2, 0.2, s.x.shape) * scene.dx, s.x.dtype)
    v = jnp.asarray(rng.normal(0.0, 0.01, s.v.shape), s.v.dtype)
    delta = s.delta + jnp.asarray(rng.normal(0.0, 1e-4, s.delta.shape), s.delta.dtype)
    return eqx.tree_at(lambda st: (st.x, st.v, st.delta), s, (x, v, delta))


# ---- (a) jit equals no-jit ---------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_moving():
    """(scene, params, state, nb) of the tiny tank, off the lattice and in motion."""
    scene, params = _tiny()
    s = _moving_state(scene, params)
    return scene, params, s, allocate(scene, s.x)


def test_rates_jit_equals_eager(tiny_moving):
    """rates under jax.jit equals op-by-op evaluation. XLA may fuse and reorder the sums, so
    the two agree to rounding: a few ε32 of the largest acceleration term (~g and pressure
    gradients alike) per particle sum of ~40 pairs; 1e-5 of max |dv/dt| bounds that."""
    scene, params, s, nb = tiny_moving
    t = jnp.asarray(0.05, params.dtype)  # sway force non-zero at this time
    eager = rates(scene, params, s.x, s.v, s.delta, t, nb)
    jitted = jax.jit(rates, static_argnums=0)(scene, params, s.x, s.v, s.delta, t, nb)
    a_ref = np.asarray(eager[0])
    _assert_max_rel(eager[0], jitted[0], float(np.max(np.abs(a_ref))), 1e-5, "dv/dt")
    d_ref = np.asarray(eager[1])
    _assert_max_rel(eager[1], jitted[1], float(np.max(np.abs(d_ref))), 1e-5, "dδ/dt")
    assert bool(eager[2]) is False and bool(jitted[2]) is False
    # The state is non-trivial: the viscous and pressure terms moved the rates off gravity.
    assert np.max(np.abs(a_ref - np.array([0.0, -9.81]))) > 1.0


def _swayed_channel():
    """The periodic channel of :func:`_channel`, swayed (A = 2 µm, ω = 30 rad/s: a body
    force ~1e-3 m/s², ten times the Poiseuille drive), so that ω, A and μ all enter. Cheap to
    compile: two ghost families and no cell list (its period is under three cutoffs)."""
    scene, params = scenes.poiseuille(rows=4, columns=10)
    return scene.replace(sway=True), params.replace(amplitude=2e-6, omega=30.0)


@jax.jit
@eqx.debug.assert_max_traces(max_traces=1)
def _sim10(params, state, nb, dt):
    """simulate of the swayed channel for 10 steps, jitted, raising if traced twice. Shared by
    the (a) and (d) tests, which call it with the same shapes and only new values."""
    return simulate(_swayed_channel()[0], params, state, nb, n_steps=10, dt=dt)


@pytest.fixture(scope="module")
def channel_moving():
    """(scene, params, primed state, nb, dt) of the swayed channel, off the lattice and
    moving at ~1e-3 of its sound speed (c_s = 0.125 m/s)."""
    scene, params = _swayed_channel()
    rng = np.random.default_rng(2)
    s = initial_state(scene, params)
    x = s.x + jnp.asarray(rng.uniform(-0.2, 0.2, s.x.shape) * scene.dx, s.x.dtype)
    v = jnp.asarray(rng.normal(0.0, 1e-4, s.v.shape), s.v.dtype)
    s = eqx.tree_at(lambda st: (st.x, st.v), s, (x, v))
    nb = allocate(scene, s.x)
    s = jax.jit(prime, static_argnums=0)(scene, params, s, nb)
    dt = jnp.asarray(_common_dt(scene, [params]), params.dtype)
    return scene, params, s, nb, dt


def test_simulate_jit_equals_eager(channel_moving):
    """A few steps of simulate, with and without jax.jit (without it, lax.scan still
    compiles its body, but the surrounding code and the fusion across it differ). The
    velocity tolerance scales with the largest acceleration of the primed state."""
    scene, params, s, nb, dt = channel_moving
    out_eager = simulate(scene, params, s, nb, n_steps=10, dt=dt)
    out_jit = _sim10(params, s, nb, dt)
    accel = float(jnp.max(jnp.abs(s.dvdt)))
    assert accel > 0
    t_end = 10 * float(dt)
    _assert_states_close(out_eager[0], out_jit[0], scene, t_end, "jit vs eager", accel=accel)
    assert int(out_eager[0].step) == int(out_jit[0].step) == 10
    assert int(out_eager[3]) == int(out_jit[3])  # same rebuild count
    # The particles moved: the comparison is not of two copies of the initial state.
    assert float(jnp.max(jnp.abs(out_jit[0].x - s.x))) > 0


# ---- (b) a vmapped batch equals separate runs --------------------------------------------


@pytest.fixture(scope="module")
def single_runs():
    """Three separate driver runs, one per member, with the same fixed dt and step count."""
    scene, params = _tiny()
    members = _members(params)
    dt = _common_dt(scene, members)
    # One list for the three runs: a fresh allocate per run would recompile the driver's scan
    # each time (see test_driver_does_not_recompile_for_new_params).
    nb = allocate(scene, initial_state(scene, params).x)
    results = [sphjax.run(scene, p, n_steps=N_STEPS, dt=dt, neighbours=nb) for p in members]
    # The members must differ by far more than the tolerance, or agreement proves nothing.
    v0, v2 = np.asarray(results[0].state.v), np.asarray(results[2].state.v)
    assert np.max(np.abs(v2 - v0)) > 1e3 * 16 * EPS32 * 9.81 * N_STEPS * dt
    return scene, members, dt, results, nb


def test_batched_run_equals_single_runs(single_runs):
    scene, members, dt, singles, _ = single_runs
    batch = sphjax.run(scene, stack_params(members), n_steps=N_STEPS, dt=dt)
    assert batch.state.x.shape == (3, scene.n_particles, 2)
    for i, single in enumerate(singles):
        member = jax.tree.map(lambda a, i=i: a[i], batch.state)
        _assert_states_close(single.state, member, scene, N_STEPS * dt, f"batched run [{i}]")
        np.testing.assert_allclose(batch.records["t"][i], single.records["t"], rtol=1e-6)


@pytest.mark.slow  # one more compilation; the batched driver above covers vmap of the physics
def test_vmap_simulate_equals_single_runs(single_runs):
    scene, members, dt, singles, _ = single_runs
    params = stack_params(members)
    state = jax.vmap(lambda p: initial_state(scene, p))(params)
    nb = allocate(scene, state.x[0])
    nb = jax.tree.map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), nb)
    dt_arr = jnp.asarray(dt, params.dtype)

    @jax.jit
    def batched(p, s, n):
        def one(p, s, n):
            s = prime(scene, p, s, n)
            return simulate(scene, p, s, n, n_steps=N_STEPS, dt=dt_arr)

        return jax.vmap(one)(p, s, n)

    final, nb_out, _, _ = batched(params, state, nb)
    assert not bool(jnp.any(nb_out.overflowed))
    for i, single in enumerate(singles):
        member = jax.tree.map(lambda a, i=i: a[i], final)
        _assert_states_close(single.state, member, scene, N_STEPS * dt, f"vmap(simulate) [{i}]")


# ---- (c) dtypes follow the parameters ----------------------------------------------------


def _observe(scene, params, state):
    return {"vmax": jnp.max(jnp.abs(state.v)), "mean_delta": jnp.mean(state.delta)}


def _channel(dtype):
    """The cheapest scene to compile: a periodic channel with two walls, 4 × 10 particles."""
    return scenes.poiseuille(rows=4, columns=10, dtype=dtype)


def _channel_x64(dtype):
    """Like :func:`_channel` but 3 × 11 particles: a scene used only with x64 on (a cache
    keyed by the scene alone once kept float widths across x64 modes:
    test_neighbours.py::test_periodic_list_survives_an_x64_context marks that bug)."""
    return scenes.poiseuille(rows=3, columns=11, dtype=dtype)


def _traced_dtypes(scene, params):
    """Dtypes of the final state and the records of simulate, by tracing only (no compile):
    the scan carry must keep its type, so a silent promotion shows up here too."""
    state = initial_state(scene, params)
    nb = allocate(scene, state.x)
    dt = jnp.asarray(1e-5, params.dtype)

    def go(p, s, n):
        s = prime(scene, p, s, n)
        return simulate(scene, p, s, n, n_steps=2, dt=dt, observe=_observe)

    final, _, records, _ = jax.eval_shape(go, params, state, nb)
    floats = [final.x, final.v, final.delta, final.t, final.dvdt, final.ddelta]
    floats += list(records.values())
    return {a.dtype for a in floats}, final.step.dtype


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_follows_params_under_x64(dtype):
    """With x64 on, Params.make(dtype=...) (through the scene factory) decides the dtype of
    every float in the state and the records: float32 stays float32, float64 is float64."""
    with jax.enable_x64(True):
        scene, params = _channel_x64(dtype)
        assert params.dtype == dtype
        floats, step = _traced_dtypes(scene, params)
    assert floats == {jnp.dtype(dtype)}
    assert step == jnp.int32


@pytest.mark.slow  # two float64 compilations; the traced dtypes above are the default check
def test_run_float64_end_to_end():
    """The driver itself, with x64 on and float64 parameters: numpy records and the final
    state are float64 (not only traced so: the compiled run and the host copies too)."""
    with jax.enable_x64(True):
        scene, params = _channel_x64(jnp.float64)
        res = sphjax.run(scene, params, n_steps=4, observe=_observe, record_every=2)
    for a in (res.state.x, res.state.v, res.state.delta, res.state.t):
        assert a.dtype == np.float64
    for k, r in res.records.items():
        assert np.asarray(r).dtype == np.float64, k
        assert np.asarray(r).shape == (2,), k


def test_default_dtype_is_float32_without_x64():
    assert not jax.config.jax_enable_x64  # the suite never turns x64 on globally
    scene, params = _channel(None)
    assert params.dtype == jnp.float32
    floats, _ = _traced_dtypes(scene, params)
    assert floats == {jnp.dtype(jnp.float32)}


# ---- (d) new parameter values never recompile --------------------------------------------


def test_new_params_trace_once(channel_moving):
    """Three parameter sets differing in ω, μ, α (and A): the jitted simulate is traced once
    (eqx.debug.assert_max_traces raises on a second trace) and the new values are used."""
    scene, params, state, nb, dt = channel_moving
    others = [
        params.replace(omega=10.0, mu=5e-4),
        params.replace(omega=50.0, mu=3e-3, alpha=0.3, amplitude=1e-6),
    ]
    outs = [np.asarray(_sim10(p, state, nb, dt)[0].v) for p in (params, *others)]
    assert eqx.debug.get_num_traces(_sim10) == 1
    # The new values were used, not frozen in at the first trace.
    assert np.max(np.abs(outs[0] - outs[1])) > 0 and np.max(np.abs(outs[1] - outs[2])) > 0


def test_driver_reuses_its_compiled_scan_with_a_reused_list(single_runs):
    """sphjax.run with new parameter values and the same list reuses its compiled scan."""
    scene, members, dt, _, nb = single_runs
    cache = run_module._simulate_jit
    size = cache._cache_size()
    for p in (members[1].replace(mu=0.3), members[2].replace(rho0=1100.0)):
        sphjax.run(scene, p, n_steps=N_STEPS, dt=dt, neighbours=nb)
    assert cache._cache_size() == size


@pytest.mark.slow  # two compilations; the cheap root-cause check is in test_neighbours.py
def test_driver_does_not_recompile_for_new_params():
    """sphjax.run called twice with different parameter values (and no list passed in) must
    reuse its compiled scan (a periodic channel of 14 columns)."""
    scene, params = scenes.poiseuille(rows=4, columns=14)
    cache = run_module._simulate_jit
    sphjax.run(scene, params, n_steps=2)
    size = cache._cache_size()
    sphjax.run(scene, params.replace(mu=2e-3, rho0=900.0), n_steps=2)
    assert cache._cache_size() == size


# ---- (e) reverse-mode gradients exist and are finite ---------------------------------------


def test_grad_wrt_viscosity_is_finite():
    """d(kinetic energy after 10 steps)/dμ through prime, the scan, the neighbour-rebuild cond
    and the ghost bands, for the start-up of Poiseuille flow (Cleary viscosity, no-slip
    walls; the channel is the cheapest scene to compile in reverse mode): negative (more
    viscosity, less flow), since the no-slip walls shear the liquid from the first step, and
    equal to the central difference of the energy over μ(1 ± 1 %), evaluated by the same
    compiled program (measured: agreement to 1e-4 for steps of 0.3-10 %)."""
    scene, params = _channel(None)
    state = initial_state(scene, params)
    nb = allocate(scene, state.x)
    dt = jnp.asarray(_common_dt(scene, [params]), params.dtype)

    def energy(mu):
        p = eqx.tree_at(lambda q: q.mu, params, mu)
        s = prime(scene, p, state, nb)
        final = simulate(scene, p, s, nb, n_steps=10, dt=dt)[0]
        return 0.5 * jnp.sum(final.v**2)

    value_and_grad = jax.jit(jax.value_and_grad(energy))
    e, g = value_and_grad(params.mu)
    assert np.isfinite(float(e)) and float(e) > 0
    assert float(g) < 0.0
    r, mu = 0.01, float(params.mu)
    above, below = (float(value_and_grad(params.mu * (1 + s))[0]) for s in (r, -r))
    fd = (above - below) / (2 * r * mu)
    assert float(g) == pytest.approx(fd, rel=2e-3), (float(g), fd)
