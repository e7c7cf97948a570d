"""Stability at the extremes of the paper's range (issue 5): the frequency ends ω/ω1 = 0.5 and
2.0, a violent amplitude A/L = 0.1, and the resolution limit of eqs. 7-8. Each either runs
sane (finite, every particle in the tank, density in a narrow band, volume kept) or is refused
or detected; never garbage. The float32-over-10⁶-steps and coarse-water cases are scripts:
``python benchmarks/extremes.py``.
"""

import re

import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.checks import check_run, min_stable_nu
from sphjax.sloshing import run_case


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
    """ω/ω1 = 0.5 and 2.0, 1.5 of their own periods each, as one batch."""
    scene, p05 = _tiny(omega_ratio=0.5, amplitude=0.03 * 0.18)  # the paper's A/L = 0.03
    _, p20 = _tiny(omega_ratio=2.0, amplitude=0.03 * 0.18)
    case = run_case(scene, sj.stack_params([p05, p20]), (0.01, 0.09), periods=1.5, snapshots=1)
    _assert_sane(scene, case.result.state)
    np.testing.assert_allclose(case.t[:, -1], 1.5 * case.period, rtol=1e-5)
    # Forced far from resonance the response stays small: the elevation at the wall is a
    # fraction of the depth (linear theory: |η| ~ A ω² / (ω1² − ω²) · (k-th mode shape) ≲ H).
    assert np.all(np.abs(case.eta) < 0.5 * 0.03)
    assert np.all(np.ptp(case.eta[:, :, 0], axis=1) > 1e-4)  # and it does respond


def test_violent_amplitude_a_over_l_0_1_is_sane_or_detected():
    scene, params = _tiny(omega_ratio=1.0, amplitude=0.018)  # A/L = 0.1 at resonance
    try:
        case = run_case(scene, params, (0.0, 0.09), periods=1.5, snapshots=1)
    except sj.SimulationError as e:  # detected, with what ran before kept
        assert "blow-up" in str(e) and e.case is not None
        return
    _assert_sane(scene, case.result.state, peak=0.1)  # |v| ~ c_s / 8: (v/c)² × a few
    # At resonance with A/L = 0.1 the wave at the wall is large: a run that did not respond
    # would be wrong, not robust.
    assert np.max(case.eta[:, 0]) > 0.3 * 0.03


def test_resolution_limit_of_eq_7_is_sharp():
    """ν 2 % above α_min h c_s / 8 (eq. 7, α_min = 0.01) runs; 2 % below is refused before
    compute, naming the dx at which that ν would be stable; a lattice at that dx passes."""
    scene, params = _tiny()
    nu_min = float(min_stable_nu(scene, params))
    rho = float(params.rho0)
    check_run(scene, params.replace(mu=1.02 * nu_min * rho))
    with pytest.raises(sj.ConfigError, match=r"cannot be stable .* Use dx ≤ ([0-9.e-]+) m") as e:
        check_run(scene, params.replace(mu=0.98 * nu_min * rho))
    dx_named = float(re.search(r"Use dx ≤ ([0-9.e-]+) m", str(e.value)).group(1))
    assert dx_named == pytest.approx(0.98 * scene.dx, rel=2e-3)  # ν ∝ dx at fixed c_s
    fine = scene.replace(dx=0.03 / 5)  # a lattice finer than the dx named
    assert fine.dx < dx_named
    check_run(fine, params.replace(mu=0.98 * nu_min * rho))


def test_float32_time_stays_exact_over_a_million_steps():
    """t is summed with compensation: after 10⁶ float32 steps of a Δt that float32 cannot
    represent exactly, t is the float32 rounding of 10⁶ Δt (|error| ≤ 1 ulp), where a plain
    sum is off by ~1e-3 relative (a phase error of the forcing of 0.1 % of a period per
    period at the end)."""
    import jax
    import jax.numpy as jnp

    from sphjax.integrate import _add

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
