"""Stability at the extremes of the paper's range: the frequency ends ω/ω1 = 0.5 and
2.0, a violent amplitude A/L = 0.1, and the resolution limit of eqs. 7-8. Each either runs
sane (finite, every particle in the tank, density in a narrow band, volume kept) or is refused
or detected; never garbage. The float32-over-10⁶-steps and coarse-water cases are scripts:
``python benchmarks/extremes.py``.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.checks import STABILITY_MARGIN, check_run, min_stable_nu
from sphjax.cli import _parser
from sphjax.integrate import _add
from sphjax.kernels import Kernel
from sphjax.sloshing import CaseOptions, build_case, run_case


def _tiny(**kw):
    return scenes.sloshing_tank(length=0.18, depth=0.03, height=0.1, rows=4, **kw)


def _assert_sane(scene, state, peak=0.05):
    x, d = np.asarray(state.x), np.asarray(state.delta)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(state.v)))
    tol = 1e-6
    assert np.all((x[..., 0] >= -tol) & (x[..., 0] <= scene.length + tol))
    assert np.all((x[..., 1] >= -tol) & (x[..., 1] <= scene.height + tol))
    # Volume kept: the liquid volume Σ m/ρ differs from the initial one by −mean δ, which
    # for a still layer is the mean hydrostatic compression g H / (2 c_s²) = 0.125 %
    # (c_s = 20 √(gH)); waves add (v/c_s)² ≲ 0.1 %. Allow 0.5 %.
    assert np.all(np.abs(np.mean(d, axis=-1)) < 0.005)
    # Single particles (corners, splashes) stay far (10×) from the 50 % blow-up band.
    assert np.max(np.abs(d)) < peak


def test_frequency_ends_of_the_sweep_run_sane_in_one_batch():
    """ω/ω1 = 0.5 and 2.0, 3 of their own periods each, as one batch: a blow-up fails."""
    scene, p05 = _tiny(omega_ratio=0.5, amplitude=0.03 * 0.18)  # the paper's A/L = 0.03
    _, p20 = _tiny(omega_ratio=2.0, amplitude=0.03 * 0.18)
    case = run_case(scene, sj.stack_params([p05, p20]), (0.01, 0.09), periods=3, snapshots=1)
    _assert_sane(scene, case.result.state)
    np.testing.assert_allclose(case.t[:, -1], 3 * case.period, rtol=1e-5)
    # Forced far from resonance the response stays small: the elevation at the wall is a
    # fraction of the depth (linear theory: |η| ~ A ω² / (ω1² − ω²) · (k-th mode shape) ≲ H).
    assert np.all(np.abs(case.eta) < 0.5 * 0.03)
    assert np.all(np.ptp(case.eta[:, :, 0], axis=1) > 1e-4)  # and it does respond


def test_violent_amplitude_a_over_l_0_1_runs_three_periods():
    """A/L = 0.1 at resonance for 3 periods: runs sane (a blow-up fails the test)."""
    scene, params = _tiny(omega_ratio=1.0, amplitude=0.018)
    case = run_case(scene, params, (0.0, 0.09), periods=3, snapshots=1)
    _assert_sane(scene, case.result.state, peak=0.1)  # |v| ~ c_s / 8: (v/c)² × a few
    # At resonance with A/L = 0.1 the wave at the wall is large: a run that did not respond
    # would be wrong, not robust.
    assert np.max(case.eta[:, 0]) > 0.3 * 0.03


def _command_case(*options):
    """The tank case exactly as ``sphjax run OPTIONS`` sets it up (kernel, rezoning)."""
    case = build_case(CaseOptions.from_args(_parser().parse_args(["run", *options])))
    return case.scene, case.params, case.rezone_interval


def test_oil_no_slip_at_1_2_runs_three_periods_with_the_default_method():
    """Oil, no-slip, ω/ω1 = 1.2 at H/dx = 3 (eq. 7 violated 14×, hence --allow-unstable)
    with what the command does by default below eq. 7: the Gaussian, rezoning every 0.1 s
    and δ-SPH 0.1. Without the rezoning and δ-SPH this run leaves the density band at
    t ≈ 5.6 s (2.6 periods); a blow-up fails the test."""
    scene, params, rezone = _command_case(
        "--liquid", "oil", "--rows", "3", "--omega-ratio", "1.2", "--allow-unstable"
    )
    assert rezone == 0.1 and scene.density_diffusion
    case = run_case(
        scene,
        params,
        (0.01, 0.05),
        periods=3,
        snapshots=1,
        rezone_interval=rezone,
        allow_unstable=True,
    )
    _assert_sane(scene, case.result.state)
    np.testing.assert_allclose(case.t[-1], 3 * case.period, rtol=1e-5)


def test_water_free_slip_at_the_papers_alpha_min_runs_three_periods():
    """Water, free-slip, artificial viscosity at the paper's α_min = 0.01, at resonance, 3
    periods at H/dx = 3: a blow-up fails the test."""
    scene, params, rezone = _command_case(
        "--liquid",
        "water",
        "--wall",
        "free-slip",
        "--rows",
        "3",
        "--omega-ratio",
        "1.0",
        "--alpha",
        "0.01",
    )
    assert rezone is None  # α = α_min is not below eq. 7's bound
    case = run_case(scene, params, (0.01, 0.05), periods=3, snapshots=1)
    _assert_sane(scene, case.result.state)
    assert np.max(case.eta[:, 0]) > 0.1 * 0.06  # and it sloshes


def test_resolution_limit_of_eq_7_is_sharp():
    """ν 2 % above α_min h c_s / (8 STABILITY_MARGIN) (eq. 7, α_min = 0.01, refused only more
    than a factor 2 below) runs; 2 % below is refused before compute, naming the dx at which
    that ν would be accepted; a lattice at that dx passes."""
    scene, params = _tiny()
    nu_min = float(min_stable_nu(scene, params)) / STABILITY_MARGIN
    rho = float(params.rho0)
    check_run(scene, params.replace(mu=1.02 * nu_min * rho))
    with pytest.raises(sj.ConfigError, match=r"cannot be stable .* Use dx ≤ ([0-9.e-]+) m") as e:
        check_run(scene, params.replace(mu=0.98 * nu_min * rho))
    dx_named = float(re.search(r"Use dx ≤ ([0-9.e-]+) m", str(e.value)).group(1))
    assert dx_named == pytest.approx(0.98 * scene.dx, rel=2e-3)  # ν ∝ dx at fixed c_s
    fine = scene.replace(dx=0.03 / 5)  # a lattice finer than the dx named
    assert fine.dx < dx_named
    check_run(fine, params.replace(mu=0.98 * nu_min * rho))


def test_wendland_needs_its_own_alpha_min():
    """Wendland C2 is refused where the Gaussian is accepted: its measured α_min is 0.05."""
    scene, params = _tiny()
    mu = 1.02 * float(min_stable_nu(scene, params)) / STABILITY_MARGIN * float(params.rho0)
    check_run(scene, params.replace(mu=mu))
    with pytest.raises(sj.ConfigError, match=r"α = 0.05 \(wendland-c2\)"):
        check_run(scene.replace(kernel=Kernel.WENDLAND_C2), params.replace(mu=mu))


def test_float32_time_stays_exact_over_a_million_steps():
    """t is summed with compensation: after 10⁶ float32 steps of a Δt that float32 cannot
    represent exactly, t is the float32 rounding of 10⁶ Δt (|error| ≤ 1 ulp), where a plain
    sum is off by ~1e-3 relative (a phase error of the forcing of 0.1 % of a period per
    period at the end)."""
    dt = jnp.float32(1.0e-4 / 3.0)
    n = 1_000_000

    def body(c, _):
        t, e, plain = c
        t, e = _add(t, e, dt)
        return (t, e, plain + dt), None

    z = jnp.float32(0.0)
    (t, _, plain), _ = jax.lax.scan(body, (z, z, z), None, length=n)
    exact = n * np.float64(dt)
    assert abs(float(t) - exact) <= np.spacing(np.float32(exact))
    assert abs(float(plain) - exact) / exact > 1e-5  # what the compensation buys
