"""Viscous channel flows against the series solutions of Morris, Fox & Zhu (1997).

J.P. Morris, P.J. Fox & Y. Zhu (1997), "Modeling low Reynolds number incompressible flows
using SPH", J. Comput. Phys. 136, 214-226, §5: a channel of width L = 1 mm, periodic in x,
between plates at y = 0 and y = L, fluid with ν = 1e-6 m²/s, started from rest.

- Poiseuille: body force F = 1e-4 m/s² along x, both plates still,
      v(y, t) = F/(2ν) y(L − y)
                − Σ_{n≥0} 4FL²/(νπ³(2n+1)³) sin((2n+1)πy/L) exp(−(2n+1)²π²νt/L²),
  steady maximum u_max = FL²/(8ν) = 1.25e-5 m/s.
- Couette: top plate moving at U = 2.5e-5 m/s from t = 0,
      v(y, t) = U y/L + Σ_{n≥1} 2U(−1)^n/(nπ) sin(nπy/L) exp(−νn²π²t/L²).

Profiles are recorded at t = 0.0225, 0.045 and 0.1125 s (Morris's times) and at
t = 35 × 0.0225 = 0.7875 s, where the slowest Poiseuille mode has decayed to 4e-4 u_max
("steady"; the series at that time is used, so nothing is neglected). The error is
max over particles |u − u_exact(y, t)| / u_ref, u_ref the steady maximum (u_max or U).

What the measurements show (20 rows across, h = 1.33 dx unless stated):

- Cleary's term (paper eq. 2, 8ν (v·r) r/r²) has a lattice-sum error on a square lattice: for
  a shear flow the discrete sum gives 0.932 ν at h = 1.33 dx with ε = 0.01 (0.938 with
  ε → 0), 0.988 at 2 dx, 0.995 at 2.5 dx. Its angular weight (x y / r)² is not a smooth
  function at r = 0, so the error falls only algebraically, ~ (dx/h)⁴. The ε h² of the
  denominator takes a further ≈ 0.9 % at every h with ε = 0.01. A steady Poiseuille profile
  through Cleary's term at 1.33 dx therefore runs ≈ 7 % fast: a fact pinned below.
- Takeda's ghost velocity (−v_t, antisymmetric about the wall) leaves a small effective slip
  for a curved profile (its image has the wrong curvature), ≈ 0.085 h/L of u_max at the
  centreline; it is exact for a linear (Couette) profile.
- The paper's ghost velocity (zero tangential velocity) is not an exact no-slip for the
  velocity profile: it acts as a wall displaced outwards (an effective slip), 14-20 %
  errors in steady Poiseuille flow.
- Within 2 % through Cleary's term: h = 2.5 dx, 24 rows, Takeda ghosts and ε = 1e-3
  (ε only keeps 1/(r² + εh²) finite at r → 0, which a channel lattice never reaches). The
  measured errors there are ≤ 1.4 %; Morris's form at the paper's h = 1.33 dx gives ≤ 1.5 %.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import scenes
from sphjax.config import Viscosity, WallCondition
from sphjax.driver import run
from sphjax.equations import Fields, pair_sums
from sphjax.integrate import stable_dt

WIDTH = 1e-3  # L [m]
NU = 1e-6  # [m²/s]
FORCE = 1e-4  # [m/s²]
U_WALL = 2.5e-5  # [m/s]
U_POISEUILLE = FORCE * WIDTH**2 / (8.0 * NU)  # steady centreline speed [m/s]

RECORD_DT = 0.0225  # [s], Morris et al.'s first time; all record times are multiples of it
N_RECORDS = 35  # to 0.7875 s
TRANSIENT_TIMES = (0.0225, 0.045, 0.1125)
STEADY_TIME = N_RECORDS * RECORD_DT
TIMES = (*TRANSIENT_TIMES, STEADY_TIME)
TOLERANCE = 0.02  # of the steady maximum speed


# ---- series solutions (Morris, Fox & Zhu 1997, §5) ----------------------------------------
def poiseuille_exact(y, t, L=WIDTH, nu=NU, F=FORCE, n_terms=200):
    y = np.asarray(y, dtype=np.float64)[..., None]
    k = 2.0 * np.arange(n_terms) + 1.0
    series = (
        4.0
        * F
        * L**2
        / (nu * math.pi**3 * k**3)
        * np.sin(k * math.pi * y / L)
        * np.exp(-(k**2) * math.pi**2 * nu * t / L**2)
    )
    return F / (2.0 * nu) * y[..., 0] * (L - y[..., 0]) - series.sum(-1)


def couette_exact(y, t, L=WIDTH, nu=NU, U=U_WALL, n_terms=400):
    y = np.asarray(y, dtype=np.float64)[..., None]
    n = np.arange(1, n_terms + 1, dtype=np.float64)
    series = (
        2.0
        * U
        * (-1.0) ** n
        / (n * math.pi)
        * np.sin(n * math.pi * y / L)
        * np.exp(-nu * n**2 * math.pi**2 * t / L**2)
    )
    return U * y[..., 0] / L + series.sum(-1)


EXACT = {"poiseuille": poiseuille_exact, "couette": couette_exact}
U_REF = {"poiseuille": U_POISEUILLE, "couette": U_WALL}


def test_series_solutions_limits():
    """The series start from rest and tend to the parabola / the line (checks the helpers)."""
    y = np.linspace(0.0, WIDTH, 41)[1:-1]
    assert np.max(np.abs(poiseuille_exact(y, 0.0))) < 1e-3 * U_POISEUILLE
    inner = y < 0.9 * WIDTH  # the truncated series converges slowly at the jump y = L
    assert np.max(np.abs(couette_exact(y[inner], 0.0))) < 5e-3 * U_WALL
    steady = FORCE / (2 * NU) * y * (WIDTH - y)
    np.testing.assert_allclose(poiseuille_exact(y, 10.0), steady, atol=1e-9 * U_POISEUILLE)
    np.testing.assert_allclose(couette_exact(y, 10.0), U_WALL * y / WIDTH, atol=1e-9 * U_WALL)
    # "steady" record: the slowest mode is down to < 5e-4 of the maximum
    assert np.max(np.abs(poiseuille_exact(y, STEADY_TIME) - steady)) < 5e-4 * U_POISEUILLE


# ---- runs ---------------------------------------------------------------------------------
class Config(NamedTuple):
    viscosity: Viscosity
    wall_condition: WallCondition
    h_factor: float
    rows: int
    eps: float


# Cleary's term, resolved well enough for 2 %: wide kernel, more rows, Takeda ghosts, small ε.
CLEARY_2PCT = Config(Viscosity.CLEARY, WallCondition.NO_SLIP_TAKEDA, 2.5, 24, 1e-3)
# Morris's form at the paper's kernel width and ε.
MORRIS_PAPER_H = Config(Viscosity.MORRIS, WallCondition.NO_SLIP_TAKEDA, 1.33, 20, 0.01)
# Cleary's term at the paper's kernel width and ε, with Takeda ghosts / the paper's ghosts.
CLEARY_PAPER_H = Config(Viscosity.CLEARY, WallCondition.NO_SLIP_TAKEDA, 1.33, 20, 0.01)
CLEARY_PAPER_WALL = Config(Viscosity.CLEARY, WallCondition.NO_SLIP, 1.33, 20, 0.01)


def _profile(scene, params, state):
    return {"y": state.x[:, 1], "u": state.v[:, 0]}


@functools.cache
def channel_run(flow: str, cfg: Config):
    """One run from rest with a record every RECORD_DT: (t [R], y [R, n], u [R, n], scene).

    Poiseuille and Couette of one config share the scene, hence one compilation."""
    factory = {"poiseuille": scenes.poiseuille, "couette": scenes.couette}[flow]
    scene, params = factory(
        rows=cfg.rows,
        viscosity=cfg.viscosity,
        wall_condition=cfg.wall_condition,
        h_factor=cfg.h_factor,
        eps=cfg.eps,
    )
    per_record = math.ceil(RECORD_DT / float(stable_dt(scene, params)))
    n_steps = per_record * N_RECORDS
    res = run(
        scene,
        params,
        dt=RECORD_DT / per_record,
        n_steps=n_steps,
        observe=_profile,
        record_every=per_record,
        chunk_steps=n_steps,  # one chunk: one compilation
    )
    rec = res.records
    return np.asarray(rec["t"]), np.asarray(rec["y"]), np.asarray(rec["u"]), scene


def profile_at(flow: str, cfg: Config, t: float):
    """(t_record, y, u, u_exact) of the record at time t."""
    ts, ys, us, _ = channel_run(flow, cfg)
    i = round(t / RECORD_DT) - 1
    assert abs(ts[i] - t) < 1e-2 * RECORD_DT, (ts[i], t)  # float32 sum of the steps
    return ts[i], ys[i], us[i], EXACT[flow](ys[i], ts[i])


def rel_error(flow: str, cfg: Config, t: float) -> float:
    """max |u − u_exact| / u_ref over the particles at time t."""
    _, _, u, ue = profile_at(flow, cfg, t)
    return float(np.max(np.abs(u - ue)) / U_REF[flow])


CASES = [(flow, t) for flow in ("poiseuille", "couette") for t in TIMES]
IDS = [f"{flow}-t{t:g}" for flow, t in CASES]


@pytest.mark.parametrize(("flow", "t"), CASES, ids=IDS)
def test_cleary_term_matches_series(flow, t):
    """Cleary's term (eq. 2) within 2 % of u_ref, transient and steady, at h = 2.5 dx,
    24 rows, Takeda ghosts, ε = 1e-3 (measured ≤ 1.40 %: Couette at 0.0225 s, where the
    wall layer √(νt) is 3.6 dx; Poiseuille steady 1.37 %)."""
    err = rel_error(flow, CLEARY_2PCT, t)
    assert err <= TOLERANCE, f"{flow} t={t}: max error {100 * err:.2f} % of u_ref"


@pytest.mark.parametrize(("flow", "t"), CASES, ids=IDS)
def test_morris_form_matches_series_at_paper_h(flow, t):
    """Morris et al.'s viscous form at the paper's h = 1.33 dx, 20 rows, ε = 0.01, Takeda
    ghosts, within 2 % (measured ≤ 1.44 %: Poiseuille steady, 0.9 % of it the ε bias)."""
    err = rel_error(flow, MORRIS_PAPER_H, t)
    assert err <= TOLERANCE, f"{flow} t={t}: max error {100 * err:.2f} % of u_ref"


# ---- the Cleary lattice deficit -----------------------------------------------------------
def shear_lattice_sum(viscosity: Viscosity, h_factor: float, eps: float) -> float:
    """ν_eff/ν of the library's viscous pair sum for u = y²/2 (∇²u = 1) on a square lattice.

    One target particle at the origin, its lattice neighbours within the support; pressure
    zero. The exact operator gives dv_x/dt = ν."""
    with jax.enable_x64(True):
        scene, params = scenes.poiseuille(
            rows=20, viscosity=viscosity, h_factor=h_factor, eps=eps, dtype=jnp.float64
        )
        dx = scene.dx
        m = math.ceil(scene.support / dx)
        gx, gy = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1))
        keep = (gx**2 + gy**2) > 0
        xb, yb = gx[keep][None] * dx, gy[keep][None] * dx
        zb, za = np.zeros_like(xb), np.zeros((1, 1))
        a = Fields(x=za, y=za, u=za, v=za, pterm=za, inv=za + 1.0, delta=za)
        b = Fields(x=xb, y=yb, u=0.5 * yb**2, v=zb, pterm=zb, inv=zb + 1.0, delta=zb)
        a, b = (Fields(*(jnp.asarray(f, jnp.float64) for f in fs)) for fs in (a, b))
        ax, _, _ = pair_sums(scene, params, a, b)
        nu = float(params.mu / params.rho0)
        return float(ax[0]) / nu


@pytest.mark.parametrize(
    ("viscosity", "h_factor", "eps", "expected"),
    [
        (Viscosity.CLEARY, 1.33, 0.01, 0.932),  # the paper's h and ε: 6.8 % low
        (Viscosity.CLEARY, 1.33, 1e-6, 0.938),  # ... of which 0.6 % is the ε h²
        (Viscosity.CLEARY, 2.0, 1e-6, 0.988),
        (Viscosity.CLEARY, 2.5, 1e-3, 0.994),  # CLEARY_2PCT
        (Viscosity.MORRIS, 1.33, 0.01, 0.991),  # MORRIS_PAPER_H: only the ε bias
        (Viscosity.MORRIS, 1.33, 1e-6, 0.999),
    ],
)
def test_shear_lattice_sum(viscosity, h_factor, eps, expected):
    """The lattice sums quoted in the module docstring (and in sphjax/equations.py)."""
    ratio = shear_lattice_sum(viscosity, h_factor, eps)
    assert ratio == pytest.approx(expected, abs=0.0015)


def test_cleary_deficit_at_paper_h_pinned():
    """Known limitation, pinned so that a change either way is noticed.

    Through Cleary's term at h = 1.33 dx (ε = 0.01, Takeda ghosts) the effective viscosity of
    a shear flow is ≈ 0.93 ν (the lattice sum above), so the steady Poiseuille centreline
    runs ≈ 7 % fast. Measured: 1.077 (1/0.932 = 1.073 from the lattice sum, the rest is the
    Takeda wall slip). A value outside 1.07 ± 0.02 means the viscous term changed."""
    _, y, u, ue = profile_at("poiseuille", CLEARY_PAPER_H, STEADY_TIME)
    centre = np.abs(y - 0.5 * WIDTH) < 0.05 * WIDTH  # the two middle rows
    ratio = float(u[centre].mean() / ue[centre].mean())
    assert ratio == pytest.approx(1.07, abs=0.02)
    lattice = shear_lattice_sum(Viscosity.CLEARY, 1.33, 0.01)
    assert ratio == pytest.approx(1.0 / lattice, abs=0.01)  # the deficit is the lattice's


def test_paper_no_slip_less_accurate_than_takeda():
    """The paper's zero tangential ghost velocity is not an exact no-slip for the profile.

    A ghost at −y with velocity 0 (instead of ≈ −u(y)) weakens the wall shear: an effective
    slip. Through Cleary's term at h = 1.33 dx, steady Poiseuille: max error 19.9 % (paper's
    ghosts) vs 7.7 % (Takeda's); steady Couette: 2.6 % vs 0.02 %, Takeda's image being exact
    for a linear profile. Both Poiseuille profiles run fast; the paper's ghosts add their slip
    to the lattice deficit."""
    errs = {
        flow: (
            rel_error(flow, CLEARY_PAPER_WALL, STEADY_TIME),
            rel_error(flow, CLEARY_PAPER_H, STEADY_TIME),
        )
        for flow in ("poiseuille", "couette")
    }
    paper, takeda = errs["poiseuille"]
    assert paper > 2.0 * takeda, errs
    paper, takeda = errs["couette"]
    assert paper > 0.015 and takeda < 0.002, errs
    # the wall-adjacent particles slip: faster than the exact profile at steady state
    _, y, u, ue = profile_at("poiseuille", CLEARY_PAPER_WALL, STEADY_TIME)
    _, y_t, u_t, ue_t = profile_at("poiseuille", CLEARY_PAPER_H, STEADY_TIME)
    near, near_t = y < 0.05 * WIDTH, y_t < 0.05 * WIDTH
    slip, slip_t = np.mean(u[near] - ue[near]), np.mean(u_t[near_t] - ue_t[near_t])
    assert slip > 2.0 * slip_t > 0.0, (slip / U_POISEUILLE, slip_t / U_POISEUILLE)
