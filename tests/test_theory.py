"""Closed forms of the paper against its own numbers (Table I, §II, §IV-A)."""

import math

import pytest

from sphjax import theory

H, L = 0.06, 1.0


def test_omega1_of_the_papers_tank():
    # eq. 1 of the paper: ω1 = sqrt(g k tanh(kH)), k = π/L → 2.3961 rad/s, T1 = 2.622 s.
    w1 = theory.omega1(L, H)
    assert w1 == pytest.approx(2.3961, abs=5e-4)
    assert 2 * math.pi / w1 == pytest.approx(2.622, abs=1e-3)


@pytest.mark.parametrize(
    "name, re, we", [("water", 51000, 500), ("oil", 920, 900), ("glycerine", 62, 700)]
)
def test_table_one_re_and_we_within_10_percent(name, re, we):
    liq = theory.LIQUIDS[name]
    assert theory.reynolds(H, liq.nu) == pytest.approx(re, rel=0.10)
    assert theory.weber(H, liq.rho, liq.sigma) == pytest.approx(we, rel=0.10)


def test_stability_relation_re_30_h_over_dx():
    # eq. 7 with α = 0.01, c_s = 10·2√(gH), h = 1.33 dx gives Re ≲ 30 H/dx (paper §IV-A), and
    # with H = 0.06 m this is eq. 8's Re ~ 2/dx.
    dx = 0.002
    assert theory.max_stable_reynolds(H, dx) == pytest.approx(30 * H / dx, rel=0.01)
    assert theory.max_stable_reynolds(H, dx) * dx == pytest.approx(2.0, rel=0.10)


@pytest.mark.parametrize("name, paper", [("water", 46e6), ("oil", 17e3)])
def test_min_particles_within_10_percent(name, paper):
    re = theory.reynolds(H, theory.LIQUIDS[name].nu)
    assert theory.min_particles(L, H, re) == pytest.approx(paper, rel=0.10)


def test_min_particles_glycerine_paper_value_is_not_reproduced():
    # The paper's table gives 60 for glycerine; the same relation that reproduces its water
    # and oil figures gives 71 (+19 %). We pin our value so that a change is noticed.
    re = theory.reynolds(H, theory.LIQUIDS["glycerine"].nu)
    assert theory.min_particles(L, H, re) == pytest.approx(71.5, rel=0.02)


def test_blasius_thickness_oil():
    # §IV-B: oil, δ_H ≈ 3 mm and δ_L ≈ 12 mm from eq. 9.
    re = theory.reynolds(H, theory.LIQUIDS["oil"].nu)
    assert theory.blasius_thickness(H, H, re) == pytest.approx(3e-3, rel=0.10)
    assert theory.blasius_thickness(L, H, re) == pytest.approx(12e-3, rel=0.10)
    # §VI-C quotes 7 mm "from the Blasius formula" at 4H; eq. 9 itself gives 5.6 mm there
    # (7 mm would need x ≈ 6H). Pinned so that the discrepancy stays visible.
    assert theory.blasius_thickness(4 * H, H, re) == pytest.approx(5.6e-3, rel=0.02)


def test_unknown_liquid_is_refused():
    with pytest.raises(ValueError, match="unknown liquid"):
        theory.liquid("honey")


def test_theory_command_json(capsys):
    import json

    from sphjax.cli import main

    assert main(["theory", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["omega1"] == pytest.approx(2.3961, abs=5e-4)
    assert out["liquids"]["oil"]["Re"] == pytest.approx(920, rel=0.10)
    assert out["liquids"]["oil"]["max_stable_dx"] == pytest.approx(2e-3, rel=0.05)
    assert main(["theory", "--depth", "-1"]) == 2


def _rolled_potential(length, depth, pivot_y, omega, modes=200):
    """Φ(x, y) of the rolled tank's linear potential φ = θ' Φ (x from the centre, y from the
    floor), written out again from its modes for the checks below."""
    import numpy as np

    def phi(x, y):
        out = -x * (y - pivot_y)
        for j in range(modes):
            k = (2 * j + 1) * math.pi / length
            kh = k * depth
            xn = 4 * (-1) ** j / (k * k * length)
            rhs = theory.G - omega**2 * (depth - pivot_y + 2 / (k * math.sinh(kh)))
            a = xn * rhs / (theory.G * k * math.tanh(kh) - omega**2)
            b = -2 * xn / k
            out = out + np.sin(k * x) * (
                a * np.cosh(k * y) / math.cosh(kh) + b * np.cosh(k * (depth - y)) / math.sinh(kh)
            )
        return out

    return phi


@pytest.mark.parametrize("pivot_y", [0.0, -0.1, 0.05])
@pytest.mark.parametrize("ratio", [0.3, 0.7, 1.4, 2.0])
def test_roll_moment_is_the_wall_pressures_moment(pivot_y, ratio):
    """roll_moment (the weight's moment less dL/dt, its integrals in closed form) against a
    second route: the potential's modes summed on a grid, checked to meet the floor's
    condition ∂Φ/∂y = x and the free surface's −ω² Φ + g Φ_y = 0, and the moment of the
    walls' and floor's linear pressure ρ g (H − y − θ x) − ρ φ_t integrated by quadrature,
    m = g (L (H²/2 − pH) + L³/12) + ω² [∫ (y − p) (Φ(−L/2, y) − Φ(L/2, y)) dy − ∫ x Φ(x, 0) dx].
    Agreement to 1e-6 (measured ≤ 5e-7, the quadrature's)."""
    import numpy as np

    w = ratio * theory.omega1(L, H)
    phi = _rolled_potential(L, H, pivot_y, w)
    x, y, e = np.linspace(-L / 2, L / 2, 4001), np.linspace(0, H, 4001), 1e-7
    top, inner = 0 * x + H, np.abs(x) < 0.45 * L  # the sine series converge slowly at corners
    floor_flux = (phi(x, 0 * x + e) - phi(x, 0 * x)) / e
    assert np.max(np.abs(floor_flux - x)[inner]) < 1e-4 * L
    surface = -(w**2) * phi(x, top) + theory.G * (phi(x, top) - phi(x, top - e)) / e
    assert np.max(np.abs(surface)[inner]) < 1e-4 * theory.G * L
    walls = np.trapezoid((y - pivot_y) * (phi(-L / 2 + 0 * y, y) - phi(L / 2 + 0 * y, y)), y)
    floor = np.trapezoid(x * phi(x, 0 * x), x)
    want = theory.G * (L * (H * H / 2 - pivot_y * H) + L**3 / 12) + w**2 * (walls - floor)
    got = theory.roll_moment(L, H, pivot_y, w)
    assert got == pytest.approx(want, rel=1e-6)


def test_roll_moment_limits():
    """As ω → 0, the static moment of the level-surfaced weight, g L H (L²/(12H) + H/2 − p);
    about a pivot far below, the swayed tank's force times the lever: m/p² → ω² L H κ(ω)."""
    w1 = theory.omega1(L, H)
    for p in (0.0, -0.1):
        static = theory.G * L * H * (L * L / (12 * H) + H / 2 - p)
        assert theory.roll_moment(L, H, p, 1e-6 * w1) == pytest.approx(static, rel=1e-7)
    deep = -1e7
    for ratio in (0.3, 0.7, 1.4):
        w = ratio * w1
        kappa = theory.sway_force_factor(L, H, w)
        got = theory.roll_moment(L, H, deep, w) / deep**2 / (w * w * L * H)
        assert got == pytest.approx(kappa, rel=1e-5)
