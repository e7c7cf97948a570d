"""The fluid pair sums' hand-written reverse rule (sphjax.adjoint) against autodiff of the
plain gather expression: the gradient with respect to the particle fields, the viscosity
parameter, c_s and the body force, in float64 (to rounding) and float32, under jit, vmap (of
grad, and grad of vmap) and jax.checkpoint. The rule rests on the list's symmetry and on the
parity of each pair term: Cleary viscosity in the tank, Morris and Monaghan's artificial
viscosity with density diffusion (whose term has the other parity of dδ/dt) in the periodic
channel, where the separation is wrapped. A whole run's reverse gradient (which uses the
rule) equals forward mode (which does not), through the neighbour-list rebuilds."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import Viscosity, scenes
from sphjax.adjoint import fluid_pair_sums, plain_fluid_pair_sums
from sphjax.eos import pressure_over_rho0
from sphjax.forces import _padded
from sphjax.neighbours import allocate


def _case(kind, dtype, channel, jittered):
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.003, dtype=dtype
    )
    if kind != "tank":
        model = {"morris": Viscosity.MORRIS, "artificial": Viscosity.ARTIFICIAL}[kind]
        scene = channel(12, 4, viscosity=model, density_diffusion=True)
        params = params.replace(alpha=0.1, diffusion=0.1, c_s=10.0)
    x = jnp.asarray(jittered(scene, 0.2, 0), dtype)
    rng = np.random.default_rng(1)
    v = jnp.asarray(0.05 * rng.standard_normal(x.shape), dtype)
    d = jnp.asarray(0.01 * rng.standard_normal(x.shape[0]), dtype)
    return scene, params, (x, v, d), allocate(scene, x).idx


def _sums(fn, scene, params, idx):
    """(x, v, δ, μ-or-α, c_s, f_body) → the three sums, through ``fn``."""

    def f(x, v, d, visc, c_s, f_body):
        name = "alpha" if scene.viscosity is Viscosity.ARTIFICIAL else "mu"
        p = params.replace(**{name: visc, "c_s": c_s})
        pr = pressure_over_rho0(d, p.c_s)
        inv = 1.0 / (1.0 + d)
        return fn(scene, p, _padded(x, v, d, pr * inv * inv, inv), idx, f_body)

    return f


def _loss(f):
    """A loss whose output cotangents differ from particle to particle and output to output."""

    def loss(*args):
        return sum(jnp.sum(jnp.sin((k + 1.0) * o)) for k, o in enumerate(f(*args)))

    return loss


def _close(a, b, tol):
    """Each leaf within ``tol`` of the reference's largest entry (a leaf the reference has
    zero, such as the body force's without density diffusion, must be zero)."""
    scales = []
    for u, w in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        scale = float(jnp.max(jnp.abs(w)))
        err = float(jnp.max(jnp.abs(u - w)))
        assert err <= tol * scale, (err, scale)
        scales.append(scale)
    assert max(scales) > 0


@pytest.mark.parametrize("kind", ["tank", "morris", "artificial"])
def test_rule_matches_autodiff_float64(kind, channel, jittered):
    with jax.enable_x64(True):
        scene, params, (x, v, d), idx = _case(kind, jnp.float64, channel, jittered)
        visc = params.alpha if scene.viscosity is Viscosity.ARTIFICIAL else params.mu
        fb = jnp.asarray([0.3, -9.81], jnp.float64)
        args = (x, v, d, visc, params.c_s, fb)
        new = _sums(fluid_pair_sums, scene, params, idx)
        ref = _sums(plain_fluid_pair_sums, scene, params, idx)
        argnums = tuple(range(6))
        g_ref = jax.jit(jax.grad(_loss(ref), argnums))(*args)
        _close(jax.jit(jax.grad(_loss(new), argnums))(*args), g_ref, 1e-10)
        if kind != "tank":
            return
        _close(jax.jit(new)(*args), jax.jit(ref)(*args), 1e-14)  # the same expression
        _close(jax.jit(jax.grad(jax.checkpoint(_loss(new)), argnums))(*args), g_ref, 1e-10)
        # vmap over positions and the viscosity, the list shared
        xs = jnp.stack([x, x + 0.05 * scene.dx])
        vs = jnp.stack([visc, 2.0 * visc])
        bat = lambda f: jax.vmap(f, in_axes=(0, None, None, 0, None, None))  # noqa: E731
        vg = lambda f: jax.jit(bat(jax.grad(_loss(f), (0, 3, 5))))(xs, v, d, vs, params.c_s, fb)  # noqa: E731
        _close(vg(new), vg(ref), 1e-10)

        def summed(f):
            return lambda xs, vs: jnp.sum(bat(_loss(f))(xs, v, d, vs, params.c_s, fb))

        gv = lambda f: jax.jit(jax.grad(summed(f), (0, 1)))(xs, vs)  # noqa: E731
        _close(gv(new), gv(ref), 1e-10)


def test_rule_float32(jittered, channel):
    scene, params, (x, v, d), idx = _case("tank", jnp.float32, channel, jittered)
    fb = jnp.asarray([0.3, -9.81], jnp.float32)
    args = (x, v, d, params.mu, params.c_s, fb)
    new = _sums(fluid_pair_sums, scene, params, idx)
    ref = _sums(plain_fluid_pair_sums, scene, params, idx)
    g = jax.jit(jax.grad(_loss(new), (0, 1, 2, 3)))(*args)
    assert all(a.dtype == jnp.float32 for a in g)
    _close(g, jax.jit(jax.grad(_loss(ref), (0, 1, 2, 3)))(*args), 1e-4)


def test_rule_needs_the_symmetric_list(jittered, channel):
    """The rule is not autodiff in disguise: on a list with one pair listed one way only it
    gives another gradient (a guard against a test that cannot fail)."""
    with jax.enable_x64(True):
        scene, params, (x, v, d), idx = _case("tank", jnp.float64, channel, jittered)
        n = idx.shape[0]
        r = np.linalg.norm(np.asarray(x)[np.minimum(np.asarray(idx[0]), n - 1)] - x[0], axis=1)
        k = int(np.flatnonzero((np.asarray(idx[0]) < n) & (r < 0.5 * scene.support))[0])
        broken = idx.at[0, k].set(n)  # 0 no longer lists its neighbour; the neighbour lists 0
        fb = jnp.asarray([0.3, -9.81], jnp.float64)
        args = (x, v, d, params.mu, params.c_s, fb)
        g_new = jax.grad(_loss(_sums(fluid_pair_sums, scene, params, broken)))(*args)
        g_ref = jax.grad(_loss(_sums(plain_fluid_pair_sums, scene, params, broken)))(*args)
        err = float(jnp.max(jnp.abs(g_new - g_ref)))
        assert err > 1e-6 * float(jnp.max(jnp.abs(g_ref)))


def test_run_gradient_by_the_rule_equals_forward_mode():
    """A 60-step run of the small glycerine tank (lists rebuilt on the way), float64: reverse
    mode (the rule, nested checkpoints) and forward mode (autodiff of the plain sums) agree
    to 1e-9 relative for μ and ω."""
    from sphjax.grad import Objective
    from sphjax.probes import depth_at

    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.1, depth=0.02, height=0.05, rows=4, amplitude=0.003, dtype=jnp.float64
        )
        px = jnp.asarray([0.0, 0.05])
        ob = Objective(
            scene,
            params,
            lambda r: jnp.sum((r["d"] - 0.02) ** 2) * 1e6,
            names=("mu", "omega"),
            n_steps=60,
            observe=lambda sc, p, s: {"d": depth_at(sc, s.x, px)},
            record_every=5,
        )
        assert ob.reverse_fn is not ob.fn
        v_rev, g_rev = ob.value_and_grad()
        v_fwd, g_fwd = ob.forward_grad()
    assert v_rev == pytest.approx(v_fwd, rel=1e-12)
    for name in g_rev:
        assert abs(g_rev[name]) > 0
        assert g_rev[name] == pytest.approx(g_fwd[name], rel=1e-9), name
