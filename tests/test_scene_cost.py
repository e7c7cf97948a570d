"""Only what a scene requires is computed: a term the scene does not use is absent from the
compiled program (its parameter is never read) and its cost is gone (fewer flops).

The cost in time is measured by ``python benchmarks/bench_engine.py --terms``.
"""

import dataclasses

import jax
import pytest

from sphjax import Viscosity, Wall, pairs, scenes
from sphjax.forces import rates
from sphjax.neighbours import allocate
from sphjax.state import initial_state


@pytest.fixture(scope="module")
def tank():
    return scenes.sloshing_tank(length=0.18, depth=0.03, height=0.1, rows=5)


def _used(scene, params, name):
    """Is parameter ``name`` an input of any operation of the force evaluation's program?
    (A parameter passed into a nested call but unused there still counts as used, so this
    can only err towards 'used'.)"""
    s = initial_state(scene, params)
    nb = allocate(scene, s.x)

    def f(value):
        p = dataclasses.replace(params, **{name: value})
        return rates(scene, p, s.x, s.v, s.delta, s.t, nb)

    closed = jax.make_jaxpr(f)(getattr(params, name))
    var = closed.jaxpr.invars[0]
    return any(var in eqn.invars for eqn in closed.jaxpr.eqns) or var in closed.jaxpr.outvars


def _flops(scene, params):
    s = initial_state(scene, params)
    nb = allocate(scene, s.x)
    f = jax.jit(lambda p, x: rates(scene, p, x, s.v, s.delta, s.t, nb))
    cost = f.lower(params, s.x).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return cost["flops"]


@pytest.mark.parametrize(
    "viscosity, uses_mu, uses_alpha",
    [
        (Viscosity.NONE, False, False),
        (Viscosity.ARTIFICIAL, False, True),
        (Viscosity.CLEARY, True, False),
        (Viscosity.MORRIS, True, False),
    ],
)
def test_viscous_term_is_absent_unless_the_scene_has_it(tank, viscosity, uses_mu, uses_alpha):
    scene, params = tank
    scene = scene.replace(viscosity=viscosity)
    assert _used(scene, params, "mu") is uses_mu
    assert _used(scene, params, "alpha") is uses_alpha


def test_sway_forcing_is_absent_in_a_tank_at_rest(tank):
    scene, params = tank
    assert _used(scene, params, "amplitude") and _used(scene, params, "omega")
    rest = scene.replace(sway=False)
    assert not _used(rest, params, "amplitude") and not _used(rest, params, "omega")


def test_ghosts_are_absent_on_walls_without_them(tank):
    scene, params = tank
    assert _used(scene, params, "wall_velocity")  # moving-wall maps enter the ghost velocity
    bare = scene.replace(walls=frozenset(), viscosity=Viscosity.NONE)
    assert allocate(bare, initial_state(bare, params).x).band_capacity == ()
    assert not _used(bare, params, "wall_velocity")
    one = scene.replace(walls=frozenset({Wall.BOTTOM}), viscosity=Viscosity.NONE)
    assert len(allocate(one, initial_state(one, params).x).band_capacity) == 1


def test_unused_terms_cost_nothing_in_flops(tank, monkeypatch):
    """Compiled flop counts (XLA's cost analysis) of the XLA path (the compiled pair
    kernel's work is invisible to it; there a scene's viscosity model is a template
    parameter): removing the viscous term removes at least a tenth of the work (it is ~ a
    third of the pair arithmetic), and a scene without ghosts does less than one with four
    walls and corners."""
    monkeypatch.setattr(pairs, "BACKEND", "xla")
    scene, params = tank
    f_none = _flops(scene.replace(viscosity=Viscosity.NONE), params)
    f_cleary = _flops(scene, params)
    f_av = _flops(scene.replace(viscosity=Viscosity.ARTIFICIAL), params)
    assert f_none < 0.9 * f_cleary and f_none < 0.9 * f_av
    f_bare = _flops(scene.replace(walls=frozenset(), viscosity=Viscosity.NONE), params)
    assert f_bare < 0.8 * f_none
