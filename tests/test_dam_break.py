"""Dam break: the surge front of a collapsing column against experiments.

Reference data (``tests/data``, digitised figures distributed with PySPH 1.0b2, ≈ 1-2 % of
each axis range):

- J.C. Martin & W.J. Moyce (1952), "An experimental study of the collapse of liquid columns
  on a rigid horizontal plane", Phil. Trans. R. Soc. A 244, 312-324, Fig. 3, n² = 2 (column
  a wide, 2a high), a = 1.125 in and a = 2.25 in: Z = z/a against T = t √(2g/a).
- S. Koshizuka & Y. Oka (1996), "Moving-particle semi-implicit method for fragmentation of
  incompressible fluid", Nucl. Sci. Eng. 123, 421-434 (their experiment, same scaling).

The case is ``scenes.dam_break()``: 40 rows over the height 2a (dx = a/20, 800 particles),
free-slip ghost walls, Monaghan artificial viscosity α = 0.02, c_s = 10 √(2g·2a). Without
physical viscosity the dimensionless solution does not depend on a, so one run serves both
Martin & Moyce columns.

Surge front: the furthest x where the liquid layer is at least 1.5 dx deep (depth from the
particles within a window 4 dx wide, each of area dx²), plus dx/2: the front of the layer
at least two particles thick. The leading particle (max x + dx/2) is tested as well: it
rides on a film one particle thick that sheds isolated particles at the tip, which no
experiment at this scale would show (floor friction and surface tension hold a 1-3 mm film
back; the free-slip, inviscid model has neither).

What was measured (T ≤ 2.5; errors (Z_sim − Z_exp)/Z_exp; 40 rows unless stated):

- Unshifted, the SPH front leads both experiments: Martin & Moyce by +7 to +17 %
  (leading particle +12 to +20 %), Koshizuka & Oka by −2 % (T = 0.38) to +17 % (T = 2.3).
  The lead is not numerical dissipation: α = 0.1 leaves it at +8 to +14 %; it grows with
  resolution (20 rows: +4 to +9 %, 60 rows: +10 to +19 %). No-slip ghosts (zero tangential
  velocity) shoot a jet from the corner at early times: leading particle +24 to +26 % at
  T ≈ 1.2. Free-slip and α = 0.02 (the factory's defaults for water) are kept; α = 0.1 or
  no-slip ghosts would bring the shifted layer front within 3 %, which we do not take as
  evidence of anything.
- The lead is a time offset more than a speed difference: from T ≈ 1.5 the SPH front moves
  with dZ/dT ≈ 1.36, within the spread of the M&M slopes (1.05-1.56 between their points),
  ≈ 0.2 earlier. Experimental fronts lag inviscid
  numerical ones at early times because the column is not released instantaneously: the
  retaining gate/diaphragm takes a finite time to clear, which an instantaneous release at
  t = 0 does not model. We use the time correction ΔT = 0.175 of the Lethe dam-break
  validation against the same Martin & Moyce data (chaos-polymtl/lethe,
  examples/multiphysics/dam-break/dam-break-2d.py, ``time_correction = 0.175``), not a
  value fitted here (the best single shift for the M&M points is 0.17-0.25 depending on the
  front definition and resolution), and the same shift for every data set:
  Z_sim(T − ΔT) against Z_exp(T).
- With ΔT = 0.175, Martin & Moyce: layer front within 3.8 % (a = 1.125 in; 2.8 % for
  2.25 in), leading particle within 8.4 %: the tests require 5 % (layer front) and
  9 % (leading particle). With jax-md's neighbour lists and skin 1 dx (same physics, another
  summation order) the layer front was within 4.9 %, the leading particle 7.6 %; at 60 rows
  7.1 % and 9.2 %, at 20 rows 6.0 %. So ≤ 5 % holds at this resolution and for this front
  definition, with about 1 % to spare: the front at a given T moves by ~1 % with rounding.
- Koshizuka & Oka with the same ΔT: within 7.6 % (their earliest points, T = 0.38-0.77, lie
  above the shifted SPH front: a faster release, or another time origin), tested at 9 %.
- Walls: the ghost walls alone exert no force that keeps a particle above y = 0 (the
  pressure pair force with a particle's own image, ∝ F(r²) r with r = 2y, vanishes at the
  wall). Before the drift reflected crossing particles (``integrate._wrap``), particles
  reached y = −2.1 dx by T = 2.6 here (−6.7 dx with no-slip ghosts); now none is below, by
  construction, so the test asks what the floor's ghosts do: they hold the lowest row near
  its starting height dx/2.

The run takes ≈ 60-80 s on two cores: marked slow.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sphjax import scenes
from sphjax.driver import run
from sphjax.integrate import stable_dt

pytestmark = pytest.mark.slow

DATA_DIR = Path(__file__).resolve().parent / "data"
MM_FILES = {
    "a=1.125in": "martin_moyce_1952_a1.125in_n2_2.csv",
    "a=2.25in": "martin_moyce_1952_a2.25in_n2_2.csv",
}
KO_FILE = "koshizuka_oka_1996_exp.csv"

T_MAX = 2.5  # compare up to T = t √(2g/a) = 2.5
RELEASE_DELAY = 0.175  # ΔT, gate-release delay of the experiments (see module docstring)
N_RECORDS = 52
T_END = 2.6  # ≥ T_MAX − ΔT, with margin

MM_TOLERANCE = 0.05  # layer front, measured 3.8 % (see the module docstring): 5 % required
MM_LEAD_TOLERANCE = 0.09  # leading particle, measured 8.4 %
KO_TOLERANCE = 0.09  # layer front, measured 7.6 %


def load(name: str) -> np.ndarray:
    """(T, Z) rows with 0 < T ≤ T_MAX of one data file; fails if the data are absent."""
    path = DATA_DIR / name
    if not path.is_file():
        pytest.fail(f"reference data {path} not found (expected in tests/data)")
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    return data[(data[:, 0] > 0.0) & (data[:, 0] <= T_MAX)]


def layer_front(x, dx, min_depth=1.5, window=4):
    """Furthest x (+ dx/2) where the layer is ≥ ``min_depth``·dx deep: the depth at a particle
    is the number of particles within ± window·dx/2 of its x, times dx² / (window·dx)."""
    xs = np.sort(x)
    lo = np.searchsorted(xs, xs - 0.5 * window * dx)
    hi = np.searchsorted(xs, xs + 0.5 * window * dx, side="right")
    depth = (hi - lo) * dx / window
    return float(np.max(xs[depth >= min_depth * dx])) + 0.5 * dx


def leading_particle(x, dx):
    return float(np.max(x)) + 0.5 * dx


def _positions(scene, params, state):
    return {"x": state.x}


@pytest.fixture(scope="module")
def front():
    """Simulated fronts: dict of T = t √(2g/a), Z = x/a for the layer front and the leading
    particle (both [records + 1], from t = 0), and y/dx of every particle [records, n]."""
    for name in (*MM_FILES.values(), KO_FILE):
        load(name)  # fail before the long run when the data are absent
    scene, params = scenes.dam_break()
    a = scene.fluid[0].x1
    t_scale = math.sqrt(a / (2.0 * 9.81))
    t_end = T_END * t_scale
    per_record = math.ceil(t_end / N_RECORDS / float(stable_dt(scene, params)))
    n_steps = per_record * N_RECORDS
    res = run(
        scene,
        params,
        dt=t_end / n_steps,
        n_steps=n_steps,
        observe=_positions,
        record_every=per_record,
        chunk_steps=n_steps,
    )
    x = np.asarray(res.records["x"], dtype=np.float64)
    T = np.concatenate([[0.0], np.asarray(res.records["t"]) / t_scale])
    fronts = {}
    for name, f in (("layer", layer_front), ("lead", leading_particle)):
        z = [f(xi[:, 0], scene.dx) / a for xi in x]
        fronts[name] = np.asarray([1.0, *z])  # the column face x = a at t = 0
    return {"T": T, **fronts, "y_over_dx": x[..., 1] / scene.dx}


def rel_errors(front, data, shift, which="layer"):
    """(Z_sim(T − shift) − Z_exp(T)) / Z_exp(T) at the data points."""
    z = np.interp(data[:, 0] - shift, front["T"], front[which])
    return (z - data[:, 1]) / data[:, 1]


@pytest.mark.parametrize("column", list(MM_FILES))
def test_surge_front_martin_moyce(front, column):
    """Martin & Moyce (1952), n² = 2, layer front with the gate-release delay ΔT = 0.175:
    within 5 % up to T = 2.5 (measured ≤ 3.8 % at 40 rows)."""
    err = rel_errors(front, load(MM_FILES[column]), RELEASE_DELAY)
    assert np.max(np.abs(err)) <= MM_TOLERANCE, np.round(100 * err, 1)


@pytest.mark.parametrize("column", list(MM_FILES))
def test_leading_particle_martin_moyce(front, column):
    """The leading particle (the one-particle film at the tip included), same ΔT: within 9 %
    (measured ≤ 8.4 %); it is ahead of the layer front, never behind."""
    data = load(MM_FILES[column])
    err = rel_errors(front, data, RELEASE_DELAY, which="lead")
    assert np.max(np.abs(err)) <= MM_LEAD_TOLERANCE, np.round(100 * err, 1)
    assert np.all(front["lead"] >= front["layer"] - 1e-9)


@pytest.mark.parametrize("column", list(MM_FILES))
def test_unshifted_front_leads_martin_moyce(front, column):
    """Pins the known discrepancy: released instantaneously, the SPH layer front is ahead of
    the experiment at every point, by 7-17 % (tested 3-20 %)."""
    err = rel_errors(front, load(MM_FILES[column]), 0.0)
    assert np.all(err > 0.03) and np.all(err < 0.20), np.round(100 * err, 1)


def test_surge_front_koshizuka_oka(front):
    """Koshizuka & Oka (1996) experiment, layer front, same ΔT = 0.175: within 9 % up to
    T = 2.5 (measured 7.6 %; 5 % is not reached, see the module docstring)."""
    err = rel_errors(front, load(KO_FILE), RELEASE_DELAY)
    assert np.max(np.abs(err)) <= KO_TOLERANCE, np.round(100 * err, 1)


def test_front_advances(front):
    """The front starts at the column face and advances (monotonically, to 0.01 a)."""
    z = front["layer"]
    assert z[0] == pytest.approx(1.0)
    assert np.all(np.diff(z) > -0.01)
    assert z[-1] > 3.0


def test_the_floor_holds_the_layer_up(front):
    """The floor's ghosts carry the liquid: at every record the particles of the lowest row
    (y < dx) sit on average at least 0.35 dx above the floor (measured 0.435-0.559 dx; the
    lattice starts them at 0.5 dx), and at most 40 of the 800 particles come within dx/4 of
    it (measured at most 14: tip particles landing). Without the floor's ghosts the drift's
    reflection still keeps every particle above y = 0, but the lowest row sinks to 0.15 dx
    within T ≈ 0.4 and up to 98 particles lie within dx/4 of the floor."""
    y = front["y_over_dx"]
    lowest_row = np.asarray([yi[yi < 1.0].mean() for yi in y])
    assert np.min(lowest_row) >= 0.35, np.round(lowest_row, 3)
    near_floor = np.sum(y < 0.25, axis=1)
    assert np.max(near_floor) <= 40, near_floor
