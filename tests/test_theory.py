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
