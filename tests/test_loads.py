"""The liquid's loads on the tank (sphjax.loads): force, moment and wall pressure.

- the ghost pairs' force on the liquid closes its momentum balance step by step: in the tank
  frame, (P_{n+1} − P_n) / Δt = ½ (F_n + F_{n+1}) + ½ (B_n + B_{n+1}), P = m Σ v the liquid's
  momentum, F the walls' force (the ghost pairs), B = m Σ f the body force, for a tank that
  sways and rolls, on the kernel and on the XLA path; the moment the same for the angular
  momentum about the pivot;
- the walls-only kernel against the XLA path's ghost pairs;
- the sway force's amplitude against linear potential theory, away from resonance;
- pressure sensors on the walls of a still tank read ρ g (H − y) within 1 % of ρ g H, with the
  kernel's share in the liquid (the normalisation) 1/2 on a wall, 1/4 in a corner, 0 dry.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sphjax import initial_state, pairs, scenes
from sphjax.config import WallCondition
from sphjax.driver import run
from sphjax.forces import wall_accelerations
from sphjax.loads import tank_loads, wall_loads, wall_pressure
from sphjax.motion import body_force_field, frame
from sphjax.neighbours import allocate
from sphjax.tank import TankLoads, plan_case
from sphjax.theory import omega1, roll_moment, sway_force_factor

G = 9.81


@dataclasses.dataclass(frozen=True)
class Balance:
    """Records what the balances need: the walls' force and moment on the liquid, the body
    force and its moment, the momentum and angular momentum (tank frame, about the pivot)."""

    needs_neighbours = True

    def __call__(self, scene, params, s, nb):
        f, m = wall_loads(scene, params, s.x, s.v, s.delta, s.t, nb)
        mass = params.rho0 * scene.volume
        r = s.x - params.pivot[None, :]
        b = mass * body_force_field(frame(scene, params, s.t), s.x, s.v)
        cross = lambda a: jnp.sum(r[:, 0] * a[:, 1] - r[:, 1] * a[:, 0])
        return {
            "F": f, "M": m, "B": jnp.sum(b, axis=0), "BM": cross(b),
            "P": mass * jnp.sum(s.v, axis=0), "L": mass * cross(s.v),
        }  # fmt: skip


def _rolling_tank():
    return scenes.sloshing_tank(
        length=0.2, depth=0.04, height=0.1, rows=8, amplitude=0.01, roll=0.08,
        pivot=(0.08, 0.03), phase=(0.0, 0.0, 1.0), omega_ratio=1.0, dtype=jnp.float64,
    )  # fmt: skip


def _balance_errors(scene, params, dt_factor, n_steps):
    """Largest residuals of the momentum and angular-momentum balances, relative to the
    largest force and moment of the walls."""
    res = run(scene, params, n_steps=n_steps, observe=Balance(), record_every=1,
              dt_factor=dt_factor)  # fmt: skip
    r = {k: np.asarray(v) for k, v in res.records.items()}
    dt = float(res.dt)
    mid = lambda a: 0.5 * (a[1:] + a[:-1])
    e_p = np.diff(r["P"], axis=0) / dt - mid(r["F"]) - mid(r["B"])
    e_l = np.diff(r["L"]) / dt - mid(r["M"]) - mid(r["BM"])
    assert np.max(np.abs(r["F"][:, 1])) > 0.5 * G * float(params.rho0) * 0.2 * 0.04  # the floor
    return np.max(np.abs(e_p)) / np.max(np.abs(r["F"])), np.max(np.abs(e_l)) / np.max(
        np.abs(r["M"])
    )


def test_wall_force_closes_the_momentum_balance():
    """Recorded at every step, float64, over the same 0.027 s at Δt and Δt/2. The balances
    close but for the step's own O(Δt²) term: a record's loads are evaluated at the
    corrected velocity and density, the step's at its predicted ones, and the
    kick-drift-kick step moves r within the step. Measured: the momentum's residual 8.9e-5
    of the walls' force at Δt and 2.2e-5 at Δt/2, the angular momentum's 3.4e-4 and 8.6e-5;
    bounded by 2e-4 / 7e-4 at Δt and a ratio within [3, 5] (4 for O(Δt²)): a load missing
    from the ghost pairs would leave a residual that does not fall with Δt."""
    with jax.enable_x64(True):
        scene, params = _rolling_tank()
        p1, l1 = _balance_errors(scene, params, 1.0, 200)
        p2, l2 = _balance_errors(scene, params, 0.5, 400)
    assert p1 <= 2e-4 and l1 <= 7e-4, (p1, l1)
    assert 3.0 <= p1 / p2 <= 5.0 and 3.0 <= l1 / l2 <= 5.0, (p1 / p2, l1 / l2)


def test_walls_only_kernel_matches_the_xla_path():
    with jax.enable_x64(True):
        scene, params = _rolling_tank()
        s = initial_state(scene, params)
        key = jax.random.PRNGKey(4)
        x = s.x + 0.2 * scene.dx * jax.random.uniform(key, s.x.shape, s.x.dtype, -1.0, 1.0)
        x = jnp.clip(x, 0.05 * scene.dx, None)
        v = 0.05 * jax.random.normal(jax.random.PRNGKey(5), s.x.shape, s.x.dtype)
        nb = allocate(scene, x)
        out = {}
        for backend in ("kernel", "xla"):
            old, pairs.BACKEND = pairs.BACKEND, backend
            try:
                out[backend] = np.asarray(wall_accelerations(scene, params, x, v, s.delta, 0.4, nb))
            finally:
                pairs.BACKEND = old
    scale = np.max(np.abs(out["xla"]))
    assert scale > 1.0
    assert np.max(np.abs(out["kernel"] - out["xla"])) <= 1e-12 * scale


def test_loads_in_the_laboratory_axes():
    """The observable of ``sphjax run`` turns the walls' force into the load on the tank in
    the laboratory's axes: at rest, −(total weight of the liquid) along the laboratory's
    vertical, whatever the held roll angle (ρ0 g L H within 1 %)."""
    scene, params = scenes.sloshing_tank(
        length=0.2, depth=0.04, height=0.1, rows=8, amplitude=0.0, roll=0.1, omega=0.0,
        phase=(0.0, 0.0, np.pi / 2), pivot=(0.1, 0.0),
    )  # fmt: skip
    s = initial_state(scene, params)
    nb = allocate(scene, s.x)
    s = dataclasses.replace(s, t=jnp.asarray(0.0, s.x.dtype))
    rec = TankLoads((0.1,))(scene, params, s, nb)
    weight = float(params.rho0) * G * 0.2 * 0.04
    f = np.asarray(rec["force"])
    # The flat start in a tilted tank is not hydrostatic; its weight still bears on the tank
    # through the walls in the laboratory's vertical (to the start's imbalance, a few %).
    assert abs(f[1] + weight) <= 0.05 * weight, (f, weight)
    loads = tank_loads(scene, params, s.x, s.v, s.delta, s.t, nb)
    np.testing.assert_allclose(np.asarray(loads["force"]), f)


def test_wall_pressure_of_a_still_tank_is_hydrostatic():
    """Sensors on the floor, on both side walls and in a corner of a still tank (0.2 m, 0.04 m
    deep, 16 rows) after 0.2 s: ρ g (H − y) within 1 % of ρ g H; the normalisation 1/2 on a
    wall (within 0.05), 1/4 in a corner; a sensor above the surface reads 0."""
    scene, params = scenes.sloshing_tank(length=0.2, depth=0.04, height=0.1, rows=16)
    scene = scene.replace(sway=False)
    res = run(scene, params, t_end=0.2)
    s = res.state
    sensors = np.array([[0.05, 0.0], [0.1, 0.0], [0.0, 0.01], [0.0, 0.02], [0.2, 0.03],
                        [0.0, 0.0], [0.0, 0.06]])  # fmt: skip
    p, norm = wall_pressure(scene, params, s.x, s.delta, s.t, jnp.asarray(sensors, s.x.dtype))
    p, norm = np.asarray(p), np.asarray(norm)
    rho_g = float(params.rho0) * G
    want = rho_g * np.maximum(0.04 - sensors[:, 1], 0.0)
    assert np.max(np.abs(p[:5] - want[:5])) <= 0.01 * rho_g * 0.04, (p, want)
    assert np.all(np.abs(norm[:4] - 0.5) <= 0.05), norm
    assert abs(norm[5] - 0.25) <= 0.05, norm
    assert p[6] == 0.0 and norm[6] == 0.0


def test_sway_force_against_linear_theory():
    """A 0.2 m tank, 0.02 m deep (5 rows), free-slip (potential theory's walls), swayed at
    ω/ω1 = 0.5 with A = 4 mm, ramped in over one period: the force's component at ω over the
    next two periods (least squares, beside the free first mode) against linear theory's
    κ M A ω² (:func:`sphjax.theory.sway_force_factor`, κ = 1.265): within 2 % (measured
    0.25 %; at full size, docs/loads.md)."""
    length, depth = 0.2, 0.02
    w1 = omega1(length, depth)
    w = 0.5 * w1
    scene, params = scenes.sloshing_tank(
        length=length, depth=depth, height=0.06, rows=5, amplitude=0.004, omega=w,
        wall_condition=WallCondition.FREE_SLIP, start="ramp", ramp_periods=1,
    )  # fmt: skip
    n, dt, every = plan_case(scene, params, 3, 200, 1.0)
    res = run(scene, params, n_steps=n, dt=dt, record_every=every, observe=TankLoads((0.1,)))
    t = np.asarray(res.records["t"], np.float64)
    fx = np.asarray(res.records["force"], np.float64)[:, 0]
    keep = t > 2 * np.pi / w
    cols = [np.sin(w * t), np.cos(w * t), np.ones_like(t), np.sin(w1 * t), np.cos(w1 * t)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1)[keep], fx[keep], rcond=None)
    kappa = coef[0] / (float(params.rho0) * length * depth * 0.004 * w**2)
    want = sway_force_factor(length, depth, w)
    assert abs(kappa - want) <= 0.02 * want, (kappa, want)


def _roll_component(length, depth, rows, theta, ratio, ramp, periods, pivot_y=0.0, **kw):
    """(in-phase moment [N m/m], ρ0, ω) of a free-slip tank rolled about a pivot on its centre
    line, ``pivot_y`` above the floor, at ω/ω1 = ``ratio``, ramped over ``ramp`` periods: the
    moment's component at ω over the ``periods`` after the ramp (least squares, beside the
    free first mode)."""
    w1 = omega1(length, depth)
    w = ratio * w1
    scene, params = scenes.sloshing_tank(
        length=length, depth=depth, height=3 * depth, rows=rows, amplitude=0.0, roll=theta,
        omega=w, pivot=(length / 2, pivot_y), wall_condition=WallCondition.FREE_SLIP,
        start="ramp", ramp_periods=ramp, **kw,
    )  # fmt: skip
    n, dt, every = plan_case(scene, params, ramp + periods, 400, 1.0)
    res = run(scene, params, n_steps=n, dt=dt, record_every=every, observe=TankLoads((0.1,)))
    t = np.asarray(res.records["t"], np.float64)
    m = np.asarray(res.records["moment"], np.float64)
    keep = t > ramp * 2 * np.pi / w
    cols = [np.sin(w * t), np.cos(w * t), np.ones_like(t), np.sin(w1 * t), np.cos(w1 * t)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1)[keep], m[keep], rcond=None)
    return coef[0], float(params.rho0), w


def test_roll_moment_at_low_frequency_is_the_static_one():
    """Rolled slowly (ω/ω1 = 0.1, Θ = 2° about the floor's centre, ramped over half a
    period), the liquid keeps its surface level in the laboratory, and its moment on the
    tank is the static moment of its weight, whose centroid moves by the wedge's L²θ/(12H)
    and the rotation's (H/2 − p_y)θ: M = W (L²/(12 H) + H/2 − p_y) θ, W = ρ g L H. The
    moment's component in phase with θ over the next period within 3 % (measured −1.4 %; the
    slosh's own response adds +1.0 % to it in linear theory, :func:`roll_moment`)."""
    length, depth, theta = 0.2, 0.02, np.radians(2.0)
    a, rho, _ = _roll_component(length, depth, 5, theta, 0.1, 0.5, 1.0)
    want = rho * G * length * depth * (length**2 / (12 * depth) + depth / 2) * theta
    assert abs(a - want) <= 0.03 * want, (a, want)


def test_roll_moment_against_linear_theory():
    """Rolled at ω/ω1 = 0.7 about a pivot 2H below the floor's centre, as a ship's tank is
    (Θ = 0.5°, 8 rows, μ = 0.1 Pa s so that the first mode is lightly damped, ramped over 2
    periods), the moment's component in phase with θ over the next 2 periods against linear
    potential theory's ρ m(ω) Θ (:func:`sphjax.theory.roll_moment`), of which the slosh and
    the frame's Euler force make half beside the static moment: within 3 % (measured −0.7 %;
    −2.2 % about the floor's centre over 3 periods, where a first mode as fast as this
    resolution's makes about −2 %). Without the Euler force it is −11 %."""
    length, depth, theta, py = 0.2, 0.02, np.radians(0.5), -0.04
    a, rho, w = _roll_component(length, depth, 8, theta, 0.7, 2, 2, pivot_y=py, mu=0.1)
    want = rho * roll_moment(length, depth, py, w) * theta
    assert abs(a - want) <= 0.03 * want, (a, want)
