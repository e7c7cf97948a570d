"""The paper's §V claims (eqs. 10-16, Fig. 3) on the SPH viscous stress near a wall.

For v = (y²/2, 0) the continuum value is μ(1, 0) (eq. 14). Evaluated with a quadrature
lattice of h/40 (the continuum integral of eq. 13, quadrature error < 1e-4 here):
symmetric ghosts give μ(1, 0) at the wall (eq. 16), antisymmetric ones give 0, zero ghost
velocity lies in between (0.5: the ghost half of the kernel contributes nothing).
"""

import pytest

from sphjax.analysis import stress_divergence
from sphjax.kernels import Kernel


@pytest.mark.parametrize("d", [0.0, 0.5, 1.0, 2.0])
def test_symmetric_ghosts_give_the_continuum_value(d):
    sx, sy = stress_divergence(d, +1.0)
    assert sx == pytest.approx(1.0, abs=1e-3)
    assert abs(sy) < 1e-3


def test_antisymmetric_ghosts_give_zero_at_the_wall():
    sx, _ = stress_divergence(0.0, -1.0)
    assert abs(sx) < 1e-3


def test_zero_ghost_velocity_lies_in_between_and_closer_than_antisymmetric():
    for d in (0.0, 0.25, 0.5, 1.0):
        sym = stress_divergence(d, +1.0)[0]
        zero = stress_divergence(d, 0.0)[0]
        anti = stress_divergence(d, -1.0)[0]
        assert anti < zero < sym
        assert abs(zero - 1.0) < abs(anti - 1.0)
    assert stress_divergence(0.0, 0.0)[0] == pytest.approx(0.5, abs=1e-3)


def test_far_from_the_wall_the_ghosts_do_not_matter():
    # Beyond the support (3h) no ghost is seen: all three agree with the continuum.
    for s in (1.0, 0.0, -1.0):
        assert stress_divergence(3.0, s)[0] == pytest.approx(1.0, abs=1e-3)


def test_simulation_lattice_shows_the_cleary_deficit():
    # On the simulation lattice (spacing dx, h = 1.33 dx) the same sum far from the wall is
    # 0.94: the lattice error of Cleary's weighting (docs/model-notes.md).
    h = 1.33
    sx, _ = stress_divergence(10.0, 1.0, h=h, spacing=1.0, lattice_offset=0.0)
    assert sx == pytest.approx(0.938, abs=0.01)


def test_wendland_symmetric_is_also_exact_in_the_continuum():
    sx, _ = stress_divergence(0.0, 1.0, kernel=Kernel.WENDLAND_C2)
    assert sx == pytest.approx(1.0, abs=2e-3)
