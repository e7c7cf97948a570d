"""The neighbour list and the ghost bands against brute force and against jax-md's list.

Completeness is what matters for the physics: every pair closer than the kernel support must
be in the list (pairs beyond the support, in the skin or in the strips' corners, are allowed
and harmless: the kernel is zero there). A pair listed twice, or a particle listed as its own
neighbour, would count twice or add a self term: neither may happen.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphjax import initial_state, scenes
from sphjax.config import Wall
from sphjax.forces import rates, rates_and_bands
from sphjax.neighbours import (
    GROWTH,
    allocate,
    brute_force_pairs,
    enlarged,
    needs_rebuild,
    rebuild,
)
from sphjax.walls import band_mask, images, reflect


def _tank():
    """A closed tank filled to its lid, 16 × 8 particles: all four walls and all four corners
    have fluid within one support, so every ghost family is exercised."""
    return scenes.hydrostatic(depth=0.06, height=0.06, rows=8, length=0.12)


def _channel():
    """A channel periodic in x (12 columns, the minimum the cutoff allows is 9) with walls at
    the bottom and the top."""
    return scenes.poiseuille(rows=10, columns=12)


def _on_seam(scene, x, seed):
    """Positions wrapped into [0, L) with the first and last lattice columns moved to within
    1e-3 dx of the periodic seam x = 0 ≡ L, so that pairs straddle it."""
    rng = np.random.default_rng(seed)
    x = x.copy()
    x[:, 0] = np.mod(x[:, 0], scene.length)
    col = np.floor(scene.lattice()[:, 0] / scene.dx).astype(int)
    first, last = col == 0, col == col.max()
    x[first, 0] = rng.uniform(0.0, 1e-3, first.sum()) * scene.dx
    x[last, 0] = scene.length - rng.uniform(1e-4, 1e-3, last.sum()) * scene.dx
    return x


def _listed(nb, n):
    """Boolean matrix [n, n]: b is in row a of the list. Also checks the padding value."""
    idx = np.asarray(nb.idx)
    assert idx.shape[0] == n
    assert idx.min() >= 0 and idx.max() <= n, "entries must be particle indices or the pad n"
    m = np.zeros((n, n + 1), dtype=bool)
    m[np.repeat(np.arange(n), idx.shape[1]), idx.ravel()] = True
    return m[:, :n]


def _assert_complete(scene, x, nb):
    """Every brute-force pair within the support appears in the list, once, and no particle
    lists itself."""
    n = x.shape[0]
    pairs = brute_force_pairs(scene, x)
    assert pairs, "a test with no pairs proves nothing"
    listed = _listed(nb, n)
    missing = [(a, b) for a, b in pairs if not listed[a, b]]
    assert not missing, f"{len(missing)} of {len(pairs)} pairs missing, e.g. {missing[:5]}"
    idx = np.sort(np.asarray(nb.idx), axis=1)
    twice = (idx[:, 1:] == idx[:, :-1]) & (idx[:, 1:] < n)
    assert not twice.any(), f"rows {np.nonzero(twice.any(axis=1))[0][:5]} list a particle twice"
    assert not np.any(idx == np.arange(n)[:, None]), "a particle lists itself"


def test_allocate_closed_tank_jittered(jittered):
    scene, _ = _tank()
    x = jittered(scene, 0.4, seed=0)
    nb = allocate(scene, jnp.asarray(x))
    assert not bool(nb.overflowed)
    # Padding: rows are padded with n, and some row must actually have padding here (a
    # particle at the wall has fewer neighbours than one in the bulk).
    assert np.any(np.asarray(nb.idx) == scene.n_particles)
    _assert_complete(scene, x, nb)


def test_allocate_periodic_channel_at_seam(jittered):
    scene, _ = _channel()
    x = _on_seam(scene, jittered(scene, 0.3, seed=1), seed=2)
    nb = allocate(scene, jnp.asarray(x))
    assert not bool(nb.overflowed)
    _assert_complete(scene, x, nb)
    # The brute force must actually see pairs across the seam, otherwise the case is moot.
    across = [p for p in brute_force_pairs(scene, x) if abs(x[p[0], 0] - x[p[1], 0]) > scene.cutoff]
    assert len(across) > 0


@pytest.mark.parametrize("case", ["tank", "channel"])
def test_rebuild_inside_jit_after_moving(case, jittered):
    """Move every particle by up to 1 dx per axis (more than the skin) and rebuild inside jit."""
    if case == "tank":
        scene, _ = _tank()
        x0 = jittered(scene, 0.3, seed=3)
    else:
        scene, _ = _channel()
        x0 = _on_seam(scene, jittered(scene, 0.3, seed=3), seed=4)
    nb = allocate(scene, jnp.asarray(x0))
    rng = np.random.default_rng(5)
    x1 = x0 + rng.uniform(-1.0, 1.0, size=x0.shape) * scene.dx
    if scene.periodic_x:
        x1[:, 0] = np.mod(x1[:, 0], scene.length)
    else:  # stay inside the tank, as the walls would keep them
        x1 = np.clip(x1, 0.1 * scene.dx, [scene.length - 0.1 * scene.dx, np.inf])
    x1j = jnp.asarray(x1, jnp.float32)
    assert bool(needs_rebuild(scene, x1j, nb))
    nb1 = jax.jit(lambda x, n: rebuild(scene, x, n))(x1j, nb)
    assert not bool(nb1.overflowed)
    assert not bool(needs_rebuild(scene, x1j, nb1))  # the reference moved with the rebuild
    _assert_complete(scene, x1, nb1)


def test_needs_rebuild_threshold(jittered):
    """False while every move is below skin/2, True once one particle moves more."""
    scene, _ = _tank()
    x0 = jittered(scene, 0.3, seed=6)
    nb = allocate(scene, jnp.asarray(x0))
    half_skin = 0.5 * scene.skin * scene.dx
    rng = np.random.default_rng(7)
    # Every particle moves 0.9 · skin/2 in a random direction: no rebuild.
    ang = rng.uniform(0, 2 * np.pi, scene.n_particles)
    small = 0.9 * half_skin * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert not bool(needs_rebuild(scene, jnp.asarray(x0 + small), nb))
    assert not bool(needs_rebuild(scene, jnp.asarray(x0), nb))
    # One particle moves 1.1 · skin/2 (the others stay): rebuild.
    big = np.zeros_like(x0)
    big[17] = [0.0, 1.1 * half_skin]
    assert bool(needs_rebuild(scene, jnp.asarray(x0 + big), nb))
    assert bool(jax.jit(lambda x: needs_rebuild(scene, x, nb))(jnp.asarray(x0 + big)))


def test_needs_rebuild_periodic_seam(jittered):
    """A particle that crosses the periodic seam by a tiny step (and is wrapped) has not
    moved by a length L."""
    scene, _ = _channel()
    x0 = _on_seam(scene, jittered(scene, 0.3, seed=8), seed=9)
    nb = allocate(scene, jnp.asarray(x0))
    last = np.argmax(x0[:, 0])  # within 1e-3 dx of x = L
    x1 = x0.copy()
    x1[last, 0] = np.mod(x0[last, 0] + 0.01 * scene.dx, scene.length)
    assert x1[last, 0] < 0.01 * scene.dx  # it did wrap to the other side
    assert not bool(needs_rebuild(scene, jnp.asarray(x1), nb))
    x1[last, 0] = np.mod(x0[last, 0] + 0.6 * scene.skin * scene.dx, scene.length)
    assert bool(needs_rebuild(scene, jnp.asarray(x1), nb))


@pytest.mark.parametrize("case", ["tank", "channel"])
def test_ghosts_reached_through_band_and_list(case, jittered):
    """The claim of walls.py: a ghost (image of fluid b, b = a included) within the support of
    fluid a is reached as (a in the band of that family) and (b = a or b in a's list row)."""
    if case == "channel":
        scene, _ = _channel()
        x = _on_seam(scene, jittered(scene, 0.3, seed=10), seed=11)
    else:
        scene, _ = _tank()
        x = jittered(scene, 0.4, seed=10)
    n = x.shape[0]
    nb = allocate(scene, jnp.asarray(x))
    listed = _listed(nb, n)
    fams = images(scene)
    assert len(fams) == (2 if scene.periodic_x else 8)
    for im, cap in zip(fams, nb.band_capacity, strict=True):
        gx, gy = (np.asarray(c, dtype=np.float64) for c in reflect(scene, im, x[:, 0], x[:, 1]))
        dx = x[:, None, 0] - gx[None, :]
        if scene.periodic_x:
            dx -= scene.length * np.round(dx / scene.length)
        dy = x[:, None, 1] - gy[None, :]
        a, b = np.nonzero(dx * dx + dy * dy < scene.support**2)  # fluid a, ghost of b
        band = np.asarray(band_mask(scene, im, jnp.asarray(x[:, 0]), jnp.asarray(x[:, 1])))
        assert band.sum() <= cap, f"{im.name}: band over its capacity at allocation"
        not_in_band = sorted(set(a[~band[a]].tolist()))
        assert not not_in_band, f"{im.name}: particles {not_in_band[:5]} reach a ghost"
        unreached = [(i, j) for i, j in zip(a, b) if i != j and not listed[i, j]]
        assert not unreached, f"{im.name}: ghost pairs {unreached[:5]} not in the list"
        assert len(a) > 0, f"{im.name}: no ghost in reach, the check was vacuous"


def test_list_overflow_is_data(jittered):
    """Packing the particles 4× closer than the lattice overflows the list: reported, not
    raised; the same rebuild at the original positions does not overflow."""
    scene, _ = _tank()
    x0 = jittered(scene, 0.3, seed=12)
    nb = allocate(scene, jnp.asarray(x0))
    reb = jax.jit(lambda x, n: rebuild(scene, x, n))
    assert not bool(reb(jnp.asarray(x0), nb).overflowed)
    centre = np.array([0.5 * scene.length, 0.5 * scene.height])
    dense = centre + 0.25 * (x0 - centre)
    assert bool(reb(jnp.asarray(dense), nb).overflowed)


def test_band_overflow_is_data():
    """A ghost band with room for one particle overflows: rates returns True as its third
    value; with the default capacities it returns False (the control)."""
    scene, params = _tank()
    state = initial_state(scene, params)
    args = (state.x, state.v, state.delta, state.t)
    fams = images(scene)
    nb_ok = allocate(scene, state.x)
    nb_tiny = allocate(scene, state.x, band_capacity=(1,) * len(fams))
    assert nb_tiny.band_capacity == (1,) * len(fams)
    jrates = jax.jit(rates, static_argnums=0)  # compiles faster than the first eager call
    _, _, over_ok = jrates(scene, params, *args, nb_ok)
    dvdt, _, over_tiny = jrates(scene, params, *args, nb_tiny)
    assert not bool(over_ok)
    assert bool(over_tiny)
    assert np.all(np.isfinite(np.asarray(dvdt)))


def test_enlarged_grows_only_the_band_that_overflowed():
    """After one ghost band overflows, :func:`enlarged` gives that band room for what it held
    (× GROWTH) and leaves the others, and the list's width, as they were."""
    scene, params = _tank()
    state = initial_state(scene, params)
    nb = allocate(scene, state.x)
    caps = list(nb.band_capacity)
    floor = [im.walls for im in images(scene)].index((Wall.BOTTOM,))
    caps[floor] = 3
    nb = allocate(scene, state.x, band_capacity=tuple(caps))
    _, _, need = rates_and_bands(scene, params, state.x, state.v, state.delta, state.t, nb)
    out = dataclasses.replace(nb, band_need=need)
    assert bool(out.band_overflow) and not bool(out.list_overflow)
    new = enlarged(scene, state.x, out)
    grown = [i for i, (a, b) in enumerate(zip(nb.band_capacity, new.band_capacity)) if b != a]
    assert grown == [floor]
    assert new.band_capacity[floor] >= int(need[floor])
    assert new.band_capacity[floor] <= GROWTH * int(need[floor]) + 9
    assert new.width == nb.width


def test_periodic_list_survives_an_x64_context():
    """A periodic scene's list allocated inside ``jax.enable_x64(True)`` and then again outside
    it (the way the tests, and users, switch precision) must work both times. The scene has a
    size used by no other test, since the failure poisons the cache for that scene."""
    scene, _ = scenes.poiseuille(rows=3, columns=13)
    with jax.enable_x64(True):
        nb64 = allocate(scene, jnp.asarray(scene.lattice(), jnp.float64))
        assert nb64.reference_position.dtype == jnp.float64
    nb32 = allocate(scene, jnp.asarray(scene.lattice(), jnp.float32))
    assert nb32.reference_position.dtype == jnp.float32
    _assert_complete(scene, scene.lattice(), nb32)


def test_lists_of_one_scene_share_a_treedef():
    """Lists allocated for one scene share a treedef (no per-allocation closures among their
    static fields), so a compiled function taking a list does not recompile for a freshly
    allocated one."""
    scene, _ = _tank()
    x = jnp.asarray(scene.lattice(), jnp.float32)
    a, b = allocate(scene, x), allocate(scene, x)
    assert a.band_capacity == b.band_capacity and a.idx.shape == b.idx.shape
    assert jax.tree.structure(a) == jax.tree.structure(b)


def _jax_md_pairs(scene, x):
    """Pairs within the support in jax-md's Dense list (the builder sphjax used before its
    own), built in the same shifted frame: the reference the new list must contain."""
    from jax_md import partition, space

    m = 2.0 * scene.cutoff
    box = np.array([scene.length + 2 * m, scene.height + 2 * m])
    fns = partition.neighbor_list(
        space.free()[0], box, r_cutoff=scene.cutoff, format=partition.NeighborListFormat.Dense
    )
    with jax.numpy_rank_promotion("allow"):  # jax-md broadcasts [n, 2] against [2] itself
        idx = np.asarray(fns.allocate(jnp.asarray(x + m, jnp.float32)).idx)
    n = x.shape[0]
    a = np.repeat(np.arange(n), idx.shape[1])
    b = idx.ravel()
    keep = b < n
    a, b = a[keep], b[keep]
    r2 = np.sum((x[a] - x[b]) ** 2, axis=-1)
    inside = r2 < scene.support**2
    return set(zip(a[inside].tolist(), b[inside].tolist()))


def test_list_contains_jax_md_list_and_few_extra_slots(jittered):
    """On a dam-break column (2 × 30 × 60 particles, jittered), the list holds every pair of
    jax-md's Dense list within the support (and jax-md's equals brute force), and its slots
    beyond the cutoff circle stay below 25 % of those inside: the strips' corners (measured
    13-14 %, module docstring; a wrong strip height or a run ended at the wrong cell would
    show as more)."""
    scene, _ = scenes.dam_break(rows=60)
    x = jittered(scene, 0.3, seed=21)
    nb = allocate(scene, jnp.asarray(x))
    ref = _jax_md_pairs(scene, x)
    assert ref == brute_force_pairs(scene, x)
    _assert_complete(scene, x, nb)
    idx = np.asarray(nb.idx)
    n = x.shape[0]
    rows, cols = np.nonzero(idx < n)
    r2 = np.sum((x[rows] - x[idx[rows, cols]]) ** 2, axis=-1)
    within, beyond = np.sum(r2 < scene.cutoff**2), np.sum(r2 >= scene.cutoff**2)
    assert 0 < beyond < 0.25 * within, (beyond, within)


def test_particles_off_the_grid_list_nothing_and_are_listed_by_none(jittered):
    """A particle with a non-finite position, or far outside the tank (a blow-up, which the
    driver reports), neither lists nor is listed, and does not overflow the list; the rest
    of the list is still complete."""
    scene, _ = _tank()
    x = jittered(scene, 0.3, seed=22)
    nb = allocate(scene, jnp.asarray(x))
    bad = x.copy()
    bad[3] = [np.nan, 0.01]
    bad[40] = [0.5 * scene.length, 50.0]
    bad[41] = [0.5 * scene.length, 50.0]  # two together: they must not list each other
    nb1 = jax.jit(lambda y, m: rebuild(scene, y, m))(jnp.asarray(bad, jnp.float32), nb)
    assert not bool(nb1.overflowed)
    idx = np.asarray(nb1.idx)
    n = x.shape[0]
    for i in (3, 40, 41):
        assert np.all(idx[i] == n), f"particle {i} lists neighbours"
        assert not np.any(idx == i), f"particle {i} is listed"
    good = np.setdiff1d(np.arange(n), [3, 40, 41])
    pairs = {(a, b) for a, b in brute_force_pairs(scene, x[good])}
    listed = _listed(nb1, n)[np.ix_(good, good)]
    assert all(listed[a, b] for a, b in pairs)


def test_cell_overflow_is_data(jittered):
    """A list whose bisection resolves cells of one particle only overflows (reported), and
    the default depth does not, at the same positions."""
    scene, _ = _tank()
    x = jnp.asarray(jittered(scene, 0.3, seed=23))
    assert not bool(allocate(scene, x).overflowed)
    shallow = allocate(scene, x, cell_depth=1)
    assert shallow.cell_depth == 1 and bool(shallow.overflowed)


def _cutoff_pairs(scene, x):
    """Every ordered pair (a, b), a ≠ b, within the list's cutoff (support + skin), with the
    periodic x wrapped: what a compiled list's rows hold exactly."""
    d = x[:, None, :] - x[None, :, :]
    if scene.periodic_x:
        d[..., 0] -= scene.length * np.round(d[..., 0] / scene.length)
    near = np.sum(d * d, axis=-1) <= scene.cutoff**2 * (1 - 1e-6)
    np.fill_diagonal(near, False)
    return near


@pytest.mark.parametrize("case", ["tank", "channel"])
def test_compiled_list_holds_every_pair_within_the_cutoff(case, jittered):
    """The compiled cell list (``pairs.rebuild_list``, where the pair kernel runs) lists in
    each row exactly the particles within the cutoff: all of them, none twice, not itself,
    nothing beyond the cutoff but rounding, across the periodic seam as well; its rows are
    the XLA build's, less the slots the XLA build holds beyond the cutoff; and under vmap
    each member gets its own list. A list too short reports its longest row (overflow)."""
    from sphjax import pairs

    if not pairs.kernel_available():
        pytest.skip("no compiled kernel here")
    scene, _ = _tank() if case == "tank" else _channel()
    x = jittered(scene, 0.3, seed=5)
    if case == "channel":
        x = _on_seam(scene, x, seed=5)
    n = x.shape[0]
    nb = allocate(scene, jnp.asarray(x))
    nb = eqx.tree_at(lambda m: m.longest, nb, jnp.zeros_like(nb.longest))  # this build's own
    build = jax.jit(lambda y, m: pairs.rebuild_list(scene, y, m))
    got = build(jnp.asarray(x, jnp.float32), nb)
    listed = _listed(got, n)
    near = _cutoff_pairs(scene, x.astype(np.float64))
    assert near.any()
    d = x[:, None, :] - x[None, :, :]
    if scene.periodic_x:
        d[..., 0] -= scene.length * np.round(d[..., 0] / scene.length)
    beyond = listed & (np.sum(d * d, axis=-1) > scene.cutoff**2 * (1 + 1e-5))
    assert not beyond.any(), "the compiled list holds a pair beyond the cutoff"
    assert np.array_equal(listed & near, near), "a pair within the cutoff is missing"
    _assert_complete(scene, x, got)
    xla = _listed(rebuild(scene, jnp.asarray(x, jnp.float32), nb), n)
    assert not (listed & ~xla).any(), "the compiled list holds a pair the XLA build lacks"
    assert int(got.longest) == int(listed.sum(axis=1).max())
    # vmapped over two members with different positions: each its own rows
    x2 = np.stack([x, jittered(scene, 0.3, seed=6) if case == "tank" else x[::-1].copy()])
    both = jax.vmap(lambda y: pairs.rebuild_list(scene, y, nb))(jnp.asarray(x2, jnp.float32))
    for m in range(2):
        one = build(jnp.asarray(x2[m], jnp.float32), nb)
        assert np.array_equal(np.asarray(both.idx[m]), np.asarray(one.idx))
    # a list too short keeps its first slots and reports the longest row's true length
    short = eqx.tree_at(lambda m: m.idx, nb, nb.idx[:, :8])
    cut = build(jnp.asarray(x, jnp.float32), short)
    assert bool(cut.list_overflow) and int(cut.longest) == int(got.longest)
    assert np.array_equal(np.asarray(cut.idx), np.asarray(got.idx)[:, :8])
