"""The tank on a 1-DOF structure (sphjax.structure): a tuned liquid damper.

- with the liquid uncoupled (μ = 0), the bare oscillator's forced response from rest, against
  its closed form;
- a tank filled to its lid moves as a rigid mass: the structure's free vibration at
  √(k / (M + m_l));
- the liquid's load, read from the step's rates, is the walls' force on the liquid (the
  ghost pairs' sum);
- at small amplitude, the coupled free vibration's two frequencies against linear potential
  theory and its equivalent tuned-mass damper;
- the structure's parameters differentiate: the gradient against central differences;
- the energy of structure and liquid together closes per period.

Each coupling test was checked to fail with the liquid's load on the structure dropped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import curve_fit

from sphjax import initial_state, scenes
from sphjax.cli import main
from sphjax.config import ConfigError, Kernel
from sphjax.driver import run
from sphjax.energy import energy_terms
from sphjax.forces import rates_and_bands
from sphjax.grad import Objective, central_difference
from sphjax.io import read_result
from sphjax.loads import wall_loads
from sphjax.motion import structure_force
from sphjax.structure import bind, liquid_force, structure_energy
from sphjax.sweep import sweep_params
from sphjax.theory import coupled_frequencies, omega1

G = 9.81


def _displaced(scene, params, x0):
    s = initial_state(scene, params)
    return dataclasses.replace(s, structure=jnp.asarray([x0, 0.0, 0.0], s.x.dtype))


def _crossing_frequency(t, x):
    """The mean angular frequency of the upward zero crossings of x(t)."""
    i = np.where((x[:-1] < 0) & (x[1:] >= 0))[0]
    tc = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    return 2 * math.pi / np.mean(np.diff(tc))


@pytest.mark.parametrize("drive", ["force", "ground"])
def test_bare_structure_is_the_damped_oscillator(drive):
    """μ = 0: the structure ignores the liquid. Pushed by F0/M sin(ωt) from rest (ω = 0.8
    ω_s, ζ_s = 5 %), or standing on ground swayed as A sin(ωt) with A ω² = F0/M (the same
    equation for X, X'' + 2ζ_s ω_s X' + ω_s² X = −x_g''), its X(t) is the closed form,
    particular plus transient; velocity Verlet's error at the run's Δt is 1e-7 of the peak
    (bound 1e-5)."""
    ws, z, f0 = 2 * math.pi, 0.05, 0.2
    w = 0.8 * ws
    kw = dict(structure_force=f0) if drive == "force" else dict(amplitude=f0 / w**2)
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.2, depth=0.04, height=0.1, rows=6, **{"amplitude": 0.0, **kw}, omega=w,
            structure=True, structure_omega=ws, structure_damping=z, dtype=jnp.float64,
        )  # fmt: skip
        res = run(scene, params, t_end=1.0, record_every=50)
    x, t = np.asarray(res.records["structure"])[:, 0], np.asarray(res.records["t"])
    wd = ws * math.sqrt(1 - z * z)
    den = (ws**2 - w**2) ** 2 + (2 * z * ws * w) ** 2
    a, b = f0 * (ws**2 - w**2) / den, -f0 * 2 * z * ws * w / den  # a sin + b cos
    c1, c2 = -b, (z * ws * (-b) - a * w) / wd  # X(0) = X'(0) = 0
    exact = a * np.sin(w * t) + b * np.cos(w * t)
    exact += np.exp(-z * ws * t) * (c1 * np.cos(wd * t) + c2 * np.sin(wd * t))
    assert np.max(np.abs(exact)) > 5e-3
    assert np.max(np.abs(x - exact)) <= 1e-5 * np.max(np.abs(exact))


def _burst(t):
    """x_g(t) [m]: an earthquake-like burst of two tones under a sin² envelope over 1.5 s,
    at rest with zero velocity at t = 0."""
    env = np.sin(np.pi * t / 1.5) ** 2
    return env * (0.004 * np.sin(2 * np.pi * 1.3 * t) + 0.0015 * np.sin(2 * np.pi * 2.7 * t))


def test_bare_structure_follows_a_ground_record(tmp_path):
    """μ = 0 on ground moved by a record (the burst above sampled at 100 Hz and written as
    the CSV that ``--ground-motion`` reads, through :func:`sphjax.damper.ground_motion`):
    X'' + 2ζ_s ω_s X' + ω_s² X = −x_g''(t), x_g the natural cubic spline through the samples
    (scipy's, the same spline), integrated by scipy (DOP853, rtol 1e-11) from rest. Within
    1e-5 of the peak over 1.5 s (measured 7.4e-7); without the ground's acceleration in the
    structure's equation it is off by the whole response."""
    from scipy.integrate import solve_ivp
    from scipy.interpolate import CubicSpline

    from sphjax.damper import ground_motion

    ts = np.round(np.arange(0.0, 1.6001, 0.01), 10)
    path = tmp_path / "quake.csv"
    np.savetxt(path, np.stack([ts, _burst(ts)], axis=1), delimiter=",", header="t,x",
               comments="")  # fmt: skip
    ws, z = 2 * math.pi * 1.5, 0.05
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.2, depth=0.04, height=0.1, rows=6, amplitude=0.0, omega=ws,
            structure=True, structure_omega=ws, structure_damping=z, dtype=jnp.float64,
        )  # fmt: skip
        scene, params = ground_motion(scene, params, str(path))
        res = run(scene, params, t_end=1.5, record_every=50)
    x, t = np.asarray(res.records["structure"])[:, 0], np.asarray(res.records["t"])
    acc = CubicSpline(ts, _burst(ts), bc_type="natural").derivative(2)
    rhs = lambda tt, y: [y[1], -acc(tt) - 2 * z * ws * y[1] - ws**2 * y[0]]
    ref = solve_ivp(rhs, (0.0, 1.5), [0.0, 0.0], method="DOP853", t_eval=t, rtol=1e-11,
                    atol=1e-14).y[0]  # fmt: skip
    assert np.max(np.abs(ref)) > 2e-3
    assert np.max(np.abs(x - ref)) <= 1e-5 * np.max(np.abs(ref)), np.max(np.abs(x - ref))


def test_liquid_filling_its_tank_moves_as_a_rigid_mass():
    """A closed tank filled to its lid (no free surface) on a structure at 2 Hz, μ = 0.4,
    released from X = 1 mm: it vibrates at ω_s / √(1 + μ) = 0.8452 ω_s (measured 0.8451;
    bound 0.3 %). Without the liquid's load it would stay at ω_s."""
    ws, mu = 2 * math.pi * 2.0, 0.4
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.1, depth=0.04, height=0.04, rows=6, amplitude=0.0, omega=1.0,
            structure=True, structure_omega=ws, mass_ratio=mu, dtype=jnp.float64,
        )  # fmt: skip
        res = run(scene, params, t_end=1.5, record_every=10,
                  state=_displaced(scene, params, 1e-3))  # fmt: skip
    x, t = np.asarray(res.records["structure"])[:, 0], np.asarray(res.records["t"])
    ratio = _crossing_frequency(t, x) / ws
    assert abs(ratio - 1 / math.sqrt(1 + mu)) <= 3e-3 * ratio, ratio


def test_liquid_load_from_the_rates_is_the_walls_force():
    """F_l / m_l = −⟨a_x − f_x⟩ over the particles (the fluid pairs cancel) equals the ghost
    pairs' force on the liquid, −F_w,x / m_l (sphjax.loads.wall_loads), at the same state of
    a sloshing tank on a moving structure, to round-off (float64: 1e-9 of the force)."""
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.2, depth=0.04, height=0.1, rows=8, amplitude=0.005, omega_ratio=1.0,
            structure=True, mass_ratio=0.05, structure_damping=0.02, dtype=jnp.float64,
        )  # fmt: skip
        res = run(scene, params, t_end=0.5, record_every=50)
        s, nb = res.state, res.neighbours
        p = bind(scene, params, s.structure)
        a, _, _ = rates_and_bands(scene, p, s.x, s.v, s.delta, s.t, nb)
        mine = float(liquid_force(scene, p, s.t, a))
        f, _ = wall_loads(scene, p, s.x, s.v, s.delta, s.t, nb)
        theirs = -float(f[0]) / (float(params.rho0) * scene.volume * s.n)
    assert abs(theirs) > 0.01, theirs  # the liquid sloshes: a load of 0.01 m/s² at least
    assert abs(mine - theirs) <= 1e-9 * max(1.0, abs(theirs)), (mine, theirs)


def _fit_two_modes(t, x, guesses):
    """(ω_a, ω_b, relative residual) of x(t) fitted by two decaying cosines."""

    def model(t, a1, s1, w1, p1, a2, s2, w2, p2):
        return a1 * np.exp(-s1 * t) * np.cos(w1 * t + p1) + a2 * np.exp(-s2 * t) * np.cos(
            w2 * t + p2
        )

    amp = np.max(np.abs(x))
    p0 = [amp / 2, 0.1, guesses[0], 0.0, amp / 2, 0.1, guesses[1], 0.0]
    popt, _ = curve_fit(model, t, x, p0=p0, maxfev=20000)
    resid = np.std(x - model(t, *popt)) / np.std(x)
    return min(popt[2], popt[6]), max(popt[2], popt[6]), resid


def test_coupled_frequencies_match_linear_theory():
    """The tank (0.2 m × 0.04 m, 8 rows, ν = 6e-5 m²/s) on a structure tuned to its first
    mode, μ = 5 %, released from X = 1 % of H: X(t) over 8 first-mode periods is two decaying
    modes, fitted to 1 % of its spread. Their frequencies against linear potential theory
    (ω_s² = ω² (1 + μ κ(ω)): 0.9067 and 1.0949 ω1) and the equivalent tuned-mass damper
    (0.9068, 1.0951): measured 0.9015 and 1.0894 ω1 (−0.6 %, −0.5 %, the SPH tank's own
    first-mode error at 8 rows); bound 1.5 %. With the liquid's load dropped X is one mode at
    ω_s and the fit fails its residual."""
    length, depth = 0.2, 0.04
    w1 = omega1(length, depth)
    scene, params = scenes.sloshing_tank(
        length=length, depth=depth, height=0.1, rows=8, amplitude=0.0, omega=w1, mu=0.06,
        rho0=1000.0, structure=True, mass_ratio=0.05,
    )  # fmt: skip
    res = run(scene, params, t_end=8 * 2 * math.pi / w1, record_every=20,
              state=_displaced(scene, params, 0.01 * depth))  # fmt: skip
    x, t = np.asarray(res.records["structure"])[:, 0], np.asarray(res.records["t"])
    theory = coupled_frequencies(length, depth, w1, 0.05)
    tmd = coupled_frequencies(length, depth, w1, 0.05, modes=1)
    lo, hi, resid = _fit_two_modes(t, x, theory)
    assert resid <= 0.03, resid
    for got, want in ((lo, theory[0]), (hi, theory[1]), (lo, tmd[0]), (hi, tmd[1])):
        assert abs(got - want) <= 0.015 * want, (got / w1, want / w1)


def test_gradient_in_the_structure_parameters_matches_central_differences():
    """d(loss)/dω_s and d(loss)/dμ of the structure's mean square displacement over 1000
    steps of a forced tank (Wendland C2, float64) against 4-point central differences:
    relative error ≤ 1e-5."""
    with jax.enable_x64(True):
        scene, params = scenes.sloshing_tank(
            length=0.18, depth=0.03, height=0.1, rows=5, kernel=Kernel.WENDLAND_C2,
            amplitude=0.0, omega_ratio=1.0, structure=True, mass_ratio=0.1,
            structure_force=0.5, structure_damping=0.02, dtype=jnp.float64,
        )  # fmt: skip

        def observe(scene, params, state):
            return {"x": state.structure[0] * 1e3}

        names = ("structure_omega", "mass_ratio")
        ob = Objective(
            scene, params, lambda r: jnp.mean(r["x"] ** 2), names=names, n_steps=1000,
            observe=observe, record_every=10,
        )  # fmt: skip
        _, g = ob.forward_grad()
        at = {n: float(getattr(params, n)) for n in names}
        for n in names:
            fd = central_difference(lambda v, n=n: ob.value({**at, n: v}), at[n], 1e-4 * at[n])
            assert abs(g[n]) * at[n] > 1e-3, (n, g)
            assert abs(g[n] - fd) <= 1e-5 * abs(fd), (n, g[n], fd)


@dataclasses.dataclass(frozen=True)
class SystemEnergy:
    """What the coupled system's energy budget needs: the liquid's budget terms, its momentum
    Σ v_x and height Σ y (for its laboratory energy), and the structure's state."""

    needs_neighbours = True

    def __call__(self, scene, params, s, nb):
        out = energy_terms(scene, params, s.x, s.v, s.delta, s.t, nb)
        out["vx"], out["y"] = jnp.sum(s.v[:, 0]), jnp.sum(s.x[:, 1])
        out["force"] = structure_force(scene, params, s.t)
        return out


def test_energy_of_structure_and_liquid_closes_per_period():
    """A structure (ζ_s = 2 %, μ = 5 %) pushed at ω1 by F0/M sin(ωt) carries the sloshing
    tank (8 rows, Wendland C2, ν = 5e-4 m²/s). Over each period the energy of structure and
    liquid in the laboratory, ½ M X'² + ½ k X² + ½ m Σ |v + X'|² + m g Σ y + E_elastic,
    changes by the force's work ∫ F X' less the structure's damping ∫ c X'² and the liquid's
    dissipation ∫ D. Measured: 0.3, 0.8, 1.3 % of the force's work in periods 2-4 (the
    liquid's own budget, against the tank's work on it, 1.3-2.0 %); bound 2 %. Dropping the
    liquid's load on the structure leaves the liquid's energy unpaid: 30 % in period 2."""
    length, depth = 0.2, 0.04
    scene, params = scenes.sloshing_tank(
        length=length, depth=depth, height=0.1, rows=8, amplitude=0.0, omega_ratio=1.0,
        kernel=Kernel.WENDLAND_C2, mu=0.5, rho0=1000.0, structure=True, mass_ratio=0.05,
        structure_damping=0.02, structure_force=0.05,
    )  # fmt: skip
    period = 2 * math.pi / float(params.omega)
    res = run(scene, params, t_end=4 * period, record_every=10, observe=SystemEnergy())
    r = {k: np.asarray(v, np.float64) for k, v in res.records.items()}
    t = r["t"]
    m = float(params.rho0) * scene.volume
    m_l = m * res.state.n
    big_m = m_l / float(params.mass_ratio)
    ws, z = float(params.structure_omega), float(params.structure_damping)
    x, u = r["structure"][:, 0], r["structure"][:, 1]
    e_s = sum(structure_energy(params, r["structure"], m_l))
    np.testing.assert_allclose(e_s, 0.5 * big_m * (u**2 + (ws * x) ** 2), rtol=1e-5)
    e_l = r["kinetic"] + r["elastic"] + m * u * r["vx"] + 0.5 * m_l * u**2 + m * G * r["y"]
    power_in = big_m * r["force"] * u
    loss = 2 * z * ws * big_m * u**2 + r["D_physical"]
    trap = lambda f, i: np.trapezoid(f[i], t[i])
    for k in range(1, 4):
        i = (t >= k * period - 1e-9) & (t <= (k + 1) * period + 1e-9)
        j = np.flatnonzero(i)
        change = (e_s + e_l)[j[-1]] - (e_s + e_l)[j[0]]
        work = trap(power_in, i)
        closure = (change - work + trap(loss, i)) / abs(work)
        assert abs(closure) <= 0.02, (k, closure, change, work)


def test_structure_options_are_checked():
    with pytest.raises(ConfigError, match="mass_ratio=0.6 must be finite and in"):
        scenes.sloshing_tank(structure=True, mass_ratio=0.6)
    with pytest.raises(ConfigError, match="structure_omega=0 must be finite and > 0"):
        scenes.sloshing_tank(structure=True, structure_omega=0.0)
    with pytest.raises(ConfigError, match="horizontally: drop heave and roll"):
        scenes.sloshing_tank(structure=True, roll=0.05)


CLI_TANK = ["--length", "0.12", "--depth", "0.03", "--tank-height", "0.1", "--rows", "3",
            "--probes", "0.01,0.06"]  # fmt: skip


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--tuning", "1.1"], "--tuning describe the structure under the tank: give its mass"),
        (["--mass-ratio", "0.7"], "--mass-ratio 0.7 must be in .0, 0.5.: the structure feels"),
        (["--mass-ratio", "0.02", "--tuning", "1", "--structure-frequency", "0.8"],
         "give --structure-frequency or --tuning, not both"),
        (["--mass-ratio", "0.02", "--structure-damping", "-0.1"], "--structure-damping -0.1"),
        (["--mass-ratio", "0.02", "--tuning", "0"], "--tuning 0 must be > 0"),
        (["--mass-ratio", "0.02", "--roll-deg", "2"], "drop heave and roll, or the structure"),
        (["--mass-ratio", "0.02", "--ground-motion", "G", "--amplitude", "0.01"],
         "--ground-motion is the ground's motion: leave out --amplitude"),
        (["--mass-ratio", "0.02", "--ground-motion", "GY"], "give the column x .or ax. only"),
    ],
)  # fmt: skip
def test_structure_options_are_refused_before_compute(tmp_path, capsys, argv, message):
    (tmp_path / "G").write_text("t,ax\n0,0\n1,0.1\n2,0\n")
    (tmp_path / "GY").write_text("t,x,y\n0,0,0\n1,0.001,0.001\n2,0,0\n")
    argv = [a if a not in ("G", "GY") else str(tmp_path / a) for a in argv]
    assert main(["run", *CLI_TANK, *argv, "--output", str(tmp_path / "x.h5")]) == 2
    assert re.search(message, capsys.readouterr().err), message


def test_a_run_on_a_structure_records_and_draws_it(tmp_path, capsys):
    """``sphjax run --mass-ratio 0.05 --structure-force 0.5``: the structure's X, X', X''
    and the tank's absolute acceleration are in the HDF5 and the summary (with the dynamic
    amplification, between the static 1 and the bare structure's 1/(2ζ) = 25 at ω = ω_s);
    the loads figure gets the structure's panel; ``animate`` draws the tank where the
    structure carries it."""
    out = tmp_path / "s.h5"
    argv = ["run", *CLI_TANK, "--mass-ratio", "0.05", "--structure-force", "0.5",
            "--structure-damping", "0.02", "--omega-ratio", "1", "--periods", "2",
            "--output", str(out), "--json"]  # fmt: skip
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)["structure"]
    assert s["mass_ratio"] == pytest.approx(0.05) and s["tuning"] == pytest.approx(1.0)
    assert 1.0 < s["amplification"] < 25.0, s
    rec = read_result(out)["records"]
    x = np.asarray(rec["structure"])
    assert x.shape == (len(rec["t"]), 4)
    assert s["displacement"]["max"] == pytest.approx(np.max(np.abs(x[:, 0])), rel=1e-6)
    np.testing.assert_allclose(x[:, 3], x[:, 2], atol=1e-6)  # no ground motion: a = X''
    assert (tmp_path / "s-loads.png").stat().st_size > 0
    assert main(["animate", str(out)]) == 0
    assert (tmp_path / "s-vorticity.gif").stat().st_size > 0


def test_a_sweep_with_and_without_the_damper(tmp_path, capsys):
    """``sphjax sweep --omega-ratios 1,1 --mass-ratios 0.05,0 --steady-periods 1``: the
    structure with its damper and bare, in one batch, the statistics over the last period
    (more than the run has are refused); at ω = ω_s = ω1 the damper lowers the structure's peak
    and adds damping (ζ_added > 0), the bare structure has none (NaN); the structure's
    response figure is written."""
    out = tmp_path / "w.h5"
    argv = ["sweep", *CLI_TANK, "--omega-ratios", "1,1", "--mass-ratios", "0.05,0",
            "--structure-force", "0.5", "--structure-damping", "0.02", "--periods", "2",
            "--records-per-period", "20", "--devices", "1", "--output", str(out),
            "--json"]  # fmt: skip
    assert main([*argv, "--steady-periods", "3"]) == 2
    assert "steady_periods=3 must be a whole number of periods in [1, periods=2]" in (
        capsys.readouterr().err
    )
    assert main([*argv, "--steady-periods", "1"]) == 0
    damped, bare = (m["loads"] for m in json.loads(capsys.readouterr().out)["members"])
    assert 0 < damped["structure_x"] < bare["structure_x"], (damped, bare)
    assert damped["zeta_added"] > 0 and math.isnan(bare["zeta_added"])
    assert (tmp_path / "w-structure.png").stat().st_size > 0
    scene, params = scenes.sloshing_tank(length=0.12, depth=0.03, height=0.1, rows=3,
                                         structure=True, mass_ratio=0.02)  # fmt: skip
    batch = sweep_params(scene, params, (1.0, 1.0), tunings=(0.9, 1.1), mass_ratios=(0.02, 0))
    np.testing.assert_allclose(np.asarray(batch.structure_omega) * (0.9, 1.1), omega1(0.12, 0.03),
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(np.asarray(batch.mass_ratio), (0.02, 0.0))
    with pytest.raises(ConfigError, match="tunings: the tank is not on a structure"):
        sweep_params(*scenes.sloshing_tank(rows=3), (1.0,), tunings=(1.0,))
