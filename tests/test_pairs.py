"""The compiled pair kernel (sphjax/_pairs.cc) against its pure-JAX reference
(:func:`sphjax.pairs.pair_forces_reference`, the XLA path built on sphjax.equations).

- one force evaluation on disordered particles (jittered lattice, random velocities and
  densities, every ghost family present): every viscosity model, both kernels, δ-SPH,
  hydrostatic and mirrored ghost pressure, the three wall conditions, a periodic channel,
  float32 and float64;
- whole runs (the dam break, and the swaying tank with ghosts on every wall) in float64;
- batches: the vmapped kernel against each member alone;
- derivatives: the adjoint kernel on one evaluation against reverse mode through the
  reference, on every case above; reverse and forward mode through a run, against the XLA
  path's; vmapped gradients against each member's own;
- the fallback when the kernel cannot be built.

Tolerances: the two paths sum the same terms in another order (the kernel adds each pair
once to both particles), so they differ by the rounding of the row sums: a few ε of the
largest term's magnitude times √K. The bounds are 3·10⁻⁵ (float32) and 10⁻¹² (float64) of
each output's largest magnitude; measured 2-5·10⁻⁷ and ~10⁻¹⁵.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax
from sphjax import initial_state, pairs, scenes
from sphjax.config import GhostPressure, Viscosity, Wall, WallCondition
from sphjax.driver import simulate, stack_params
from sphjax.forces import rates_and_bands
from sphjax.integrate import prime
from sphjax.kernels import Kernel
from sphjax.neighbours import allocate

pytestmark = pytest.mark.skipif(not pairs.kernel_available(), reason="no C++ compiler here")

TOL = {"float32": 3e-5, "float64": 1e-12}


def _tank(dtype="float32", rows=8, height=0.045, **changes):
    """A tank 0.2 m × 0.045 m holding 0.04 m of glycerine (8 rows), ghosts on all four walls
    (the top one within a support of the surface), with ``changes`` to its scene."""
    with jax.enable_x64(dtype == "float64"):
        scene, params = scenes.sloshing_tank(
            length=0.2, depth=0.04, height=height, rows=rows, amplitude=0.003, dtype=dtype
        )
    return scene.replace(walls=frozenset(Wall), **changes), params


def _disordered(scene, params, seed=0):
    """(x, v, δ): the lattice jittered by 0.2 dx, velocities ~0.05 m/s, δ ~ 10⁻³."""
    s = initial_state(scene, params)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    dt = s.x.dtype
    x = s.x + 0.2 * scene.dx * jax.random.uniform(k1, s.x.shape, dt, -1.0, 1.0)
    top = jnp.array([[scene.length, scene.height]], dt) - 0.05 * scene.dx
    x = jnp.clip(x, 0.05 * scene.dx, top)
    v = 0.05 * jax.random.normal(k2, s.x.shape, dt)
    d = s.delta + 1e-3 * jax.random.normal(k3, s.delta.shape, dt)
    return x, v, d


def _both(scene, params, x, v, d, t=0.3):
    """rates_and_bands on the kernel and on the XLA path: ((dv/dt, dδ/dt) each, band need)."""
    nb = allocate(scene, x)
    out = {}
    for backend in ("kernel", "xla"):
        old, pairs.BACKEND = pairs.BACKEND, backend
        try:
            f = jax.jit(lambda x, v, d, nb: rates_and_bands(scene, params, x, v, d, t, nb))
            out[backend] = jax.block_until_ready(f(x, v, d, nb))
        finally:
            pairs.BACKEND = old
    assert not bool(jnp.any(out["xla"][2] > jnp.asarray(nb.band_capacity))), "a band overflowed"
    return out["kernel"], out["xla"]


def _assert_close(a, b, tol, what):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = float(np.max(np.abs(b)))
    assert scale > 0, f"{what}: the reference is zero (the test would not see a difference)"
    err = float(np.max(np.abs(a - b))) / scale
    assert err <= tol, f"{what}: max |kernel - xla| / max |xla| = {err:.3g} > {tol:.3g}"


CASES = [
    ("cleary-gauss-noslip-diffusion", dict(density_diffusion=True)),
    ("cleary-wendland", dict(kernel=Kernel.WENDLAND_C2)),
    ("morris-gauss-freeslip", dict(viscosity=Viscosity.MORRIS,
                                   wall_condition=WallCondition.FREE_SLIP)),
    ("artificial-wendland-takeda", dict(viscosity=Viscosity.ARTIFICIAL,
                                        kernel=Kernel.WENDLAND_C2,
                                        wall_condition=WallCondition.NO_SLIP_TAKEDA)),
    ("none-mirror-diffusion", dict(viscosity=Viscosity.NONE, density_diffusion=True,
                                   ghost_pressure=GhostPressure.MIRROR)),
    ("cleary-gauss-rolling-diffusion", dict(roll=True, heave=True, density_diffusion=True)),
    ("morris-wendland-rolling", dict(roll=True, viscosity=Viscosity.MORRIS,
                                     kernel=Kernel.WENDLAND_C2)),
]  # fmt: skip


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("name,changes", CASES, ids=[c[0] for c in CASES])
def test_one_evaluation_matches_reference(name, changes, dtype):
    with jax.enable_x64(dtype == "float64"):
        scene, params = _tank(dtype, **changes)
        params = params.replace(alpha=0.1, diffusion=0.1, wall_velocity=jnp.array(
            [0.0, 0.0, 0.01, -0.02], params.dtype), roll=0.2, heave=0.002,
            phase=[0.0, 0.3, 0.5], pivot=[0.12, -0.03])  # fmt: skip
        x, v, d = _disordered(scene, params)
        (ak, dk, nk), (ax, dx_, nx) = _both(scene, params, x, v, d)
        assert ak.dtype == jnp.dtype(dtype)
        # Subtract the body force so that the pairs' part itself is compared.
        fr = sphjax.motion.frame(scene, params, 0.3)
        f = sphjax.motion.body_force_field(fr, x, v)
        _assert_close(ak - f, ax - f, TOL[dtype], f"{name} dv/dt")
        _assert_close(dk, dx_, TOL[dtype], f"{name} dδ/dt")
        np.testing.assert_array_equal(nk, nx)


# The traced parameters the adjoint's scalar and image-map cotangents reach.
_TRACED = ("mu", "c_s", "eps", "alpha", "diffusion", "amplitude", "roll", "omega")
# Gradients sum more terms than the values, some of them cancelling: the bounds are 10⁻⁴
# (float32) and 10⁻¹¹ (float64) of each gradient's largest magnitude (measured ≤ 1.6·10⁻⁵
# and ≤ 7·10⁻¹⁴).
GRAD_TOL = {"float32": 1e-4, "float64": 1e-11}


# Every case in float64; two in float32 (the compile of the reference's gradient costs
# most of each test's time).
_ADJOINT = [(*c, "float64") for c in CASES] + [(*c, "float32") for c in CASES[::5]]


@pytest.mark.parametrize("name,changes,dtype", _ADJOINT, ids=[f"{c[0]}-{c[2]}" for c in _ADJOINT])
def test_adjoint_matches_reference_vjp(name, changes, dtype):
    """The gradient of a nonlinear functional of one evaluation, wrt the particles' x, v, δ
    and every traced parameter that reaches the sums, by the adjoint kernel and by
    reverse mode through the XLA path; and its derivative along one direction in all of
    them, by the tangent kernel and by forward mode through the XLA path."""
    with jax.enable_x64(dtype == "float64"):
        scene, params = _tank(dtype, **changes)
        params = params.replace(alpha=0.1, diffusion=0.1, roll=0.05, heave=0.002,
                                phase=[0.0, 0.3, 0.5], pivot=[0.12, -0.03])  # fmt: skip
        x, v, d = _disordered(scene, params)
        nb = allocate(scene, x)
        w = jax.random.normal(jax.random.PRNGKey(1), (x.shape[0],), x.dtype)

        def functional(x, v, d, *values):
            p = params.replace(**dict(zip(_TRACED, values, strict=True)))
            acc, dd = rates_and_bands(scene, p, x, v, d, 0.3, nb)[:2]
            return jnp.sum(jnp.sin(acc[:, 0]) * w + acc[:, 1] ** 2) + jnp.sum(dd * w)

        args = (x, v, d, *(jnp.asarray(getattr(params, k), x.dtype) for k in _TRACED))
        keys = jax.random.split(jax.random.PRNGKey(2), len(args))
        tangents = tuple(jax.random.normal(k, jnp.shape(a), x.dtype) * (jnp.abs(a) + 1e-3)
                         for k, a in zip(keys, args))  # fmt: skip
        grads, dots = {}, {}
        for backend in ("kernel", "xla"):
            old, pairs.BACKEND = pairs.BACKEND, backend
            try:
                g = jax.jit(jax.grad(functional, argnums=tuple(range(len(args)))))(*args)
                grads[backend] = jax.block_until_ready(g)
                dots[backend] = jax.jit(lambda *a: jax.jvp(functional, a, tangents)[1])(*args)
            finally:
                pairs.BACKEND = old
        # The tangent kernel: one directional derivative along every input at once.
        np.testing.assert_allclose(dots["kernel"], dots["xla"], rtol=GRAD_TOL[dtype])
        reached = 0
        for what, gk, gx in zip(("x", "v", "δ", *_TRACED), grads["kernel"], grads["xla"]):
            if float(jnp.max(jnp.abs(gx))) == 0.0:  # a term the scene lacks
                assert float(jnp.max(jnp.abs(gk))) == 0.0, f"{name} ∂/∂{what}"
                continue
            reached += 1
            _assert_close(gk, gx, GRAD_TOL[dtype], f"{name} ∂/∂{what}")
        assert reached >= 6


def test_periodic_channel_matches_reference():
    scene, params = scenes.poiseuille(rows=8)
    x, v, d = _disordered(scene, params, seed=3)
    x = x.at[:, 0].set(jnp.mod(x[:, 0], scene.length))
    (ak, dk, _), (ax, dx_, _) = _both(scene, params, x, v, d)
    _assert_close(ak, ax, TOL["float32"], "periodic dv/dt")
    _assert_close(dk, dx_, TOL["float32"], "periodic dδ/dt")


def _run(scene, params, n_steps, backend):
    old, pairs.BACKEND = pairs.BACKEND, backend
    try:
        s = initial_state(scene, params)
        nb = allocate(scene, s.x)
        s = prime(scene, params, s, nb)
        dt = 0.9 * float(sphjax.stable_dt(scene, params))
        f = jax.jit(lambda s, nb: simulate(scene, params, s, nb, n_steps=n_steps, dt=dt))
        return jax.block_until_ready(f(s, nb))
    finally:
        pairs.BACKEND = old


@pytest.mark.parametrize("case", ["dam-break", "tank-all-walls"])
def test_whole_run_matches_reference(case):
    """300 steps in float64: the states agree to 10⁻⁹ of the largest velocity and 10⁻¹¹ m
    (round-off grows through the run, but stays far below any physical difference)."""
    with jax.enable_x64(True):
        if case == "dam-break":
            scene, params = scenes.dam_break(rows=12, dtype="float64")
        else:
            scene, params = _tank("float64", density_diffusion=True)
        k, x = _run(scene, params, 300, "kernel"), _run(scene, params, 300, "xla")
        assert not bool(k[1].overflowed)
        vmax = float(jnp.max(jnp.abs(x[0].v)))
        assert vmax > 1e-3  # the liquid moved
        np.testing.assert_allclose(k[0].x, x[0].x, rtol=0, atol=1e-11)
        np.testing.assert_allclose(k[0].v, x[0].v, rtol=0, atol=1e-9 * vmax)


def test_vmapped_kernel_gives_each_member_its_own():
    """Members differing in positions and traced parameters, through jax.vmap (the FFI's
    broadcast_all rule): each equals its own evaluation."""
    scene, params = _tank(density_diffusion=True)
    members = [params.replace(mu=params.mu * m, c_s=params.c_s * c) for m, c in
               ((1.0, 1.0), (2.0, 0.8), (0.5, 1.3))]  # fmt: skip
    states = [_disordered(scene, p, seed=i) for i, p in enumerate(members)]
    nb = allocate(scene, states[0][0], capacity_multiplier=1.6)
    f = lambda p, x, v, d: rates_and_bands(scene, p, x, v, d, 0.3, nb)[:2]
    batch = jax.jit(jax.vmap(f))(stack_params(members), *(jnp.stack(c) for c in zip(*states)))
    for i, (p, st) in enumerate(zip(members, states, strict=True)):
        one = jax.jit(f)(p, *st)
        np.testing.assert_allclose(batch[0][i], one[0], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(batch[1][i], one[1], rtol=1e-6, atol=1e-6)
    assert not np.allclose(batch[0][0], batch[0][1])  # the members differ


def test_vmapped_gradients_give_each_member_its_own():
    """jax.vmap of reverse mode (the adjoint under broadcast_all) over members differing in
    μ and in positions: each member's gradient equals its own."""
    scene, params = _tank(density_diffusion=True)
    states = [_disordered(scene, params, seed=i) for i in range(3)]
    mus = jnp.asarray([1.0, 2.0, 0.5], params.dtype) * params.mu
    nb = allocate(scene, states[0][0], capacity_multiplier=1.6)

    def functional(mu, x, v, d):
        acc, dd = rates_and_bands(scene, params.replace(mu=mu), x, v, d, 0.3, nb)[:2]
        return jnp.sum(acc**2) + jnp.sum(dd**2)

    g = jax.grad(functional, argnums=(0, 1))
    batch = jax.jit(jax.vmap(g))(mus, *(jnp.stack(c) for c in zip(*states)))
    for i, st in enumerate(states):
        one = jax.jit(g)(mus[i], *st)
        np.testing.assert_allclose(batch[0][i], one[0], rtol=1e-5)
        np.testing.assert_allclose(batch[1][i], one[1], rtol=1e-5, atol=1e-5 * float(
            jnp.max(jnp.abs(one[1]))))  # fmt: skip
    assert not np.allclose(batch[0][0], batch[0][1])  # the members differ
    # Forward mode vmapped over tangents alone (as forward_grad does): the batching rule
    # of the tangent, its primals unbatched.
    x, v, d = states[0]
    tangents = jnp.stack([jnp.zeros_like(v), v, 2.0 * v])
    jvp = lambda t: jax.jvp(lambda v: functional(mus[0], x, v, d), (v,), (t,))
    vals, dots = jax.jit(jax.vmap(jvp, out_axes=(None, 0)))(tangents)
    for i, t in enumerate(tangents):
        np.testing.assert_allclose(dots[i], jax.jit(jvp)(t)[1], rtol=1e-5, atol=1e-6)
    assert float(dots[0]) == 0.0 and abs(float(dots[2])) > 0


def _loss(scene, params, n_steps, dt):
    """Σ v² + Σ δ² after ``n_steps``, a function of μ and a velocity added at the start."""

    s0 = initial_state(scene, params)
    nb = allocate(scene, s0.x)

    def loss(mu, v0):
        p = params.replace(mu=mu)
        s = prime(scene, p, dataclasses.replace(s0, v=s0.v + v0), nb)
        out = simulate(scene, p, s, nb, n_steps=n_steps, dt=dt)[0]
        return jnp.sum(out.v**2) + jnp.sum(out.delta**2)

    return loss


def test_gradients_match_xla_path():
    """Reverse mode (grad: the adjoint kernel) and forward mode (jvp: the tangent kernel)
    through 100 steps, wrt μ and the initial velocity, in float64: the kernel's and
    the XLA path's agree to 10⁻⁸."""
    with jax.enable_x64(True):
        scene, params = _tank("float64")
        dt = 0.9 * float(sphjax.stable_dt(scene, params))
        loss = _loss(scene, params, 100, dt)
        n = initial_state(scene, params).x.shape[0]
        v0 = 0.01 * jax.random.normal(jax.random.PRNGKey(0), (n, 2), jnp.float64)
        mu = jnp.asarray(params.mu)
        got = {}
        for backend in ("kernel", "xla"):
            old, pairs.BACKEND = pairs.BACKEND, backend
            try:
                g = jax.jit(jax.grad(loss, argnums=(0, 1)))(mu, v0)
                _, t = jax.jit(lambda m, v: jax.jvp(loss, (m, v), (1.0 * m, v)))(mu, v0)
                got[backend] = (g, t)
            finally:
                pairs.BACKEND = old
        (gk, tk), (gx, tx) = got["kernel"], got["xla"]
        assert abs(float(gx[0])) > 0
        np.testing.assert_allclose(gk[0], gx[0], rtol=1e-8)
        scale = float(jnp.abs(gx[1]).max())
        np.testing.assert_allclose(gk[1], gx[1], rtol=1e-8, atol=1e-8 * scale)
        np.testing.assert_allclose(tk, tx, rtol=1e-8)


def test_missing_compiler_falls_back_with_one_warning(tmp_path, monkeypatch):
    saved = dict(pairs._state)
    monkeypatch.setenv("SPHJAX_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(pairs, "BACKEND", "auto")
    pairs._state.clear()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert pairs.use_kernel() is False
            assert pairs.use_kernel() is False
        said = [w for w in caught if "pair kernel is not available" in str(w.message)]
        assert len(said) == 1, [str(w.message) for w in caught]
        monkeypatch.setattr(pairs, "BACKEND", "kernel")
        with pytest.raises(RuntimeError, match="not available"):
            pairs.use_kernel()
    finally:
        pairs._state.clear()
        pairs._state.update(saved)


def test_unknown_backend_is_refused(monkeypatch):
    monkeypatch.setattr(pairs, "BACKEND", "fast")
    with pytest.raises(ValueError, match="auto, kernel or xla"):
        pairs.use_kernel()


_TWO_THREADS = """
import jax, numpy as np
from sphjax import pairs
from sphjax.forces import rates_and_bands
from sphjax.neighbours import allocate
import test_pairs as tp
scene, params = tp._tank(rows=12, height=0.065)
x, v, d = tp._disordered(scene, params)
nb = allocate(scene, x)
out = {}
for n in (1, 2):
    pairs.THREADS = n
    jax.clear_caches()
    f = jax.jit(lambda x, v, d, nb: rates_and_bands(scene, params, x, v, d, 0.3, nb))
    g = jax.jit(jax.grad(lambda x, v, d: sum(
        (o**2).sum() for o in rates_and_bands(scene, params, x, v, d, 0.3, nb)[:2]),
        argnums=(0, 1, 2)))
    out[n] = [np.asarray(a, np.float64) for a in (*f(x, v, d, nb)[:2], *g(x, v, d))]
print(max(float(np.max(np.abs(a - b)) / np.max(np.abs(b))) for a, b in zip(out[2], out[1])))
"""


def test_rows_split_over_two_threads_sum_the_same():
    """720 particles (two shares of rows): the kernel and its adjoint on 2 threads of XLA's
    pool against 1, to the rounding of a different summation order (1e-5 of the largest
    value, float32).
    In a process of its own with XLA's default pool (the test workers run one thread)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.path.dirname(__file__) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", _TWO_THREADS], env=env, capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert float(res.stdout.split()[-1]) <= 1e-5, res.stdout
