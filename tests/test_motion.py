"""The tank's rigid motion (sphjax.motion): sway, heave and roll about a pivot.

- the tank-frame body force is Newton's law in the laboratory: a free particle (falling under
  g alone) seen from the moving tank accelerates exactly as :func:`body_force_field` says,
  with every term (translation, Euler, centrifugal, Coriolis) and through the ramp;
- a liquid at rest in the laboratory has the tank-frame velocity of ``lab_rest_velocity``;
- a tank held at a roll angle settles to the tilted still surface that statics gives;
- the gradient of a run with respect to the roll amplitude matches central differences
  over 1000 steps;
- motions no run can take are refused before compute, in the command's words.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import motion, scenes
from sphjax.checks import RefusedValue, check_run
from sphjax.config import ConfigError, Params, Scene, Start
from sphjax.driver import run
from sphjax.grad import Objective, central_difference
from sphjax.kernels import Kernel
from sphjax.sloshing import CaseOptions, build_case

G = 9.81


def _moving(start=Start.RAMP):
    scene = Scene(
        length=0.4, height=0.2, fluid=((0.0, 0.0, 0.4, 0.05),), dx=0.01,
        sway=True, heave=True, roll=True, start=start, ramp_periods=0.7,
    )  # fmt: skip
    params = Params.make(
        amplitude=0.02, heave=0.004, roll=0.15, omega=3.0, phase=(0.3, -1.1, 0.7),
        pivot=(0.13, -0.08), gravity=(0.4, -G), dtype=jnp.float64,
    )  # fmt: skip
    return scene, params


def _to_tank(scene, params, t, X):
    """The tank-frame position of the laboratory point X at time t: the inverse of
    X = p + d + R(θ) (r − p)."""
    d, th = motion.tank_pose(scene, params, t)
    c, s = jnp.cos(th), jnp.sin(th)
    y = X - params.pivot - d
    return params.pivot + jnp.stack([c * y[0] + s * y[1], -s * y[0] + c * y[1]])


@pytest.mark.parametrize("start", [Start.RAMP, Start.TANK_REST])
def test_free_fall_seen_from_the_tank_is_the_body_force(start):
    """X(t) = X0 + V0 t + g t²/2 in the laboratory; its tank-frame path r(t), differentiated
    twice by AD, against f(r, r') at 7 times (inside and after the ramp): to 1e-10 of |f|."""
    with jax.enable_x64(True):
        scene, params = _moving(start)
        x0, v0 = jnp.array([0.21, 0.03]), jnp.array([-0.3, 0.5])
        lab = lambda t: x0 + v0 * t + 0.5 * params.gravity * t * t
        r = lambda t: _to_tank(scene, params, t, lab(t))
        for t in (0.0, 0.3, 0.9, 1.4, 2.1, 3.7, 5.0):
            t = jnp.asarray(t)
            rv, v, a = r(t), jax.jacfwd(r)(t), jax.jacfwd(jax.jacfwd(r))(t)
            f = motion.body_force_field(motion.frame(scene, params, t), rv[None], v[None])[0]
            np.testing.assert_allclose(np.asarray(a), np.asarray(f), rtol=0, atol=1e-10 * G)


def test_body_force_bound_holds():
    """|f| stays below :func:`max_body_force` over a ramped motion, for particles anywhere in
    the tank moving at up to c_s / 10."""
    with jax.enable_x64(True):
        scene, params = _moving()
        params = params.replace(c_s=3.0)
        key = jax.random.PRNGKey(0)
        x = jax.random.uniform(key, (200, 2)) * jnp.array([[scene.length, scene.height]])
        v = 0.3 * jax.random.normal(jax.random.PRNGKey(1), (200, 2))
        bound = float(motion.max_body_force(scene, params))
        for t in np.linspace(0.0, 4.0, 41):
            f = motion.body_force_field(motion.frame(scene, params, t), x, v)
            assert float(jnp.max(jnp.linalg.norm(f, axis=1))) <= bound


def test_lab_rest_velocity_is_the_tank_frame_velocity_of_a_still_point():
    with jax.enable_x64(True):
        scene, params = _moving(Start.LAB_REST)
        x = jnp.array([[0.05, 0.01], [0.3, 0.04], [0.2, 0.12]])
        got = motion.lab_rest_velocity(scene, params, x)
        for i in range(x.shape[0]):
            d, th = motion.tank_pose(scene, params, 0.0)
            c, s = jnp.cos(th), jnp.sin(th)
            rel = x[i] - params.pivot
            X = params.pivot + d + jnp.stack([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
            want = jax.jacfwd(lambda t, X=X: _to_tank(scene, params, t, X))(0.0)
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want), atol=1e-12)


def _tilted_tank(theta, **changes):
    """A 0.1 m tank holding 0.03 m of a viscous liquid (ν = 10⁻³ m²/s, 12 rows), rolled
    once to θ about its floor's centre and held there (ω = 0, φ_θ = π/2)."""
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.03, height=0.08, rows=12, kernel=Kernel.WENDLAND_C2,
        rho0=1261.0, mu=1.261, amplitude=0.0, roll=theta, omega=0.0,
        phase=(0.0, 0.0, math.pi / 2), pivot=(0.05, 0.0),
    )  # fmt: skip
    return scene.replace(**changes), params.replace(c_s=10.0 * math.sqrt(G * 0.03))


def _surface_slope(x, dx, length):
    """Least-squares slope of the top particle per column of width 2 dx (middle 80 %)."""
    cols = np.floor(x[:, 0] / (2 * dx)).astype(int)
    xs, ys = [], []
    for c in np.unique(cols):
        sel = cols == c
        xc = (c + 0.5) * 2 * dx
        if 0.1 * length < xc < 0.9 * length:
            xs.append(xc)
            ys.append(np.max(x[sel, 1]))
    return np.polyfit(xs, ys, 1)[0]


def test_held_roll_settles_to_the_tilted_still_surface():
    """Rolled by θ = 6° and held, the liquid sloshes from its flat start and settles, in the
    tank frame, to a surface of slope −tan θ (statics: level in the laboratory). The slope of
    the top particles, averaged over 1.5-3 s (3.6 first-mode periods, the slosh decaying
    under ν), is within 5 % of −tan θ: measured 3.6 % short, and still creeping towards it
    (1.2 % closer from the first to the last snapshot of the window). A tank that does not
    roll stays level: slope below 1 % of tan θ."""
    theta = math.radians(6.0)
    scene, params = _tilted_tank(theta)
    res = run(scene, params, t_end=3.0, snapshot=lambda s, nb: {"x": s.x}, chunk_steps=500)
    xs = np.asarray(res.snapshots["x"])
    slope = np.mean([_surface_slope(x, scene.dx, scene.length) for x in xs[len(xs) // 2 :]])
    assert abs(slope + math.tan(theta)) <= 0.05 * math.tan(theta), (slope, -math.tan(theta))
    still_scene, still_params = _tilted_tank(theta, roll=False)
    still = run(still_scene, still_params, t_end=0.3)
    flat = _surface_slope(np.asarray(still.state.x), scene.dx, scene.length)
    assert abs(flat) <= 0.01 * math.tan(theta), flat


def test_gradient_in_the_roll_amplitude_matches_central_differences():
    """d(loss)/dΘ of the liquid's first moment over 1000 steps of a rolling tank (Wendland
    C2, float64: AD and FD agree where the kernel's force is continuous) against the 4-point
    central difference: relative error ≤ 1e-5."""
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.18, depth=0.03, height=0.1, rows=5, kernel=Kernel.WENDLAND_C2,
            amplitude=0.0, roll=0.05, pivot=(0.09, 0.0), dtype=jnp.float64,
        )  # fmt: skip

        def observe(scene, params, state):
            return {"m": jnp.mean((state.x[:, 0] - 0.09) * state.x[:, 1]) * 1e6}

        ob = Objective(
            scene, params, lambda r: jnp.mean(r["m"] ** 2), names=("roll",), n_steps=1000,
            observe=observe, record_every=10,
        )  # fmt: skip
        val, g = ob.forward_grad()
        fd = central_difference(lambda x: ob.value({"roll": x}), 0.05, 1e-3)
    assert abs(g["roll"]) > 1.0, g
    assert abs(g["roll"] - fd) <= 1e-5 * abs(fd), (g, fd)


def test_motions_no_run_can_take_are_refused():
    scene, params = scenes.sloshing_tank(amplitude=0.0, heave=1.5)  # A_y ω² ≈ 1.3 g
    with pytest.raises(RefusedValue, match="leave the floor"):
        check_run(scene, params)
    scene, params = scenes.sloshing_tank(amplitude=0.0, roll=math.radians(40))
    with pytest.raises(RefusedValue, match="tilted"):
        check_run(scene, params)
    with pytest.raises(ConfigError, match="--roll-deg 40: .*tilted.*give e.g. --roll-deg 4"):
        build_case(CaseOptions(amplitude=0.0, roll_deg=40.0, rows=6))
    with pytest.raises(ConfigError, match="--pivot '0.5': give 2 numbers"):
        build_case(CaseOptions(roll_deg=4.0, pivot="0.5", rows=6))
    with pytest.raises(ConfigError, match="periodic in x cannot roll"):
        Scene(length=1.0, height=0.2, fluid=((0, 0, 1, 0.1),), dx=0.05, walls=frozenset(),
              periodic_x=True, roll=True)  # fmt: skip


def test_a_rolling_case_from_the_options():
    """``--roll-deg 4 --amplitude 0``: a scene that rolls and does not sway, about the tank's
    centre by default, and about ``--pivot``."""
    case = build_case(CaseOptions(amplitude=0.0, roll_deg=4.0, rows=6))
    assert case.scene.roll and not case.scene.sway and not case.scene.heave
    assert float(case.params.roll) == pytest.approx(math.radians(4.0))
    np.testing.assert_allclose(np.asarray(case.params.pivot), [0.5, 0.15])
    case = build_case(CaseOptions(roll_deg=4.0, pivot="0.5,-0.2", phase_deg="0,0,90", rows=6))
    assert case.scene.roll and case.scene.sway
    np.testing.assert_allclose(np.asarray(case.params.pivot), [0.5, -0.2])
    np.testing.assert_allclose(np.asarray(case.params.phase), [0, 0, math.pi / 2], atol=1e-7)
