"""The tank's motion as a time series (sphjax.series, sphjax.motion): the CSV reader and its
refusals, the spline, and runs driven by a file.

- the natural cubic spline through the samples reproduces them exactly, and a smooth motion's
  velocity and acceleration to O(Δ²);
- a harmonic sway given as a file gives the harmonic's body force;
- a still tank driven by a file of zeros is exactly the tank at rest;
- a tank accelerated uniformly (x = a t²/2 from a file of accelerations) settles to the
  tilted still surface of slope −a/g;
- a closed tank spun steadily (θ = Ω t from a file) holds the rigid-rotation pressure;
- bad files and a run longer than its series are refused before compute.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import motion, scenes
from sphjax.config import ConfigError
from sphjax.driver import run
from sphjax.kernels import Kernel
from sphjax.series import read_motion_csv, spline_coefficients
from sphjax.sloshing import CaseOptions, build_case
from sphjax.sweep import sweep_params

G = 9.81


def _csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows))
    return str(path)


def _driven(scene, params, series):
    """``scene``/``params`` driven by ``series`` instead of their harmonic motion."""
    return series.drive(scene, params)


def test_the_spline_through_the_samples():
    """Samples of sin(3t) every 0.01 s: the spline meets each one (1e-12), and its first and
    second derivatives between them meet 3 cos(3t) and −9 sin(3t) to 1e-4 and 5e-3 away from
    the ends (the natural end condition q'' = 0 is wrong at the ends by −9 sin(3t_end))."""
    with jax.enable_x64(True):
        t = np.arange(0.0, 2.0 + 1e-9, 0.01)
        scene, params = scenes.sloshing_tank(rows=3, dtype=jnp.float64)
        from sphjax.series import MotionSeries

        series = MotionSeries(0.0, 0.01, np.stack([np.sin(3 * t), 0 * t, 0 * t]), ("sway",))
        scene, params = _driven(scene, params, series)
        q = lambda tt, k: float(motion._series(scene, params, 0, jnp.asarray(tt), k))
        assert max(abs(q(tt, 0) - math.sin(3 * tt)) for tt in t[::7]) <= 1e-12
        inner = np.linspace(0.3, 1.7, 57)
        assert max(abs(q(tt, 1) - 3 * math.cos(3 * tt)) for tt in inner) <= 1e-4
        assert max(abs(q(tt, 2) + 9 * math.sin(3 * tt)) for tt in inner) <= 5e-3
    c = spline_coefficients(np.array([0.0, 1.0]))
    np.testing.assert_allclose(c, [-1.0, 0.0, 1.0, 2.0])  # two samples: a straight line


def test_a_harmonic_sway_from_a_file_is_the_harmonic(tmp_path):
    """x = A sin(ωt) sampled 200 times a period: the body force within 2e-4 of A ω²."""
    scene, params = scenes.sloshing_tank(rows=3)
    a, w = float(params.amplitude), float(params.omega)
    t = np.linspace(0.0, 4 * 2 * math.pi / w, 801)
    series = read_motion_csv(_csv(tmp_path / "m.csv", ["t", "x"], zip(t, a * np.sin(w * t))))
    assert series.dofs == ("sway",)
    file_scene, file_params = _driven(scene, params, series)
    for tt in np.linspace(0.5, 8.0, 23):
        want = float(motion.body_force(scene, params, tt)[0])
        got = float(motion.body_force(file_scene, file_params, tt)[0])
        assert abs(got - want) <= 2e-4 * a * w * w, (tt, got, want)


def test_a_sum_of_harmonics_is_the_sum_of_the_motions():
    """``--harmonics x:0.01@1.2,x:0.005@2.4@90,roll_deg:1@0.6``: the body force of the
    tabulated sum is that of the three harmonic motions combined (the sways' accelerations
    added, the roll rotating g − x''), within 1e-3 of the largest term's A ω² (the spline's
    own error at 128 samples a period is 2e-4, float32's rounding of the coefficients' second
    differences about 1e-4 more; measured 2e-4); bad terms are refused."""
    base = dict(rows=3, omega_ratio=1.2, periods=2.0)
    case = build_case(CaseOptions(**base, harmonics="x:0.01@1.2,x:0.005@2.4@90,roll_deg:1@0.6"))
    assert case.scene.motion_samples > 0 and case.scene.sway and case.scene.roll
    sways = [build_case(CaseOptions(**{**base, "omega_ratio": r}, amplitude=a, phase_deg=ph))
             for r, a, ph in ((1.2, 0.01, "0,0,0"), (2.4, 0.005, "90,0,0"))]  # fmt: skip
    roll = build_case(CaseOptions(**{**base, "omega_ratio": 0.6}, amplitude=0.0, roll_deg=1.0))
    scale = 0.005 * float(sways[1].params.omega) ** 2
    for tt in np.linspace(0.1, 4.0, 17):
        gx = sum(float(motion.frame(c.scene, c.params, tt).force[0]) for c in sways)
        th = float(motion.tank_pose(roll.scene, roll.params, tt)[1])
        want = np.array([np.cos(th) * gx - np.sin(th) * 9.81, -np.sin(th) * gx - np.cos(th) * 9.81])
        got = motion.frame(case.scene, case.params, tt)
        np.testing.assert_allclose(np.asarray(got.force), want, atol=1e-3 * scale)
        rate = float(motion.frame(roll.scene, roll.params, tt).rate)
        assert abs(float(got.rate) - rate) <= 1e-3 * math.radians(1.0) * 0.6 * 2.4, tt
    with pytest.raises(ConfigError, match="does not move with ω"):  # a sweep would relabel it
        sweep_params(case.scene, case.params, (1.0, 1.2))
    for bad, says in (("z:0.01@1", "DOF one of x, y, roll_deg"), ("x:0.01", "DOF:AMPLITUDE"),
                      ("x:-1@1", "must be ≥ 0")):  # fmt: skip
        with pytest.raises(ConfigError, match=says):
            build_case(CaseOptions(**base, harmonics=bad))


def test_a_file_of_zeros_leaves_a_still_tank_exactly_still(tmp_path):
    scene, params = scenes.sloshing_tank(rows=3, length=0.2, depth=0.03, height=0.1)
    rest = scene.replace(sway=False)
    path = _csv(tmp_path / "zero.csv", ["t", "x", "roll_deg"], [(0, 0, 0), (1, 0, 0), (2, 0, 0)])
    driven, dparams = _driven(rest, params.replace(pivot=(0.1, 0.05)), read_motion_csv(path))
    assert driven.sway and driven.roll and driven.motion_samples == 3
    a = run(rest, params, n_steps=400).state
    b = run(driven, dparams, n_steps=400).state
    assert float(jnp.max(jnp.abs(a.x - b.x))) <= 1e-7 * 0.2
    assert float(jnp.max(jnp.abs(b.v))) <= float(jnp.max(jnp.abs(a.v))) + 1e-6


def test_a_uniformly_accelerated_tank_settles_to_the_tilted_surface(tmp_path):
    """ax = a = g tan 6° from a file of accelerations every 0.05 s (integrated twice: exactly
    a t²/2 at the samples; the natural spline's acceleration rises from 0 to a over the
    first samples), the 0.1 m viscous tank of tests/test_motion.py: the surface's slope
    averaged over 1.5-3 s within 5 % of −a/g (measured as the held roll: the slosh creeps
    towards it)."""
    a = G * math.tan(math.radians(6.0))
    t = np.arange(0.0, 3.5 + 1e-9, 0.05)
    series = read_motion_csv(_csv(tmp_path / "acc.csv", ["t", "ax"], [(tt, a) for tt in t]))
    np.testing.assert_allclose(series.values[0], 0.5 * a * t**2, rtol=1e-12, atol=1e-15)
    scene, params = scenes.sloshing_tank(
        length=0.1, depth=0.03, height=0.08, rows=12, kernel=Kernel.WENDLAND_C2,
        rho0=1261.0, mu=1.261,
    )  # fmt: skip
    scene, params = _driven(scene, params.replace(c_s=10.0 * math.sqrt(G * 0.03)), series)
    res = run(scene, params, t_end=3.0, snapshot=lambda s, nb: {"x": s.x}, chunk_steps=500)
    from test_motion import _surface_slope

    xs = np.asarray(res.snapshots["x"])
    slope = np.mean([_surface_slope(x, scene.dx, scene.length) for x in xs[len(xs) // 2 :]])
    assert abs(slope + a / G) <= 0.05 * a / G, (slope, -a / G)


@pytest.mark.parametrize(
    "header,rows,says",
    [
        (["time", "x"], [(0, 0), (1, 0)], "needs a column t [s]"),
        (["t", "x"], [(0, 0), (1, 0), (0.5, 0)], "t must increase, but t = 1 s at row 3"),
        (["t", "x"], [(0, 0), (1, "nan")], "column 'x' is not finite at row 3"),
        (["t", "x", "ax"], [(0, 0, 0), (1, 0, 0)], "displacements (x) or accelerations (ax)"),
        (["t", "x"], [(0, 0), (1, "a")], "column 'x' has a value that is not a number"),
    ],
)
def test_bad_motion_files_are_refused(tmp_path, header, rows, says):
    with pytest.raises(ConfigError, match=".*" + "".join("\\" + c if c in "()[]." else c
                                                           for c in says)):  # fmt: skip
        read_motion_csv(_csv(tmp_path / "m.csv", header, rows))


def test_a_run_longer_than_its_series_is_refused(tmp_path):
    path = _csv(tmp_path / "m.csv", ["t", "x"], [(0, 0), (0.5, 0.01), (1.0, 0)])
    case = build_case(CaseOptions(motion_file=path, rows=3, amplitude=0.0))
    assert case.scene.sway and not case.scene.roll and case.scene.motion_samples == 3
    with pytest.raises(ConfigError, match="motion series ends at t = 1 s"):
        run(case.scene, case.params, t_end=2.0)
    with pytest.raises(ConfigError, match="--motion-file replaces the harmonic motion"):
        build_case(CaseOptions(motion_file=path, rows=3, roll_deg=4.0))
    with pytest.raises(ConfigError, match="cannot be read"):
        build_case(CaseOptions(motion_file=str(tmp_path / "none.csv"), rows=3))


def test_steady_rotation_gives_the_rigid_rotation_pressure(tmp_path):
    """A closed tank (0.1 m × 0.1 m, full, 20 rows) spun about its centre at Ω = 6 rad/s
    (θ = Ω t from a file, so θ'' = 0), without gravity, the liquid co-rotating from the
    start: after 0.3 s it stays at rest in the tank (|v| below 10⁻³ Ω R; measured 1.3e-6)
    and its pressure is ρ Ω² |r − p|² / 2 plus a constant, within 0.5 % of that field's
    range (RMS; measured 0.05 %, and 3.1 % with the centrifugal force 10 % short)."""
    from sphjax.config import Block, Params, Scene, Viscosity
    from sphjax.eos import pressure_over_rho0

    omega = 6.0
    t = np.arange(0.0, 0.4 + 1e-9, 0.01)
    path = _csv(tmp_path / "spin.csv", ["t", "roll_deg"], zip(t, np.degrees(omega * t)))
    series = read_motion_csv(path)
    scene = Scene(
        length=0.1,
        height=0.1,
        fluid=(Block(0.0, 0.0, 0.1, 0.1),),
        dx=0.005,
        viscosity=Viscosity.CLEARY,
        roll=True,
        motion_samples=series.values.shape[1],
    )
    params = Params.make(rho0=1000.0, mu=5.0, c_s=8.0, gravity=(0.0, 0.0), pivot=(0.05, 0.05),
                         series=series.coefficients(), series_t0=series.t0,
                         series_dt=series.dt)  # fmt: skip
    s = run(scene, params, t_end=0.3).state
    r2 = np.sum((np.asarray(s.x) - 0.05) ** 2, axis=1)
    p = 1000.0 * np.asarray(pressure_over_rho0(s.delta, params.c_s))
    want = 0.5 * 1000.0 * omega**2 * r2
    err = (p - p.mean()) - (want - want.mean())
    assert np.sqrt(np.mean(err**2)) <= 0.005 * np.ptp(want), (
        np.sqrt(np.mean(err**2)),
        np.ptp(want),
    )
    assert float(jnp.max(jnp.abs(s.v))) <= 1e-3 * omega * 0.07
