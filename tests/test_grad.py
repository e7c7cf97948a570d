"""Gradients through whole runs (sphjax.grad): against central differences in float64,
forward against reverse mode, checkpointed against plain, vmap(grad) against grad(vmap),
and finite at the extremes.

Finite-difference checks run on a laminar glycerine tank (0.18 m × 0.03 m, 5 rows,
150 particles, no-slip walls) for 1000 steps (0.17 s, including ~40 neighbour rebuilds) in
float64, with a loss that is smooth in the particle positions: the mean square of the
liquid's first moment about mid-tank, ∝ the amplitude of the first sloshing mode.

Why the kernel matters. The paper's Gaussian is truncated at 3h with W shifted to vanish
there, but its gradient F does not: F jumps by 2 e⁻⁹ (1.2e-4 of its peak) as a pair crosses
r = 3h. A trajectory then depends on the parameters also through the crossing times, a term
the pointwise derivative (AD) cannot see. Measured (benchmarks/fd_check.py, 1000 steps): the
AD derivative differs from the 4-point central difference by 3e-4-8e-4 (μ, ω) for every FD
step from 1e-2 to 1e-3 (a bias, not FD noise). Wendland C2 has a continuous F (zero at its
support): there AD and FD agree to 4e-12 (μ) and 6e-11 (ω). The ≤ 1e-4 FD checks therefore
use Wendland C2; the Gaussian is checked against its measured bias (slow).
The probe weight of :func:`sphjax.probes.depth_at` is truncated at 3ℓ without a shift (a jump
of e⁻⁹ of its peak), which biases FD of probe losses in the same way (ω: 1e-3 with Wendland).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import scenes
from sphjax.config import ConfigError, Viscosity
from sphjax.grad import (
    Objective,
    central_difference,
    nested_scan,
    period_soft_maxima,
    remat_levels,
    soft_max,
)
from sphjax.kernels import Kernel
from sphjax.neighbours import allocate
from sphjax.probes import depth_at
from sphjax.retry import MAX_ENLARGEMENTS, ListOverflow, SimulationError, retry_overflow
from sphjax.state import initial_state
from sphjax.tank import period_maxima

DEPTH = 0.03
MID = 0.09


def moment(scene, params, state):
    """First moment of the liquid about mid-tank [mm²], per particle."""
    x = state.x
    return {"m": jnp.mean((x[:, 0] - MID) * x[:, 1]) * 1e6}


def moment_loss(records):
    return jnp.mean(records["m"] ** 2)


def _glycerine(kernel, alpha=None, dtype=jnp.float64):
    scene, params = scenes.sloshing_tank(
        length=0.18, depth=DEPTH, height=0.1, rows=5, kernel=kernel, dtype=dtype
    )
    if alpha is not None:
        scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
        params = params.replace(alpha=alpha)
    return scene, params


def _moment_objective(kernel):
    """The first-moment loss over 1000 steps of the laminar glycerine tank, in μ and ω."""
    scene, params = _glycerine(kernel)
    return Objective(
        scene,
        params,
        moment_loss,
        names=("mu", "omega"),
        n_steps=1000,
        observe=moment,
        record_every=10,
    )


def _fd_errors(ob, grads, rel_step=1e-3):
    errs = {}
    for n, g in grads.items():
        x0 = float(getattr(ob.params, n))
        fd = central_difference(lambda x, n=n: ob.value({n: x}), x0, rel_step)
        errs[n] = abs(g - fd) / abs(fd)
    return errs


# ---- finite differences (float64, 1000 steps) ----------------------------------------------


@pytest.mark.parametrize("which", ["mu,omega", "alpha"])
def test_forward_gradient_matches_central_differences(which):
    """Forward-mode (jvp) gradients against the 4-point central difference (step 1e-3 of the
    value; truncation O(h⁴) ~ 1e-12, rounding ~ ε64 |f| / (h |f'|) ~ 1e-12), Wendland C2,
    float64, 1000 steps: relative error ≤ 1e-5 (measured 6e-11 for μ and ω, 1.6e-6 for α:
    Monaghan's term acts only between approaching particles, v·r < 0, a kink in the
    velocity dependence that the O(h⁴) error estimate of the stencil does not cover).
    Reverse mode equals forward mode to rounding (test_reverse_equals_forward...)."""
    names = tuple(which.split(","))
    with jax.enable_x64(True):
        scene, params = _glycerine(Kernel.WENDLAND_C2, alpha=0.5 if which == "alpha" else None)
        ob = Objective(
            scene, params, moment_loss, names=names, n_steps=1000, observe=moment, record_every=10
        )
        assert ob.n_steps == 1000
        val, g = ob.forward_grad()
        errs = _fd_errors(ob, g)
    assert val > 1.0 and all(abs(v) > 1.0 for v in g.values()), (val, g)
    assert all(e <= 1e-5 for e in errs.values()), errs


@pytest.mark.slow
def test_gaussian_gradient_bias_against_central_differences():
    """The paper's Gaussian: reverse-mode gradients against 4-point FD at steps 1e-2 and 3e-3
    of the value, 1000 steps, float64. The force jump at 3h leaves a bias (module docstring),
    measured 5e-4 (μ) and 8e-4 (ω) at both steps; bounded here by 2e-3, and the two steps
    agree with each other to 1e-4 (so the difference is a bias of AD, not FD noise)."""
    with jax.enable_x64(True):
        ob = _moment_objective(Kernel.GAUSSIAN)
        _, g = ob.value_and_grad()
        e1 = _fd_errors(ob, g, 1e-2)
        e2 = _fd_errors(ob, g, 3e-3)
    assert all(e <= 2e-3 for e in (*e1.values(), *e2.values())), (e1, e2)
    assert all(abs(e1[n] - e2[n]) <= 1e-4 for n in g), (e1, e2)


def test_reverse_gradient_matches_central_differences_1000_steps():
    """Reverse mode (checkpointed by the default policy, which keeps every step's carry at
    this size) against FD over 1000 steps in float64 with Wendland C2: ≤ 1e-6 for μ and ω."""
    with jax.enable_x64(True):
        ob = _moment_objective(Kernel.WENDLAND_C2)
        _, g = ob.value_and_grad()
        errs = _fd_errors(ob, g)
    assert all(e <= 1e-6 for e in errs.values()), errs


# ---- transforms agree (short runs) ---------------------------------------------------------

PROBES = (0.0, 0.09)


def probe_observe(scene, params, state):
    return {"depth": depth_at(scene, state.x, jnp.asarray(PROBES, state.x.dtype))}


def probe_loss(records):
    """A probe loss: mean square wall elevation plus a soft per-window max (mm²)."""
    eta = (records["depth"] - DEPTH) * 1e3
    t = np.arange(1, eta.shape[0] + 1)  # record index as time: windows of 5 records
    soft = period_soft_maxima(t, eta, 5.0, temperature=0.1)
    return jnp.mean(eta[:, 0] ** 2) + jnp.mean(soft**2)


@pytest.fixture(scope="module")
def short_objective():
    """The glycerine tank (Gaussian, float64) for 200 steps, recorded every 5 steps."""
    with jax.enable_x64(True):
        scene, params = _glycerine(Kernel.GAUSSIAN)
        yield scene, params


def _objective(scene, params, remat, names=("mu", "omega", "amplitude", "c_s")):
    return Objective(
        scene,
        params,
        probe_loss,
        names=names,
        n_steps=200,
        observe=probe_observe,
        record_every=5,
        remat=remat,
    )


def test_reverse_equals_forward_and_checkpointing_changes_nothing(short_objective):
    """vjp (nested checkpoints), vjp (no checkpoints) and jvp give the same gradient of a
    probe loss w.r.t. μ, ω, A and c_s, to float64 rounding (1e-9 relative: the three
    evaluate the same sums in different orders)."""
    scene, params = short_objective
    with jax.enable_x64(True):
        v_nested, g_nested = _objective(scene, params, "nested").value_and_grad()
        v_none, g_none = _objective(scene, params, "none").value_and_grad()
        v_fwd, g_fwd = _objective(scene, params, "nested").forward_grad()
    assert v_nested == pytest.approx(v_none, rel=1e-12) == pytest.approx(v_fwd, rel=1e-12)
    for n in g_nested:
        assert abs(g_nested[n]) > 0, (n, g_nested)
        assert g_none[n] == pytest.approx(g_nested[n], rel=1e-9), n
        assert g_fwd[n] == pytest.approx(g_nested[n], rel=1e-9), n


def test_vmap_of_grad_equals_grad_of_vmap(short_objective):
    """jax.vmap(jax.grad(f)) over three ω equals jax.grad of the summed vmapped loss (each
    member's loss depends only on its own ω), to float64 rounding."""
    scene, params = short_objective
    with jax.enable_x64(True):
        ob = _objective(scene, params, "nested", names=("omega",))
        f = lambda v: ob.fn(v)[0]  # noqa: E731
        batch = jnp.asarray([[9.0], [10.9], [12.0]])
        g1 = jax.jit(jax.vmap(jax.grad(f)))(batch)
        g2 = jax.jit(jax.grad(lambda b: jnp.sum(jax.vmap(f)(b))))(batch)
    g1, g2 = np.asarray(g1), np.asarray(g2)
    assert np.all(np.isfinite(g1)) and np.ptp(g1) > 1e-3 * np.max(np.abs(g1))
    np.testing.assert_allclose(g1, g2, rtol=1e-9)


def test_extremes_give_finite_gradients():
    """Particles touching (two particles at the same point, r = 0) and a probe at the wall
    x = 0, float32: the loss and its gradient w.r.t. α, c_s and A stay finite."""
    import equinox as eqx

    from sphjax.driver import simulate
    from sphjax.integrate import prime
    from sphjax.neighbours import allocate
    from sphjax.state import initial_state

    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.004
    )
    scene = scene.replace(viscosity=Viscosity.ARTIFICIAL)
    params = params.replace(alpha=0.1)
    s0 = initial_state(scene, params)
    x = s0.x.at[1].set(s0.x[0])  # particle 1 on top of particle 0
    s0 = eqx.tree_at(lambda s: s.x, s0, x)
    nb = allocate(scene, s0.x)
    px = jnp.asarray([0.0, 0.1])  # both walls

    def loss(v):
        p = params.replace(alpha=v[0], c_s=v[1], amplitude=v[2])
        s = prime(scene, p, s0, nb)
        _, _, rec, _ = simulate(
            scene,
            p,
            s,
            nb,
            n_steps=20,
            dt=jnp.float32(1e-4),
            observe=lambda sc, p, st: {"d": depth_at(sc, st.x, px)},
            record_every=5,
        )
        return jnp.sum((rec["d"] - 0.02) ** 2) + jnp.sum(s.dvdt**2) * 1e-6

    v0 = jnp.asarray([0.1, float(params.c_s), 0.004])
    val, g = jax.jit(jax.value_and_grad(loss))(v0)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g))), (val, g)
    assert float(jnp.max(jnp.abs(g))) > 0


# ---- pieces -----------------------------------------------------------------------------------


def test_nested_scan_equals_scan_and_its_gradient():
    """nested_scan gives lax.scan's carry and stacked outputs for any length (divisible or
    with a tail), level and unit (steps per iteration, which sets the block count), and the
    same gradient."""

    def f(c, _):
        c = jnp.sin(c) * 1.1 + 0.1
        return c, c**2

    for length in (1, 7, 12, 97, 100):
        ref_c, ref_y = jax.lax.scan(f, 0.3, None, length=length)
        for levels, unit in ((2, 1), (3, 1), (2, 30), (3, 30)):
            c, y = nested_scan(f, 0.3, length, levels, unit)
            np.testing.assert_allclose(c, ref_c, rtol=1e-6)
            np.testing.assert_allclose(y, ref_y, rtol=1e-6)
            g = jax.grad(
                lambda c0, L=levels, n=length, u=unit: jnp.sum(nested_scan(f, c0, n, L, u)[1])
            )
            g_ref = jax.grad(lambda c0, n=length: jnp.sum(jax.lax.scan(f, c0, None, n)[1]))
            np.testing.assert_allclose(g(0.3), g_ref(0.3), rtol=1e-5)


def test_remat_policy_is_validated():
    assert [remat_levels(r) for r in ("none", "steps", "nested", 3)] == [0, 1, 2, 3]
    # "auto": every step's carry while they fit in AUTO_STEPS_BYTES, else nested
    from sphjax.grad import AUTO_STEPS_BYTES

    assert remat_levels("auto", 1000, AUTO_STEPS_BYTES // 1000) == 1
    assert remat_levels("auto", 1000, AUTO_STEPS_BYTES // 1000 + 1) == 2
    for bad in ("sqrt", 1, True, 0.5):
        with pytest.raises(ConfigError, match="remat"):
            remat_levels(bad)


def test_soft_max_bounds_the_max_and_tends_to_it():
    """T log Σ exp(x/T) lies in [max, max + T log n]; the soft per-period maxima tend to
    sphjax.tank.period_maxima as T → 0."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=50)
    for T in (1.0, 0.1, 0.01):
        s = float(soft_max(jnp.asarray(x), T))
        assert x.max() - 1e-6 <= s <= x.max() + T * np.log(50) + 1e-6  # float32
    t = np.linspace(0.01, 3.0, 300)
    eta = np.sin(2 * np.pi * t / 0.7) * (1 + t)
    hard, _, _ = period_maxima(t, eta, 0.7)
    soft = np.asarray(period_soft_maxima(t, jnp.asarray(eta), 0.7, 1e-4))
    np.testing.assert_allclose(soft, hard, atol=1e-3)


def test_objective_refuses_bad_names():
    scene, params = scenes.sloshing_tank(length=0.1, depth=0.02, height=0.05, rows=4)
    for names, msg in (
        ((), "at least one"),
        (("nu",), "not a field"),
        (("gravity",), "not a scalar"),
        (("mu", "mu"), "twice"),
    ):
        with pytest.raises(ConfigError, match=msg):
            Objective(scene, params, moment_loss, names=names, n_steps=10)


def test_checkpoint_policies_give_the_same_gradient():
    """Every checkpoint policy of reverse mode computes the gradient of no checkpoints
    (float64, 100 steps of the small tank, 1e-9 relative): "steps", and "nested" with a
    record nested within itself (one record of 100 steps, longer than RECORD_GROUPING blocks
    of √100 steps; records grouped into the blocks: test_reverse_equals_forward...). The loss
    reads the last record, the same in both."""
    from sphjax.driver import RECORD_GROUPING

    assert 100 > RECORD_GROUPING * 100**0.5  # the one-record case takes the other branch
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.003, dtype=jnp.float64
        )
        out = {}
        for remat, every in (("none", 5), ("steps", 5), ("nested", 100)):
            ob = Objective(
                scene,
                params,
                lambda r: r["m"][-1] ** 2,
                names=("mu",),
                n_steps=100,
                observe=moment,
                record_every=every,
                remat=remat,
            )
            out[remat, every] = ob.value_and_grad()
    ref_val, ref_g = out["none", 5]
    assert abs(ref_g["mu"]) > 0
    for key, (val, g) in out.items():
        assert val == pytest.approx(ref_val, rel=1e-12), key
        assert g["mu"] == pytest.approx(ref_g["mu"], rel=1e-9), key


def test_nested_memory_stays_sublinear_with_a_prime_record_count():
    """1009 records (a prime: no block count divides it) of 168 steps, as the CLI case's
    records: the nested policy's compiled reverse pass (XLA's memory analysis, nothing run)
    stores ≈ 500 record carries and a block's 336 step carries, a small fraction of "steps"
    (all 169 512). A tail of records left outside the blocks used to be stored step by step
    (185 × 168 carries here; 15 GB in the CLI case)."""
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.003
    )

    def memory(remat):
        ob = Objective(
            scene,
            params,
            moment_loss,
            names=("mu",),
            n_steps=1009 * 168,
            observe=moment,
            record_every=168,
            remat=remat,
        )
        grad = jax.jit(jax.value_and_grad(lambda v: ob.fn(v)[0]))
        ma = grad.lower(ob.vector()).compile().memory_analysis()
        return ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes

    nested, steps = memory("nested"), memory("steps")
    assert nested < 0.05 * steps, (nested, steps)


# ---- the fit's protocol and the overflow policy -------------------------------------------


def test_the_overflow_policy_enlarges_until_the_run_fits_then_gives_up():
    """``retry_overflow`` re-runs after each overflow with an enlarged list and says how many
    enlargements it took; after MAX_ENLARGEMENTS it raises ListOverflow (a SimulationError)
    naming where, with the caller's result."""
    runs, grown = [], []

    def attempt():
        runs.append(len(grown))
        return len(grown)

    out, n = retry_overflow(attempt, lambda k: k < 2, grown.append, where="in a test")
    assert (out, n, runs, grown) == (2, 2, [0, 1, 2], [0, 1])
    grown.clear()
    with pytest.raises(ListOverflow) as e:
        retry_overflow(attempt, lambda k: True, grown.append, where="in a test",
                       result=lambda: "kept", then="; the result holds it")  # fmt: skip
    assert isinstance(e.value, SimulationError) and e.value.result == "kept"
    assert len(grown) == MAX_ENLARGEMENTS
    assert str(e.value) == (
        f"blow-up: neighbour overflow in a test not cured by {MAX_ENLARGEMENTS} enlargements of "
        "the lists (particles clustering); the result holds it"
    )


def test_an_evaluation_returns_the_loss_gradient_records_and_reruns():
    """``Objective.evaluate`` (the fit's protocol) returns the loss and gradient of
    ``value_and_grad`` (reverse) or ``forward_grad`` (``mode="forward"``), the run's records
    on a leading axis of one run, and the re-runs its overflowed list took; forward only
    without ``gradient``."""
    scene, params = _glycerine(Kernel.WENDLAND_C2)
    kw = dict(names=("mu",), n_steps=100, observe=moment, record_every=10)
    obj = Objective(scene, params, moment_loss, **kw)
    val, g = obj.value_and_grad()
    ev = obj.evaluate()
    assert ev.value == val and ev.grad == g and ev.at_values and ev.reruns == 0
    assert ev.records["m"].shape == (1, 10) and ev.lists is None and ev.notes() == {}
    fwd = Objective(scene, params, moment_loss, mode="forward", **kw)
    assert fwd.evaluate().grad["mu"] == pytest.approx(g["mu"], rel=1e-5)  # float32
    plain = obj.evaluate(gradient=False)
    assert plain.grad is None and plain.value == pytest.approx(val, rel=1e-6)
    x0 = initial_state(scene, params).x
    bands = len(allocate(scene, x0).band_capacity)
    obj.neighbours = allocate(scene, x0, band_capacity=(1,) * bands)
    obj._compile()  # a list too small for the run
    ev = obj.evaluate()
    assert ev.reruns >= 1 and obj.reruns == ev.reruns and ev.notes() == {"reruns": ev.reruns}
    assert ev.value == pytest.approx(val, rel=1e-6) and ev.grad["mu"] == pytest.approx(
        g["mu"], rel=1e-5
    )
    with pytest.raises(ConfigError, match="mode='sideways'"):
        Objective(scene, params, moment_loss, mode="sideways", **kw)
