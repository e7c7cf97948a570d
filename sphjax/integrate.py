"""Time integration: a kick-drift-kick (velocity Verlet) step, second order, one force
evaluation per step, and the time-step limits.

One step of size Δt from (x, v, δ) with rates (a, D) evaluated there:

    v½ = v + Δt/2 a,   δ½ = δ + Δt/2 D,   x' = x + Δt v½           (x' = v, eq. 5)
    (a', D') = rates(x', v½ + Δt/2 a, δ½ + Δt/2 D, t + Δt)
    v' = v½ + Δt/2 a',  δ' = δ½ + Δt/2 D'

The rates at the new point use a first-order prediction of v and δ, which enters the update
multiplied by Δt/2: the local error stays O(Δt³), so the scheme is second order also with
velocity-dependent (viscous) forces. A structure under the tank (:mod:`sphjax.structure`)
takes the same step, its acceleration at the new point lagged by one step in the liquid's
body force.

Time-step limits (all with h the smoothing length), documented in :func:`stable_dt`:
acoustic CFL Δt ≤ 0.25 h / c_s (Monaghan 1992); viscous diffusion Δt ≤ 0.0625 h² / ν
(half of Morris et al. 1997, see CFL_VISCOUS), with ν = μ/ρ0 or α h c_s / 8;
body force Δt ≤ 0.25 √(h / |f|max).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .config import Params, Scene, Viscosity, Wall
from .forces import concentration, rates_and_bands
from .motion import max_body_force
from .neighbours import Neighbours, needs_rebuild
from .pairs import rebuild_list
from .rezone import rezone
from .state import State
from .structure import acceleration, bind

__all__ = ["stable_dt", "dt_limits", "prime", "prime_checked", "drift", "kick", "step", "rezoned"]

CFL_ACOUSTIC = 0.25
# Morris et al. (1997) give 0.125 h²/ν for their viscous term. The Cleary/Monaghan term also
# carries a bulk part (≈ 2ν ∇(∇·v)) that stiffens compressive modes: measured on Poiseuille
# flow here, 0.125 blows up within 40 steps and 0.075 is stable; we take half of Morris's.
CFL_VISCOUS = 0.0625
CFL_FORCE = 0.25


def dt_limits(scene: Scene, params: Params) -> dict:
    """The three time-step limits [s] (acoustic, viscous, force) as arrays."""
    h = scene.h
    lim = {"acoustic": CFL_ACOUSTIC * h / params.c_s}
    if scene.viscosity in (Viscosity.CLEARY, Viscosity.MORRIS):
        nu = params.mu / params.rho0
        lim["viscous"] = CFL_VISCOUS * h * h / jnp.maximum(nu, jnp.finfo(params.dtype).tiny)
    elif scene.viscosity is Viscosity.ARTIFICIAL:
        nu = params.alpha * h * params.c_s / 8.0
        lim["viscous"] = CFL_VISCOUS * h * h / jnp.maximum(nu, jnp.finfo(params.dtype).tiny)
    fmax = max_body_force(scene, params)
    lim["force"] = CFL_FORCE * jnp.sqrt(h / jnp.maximum(fmax, jnp.finfo(params.dtype).tiny))
    return lim


def stable_dt(scene: Scene, params: Params):
    """The largest stable time step [s]: the minimum of :func:`dt_limits`."""
    lim = dt_limits(scene, params)
    return jnp.min(jnp.stack(list(lim.values())), axis=0)


def _wrap(scene: Scene, x, v):
    """Periodic wrap in x, and reflection at the walls.

    A particle's own ghost repels it with a force ∝ F(4y²)·2y, which vanishes at the wall, so
    at a free-surface jet (pressure ≈ 0) nothing stops a particle from drifting through a wall
    (measured on the dam break: 2-7 dx below the floor). A particle that crosses a wall with
    ghosts during the drift is mirrored back inside and its normal velocity reversed, an
    elastic bounce; away from walls this costs one comparison per particle.
    """
    if scene.periodic_x:
        x = x.at[:, 0].set(jnp.mod(x[:, 0], scene.length))
    planes = {
        Wall.LEFT: (0, 0.0, 1.0),
        Wall.RIGHT: (0, scene.length, -1.0),
        Wall.BOTTOM: (1, 0.0, 1.0),
        Wall.TOP: (1, scene.height, -1.0),
    }
    for w in sorted(scene.walls):
        axis, p, inward = planes[w]
        c = x[:, axis]
        out = (c - p) * inward < 0
        x = x.at[:, axis].set(jnp.where(out, 2.0 * p - c, c))
        v = v.at[:, axis].set(jnp.where(out, -v[:, axis], v[:, axis]))
    return x, v


def prime(scene: Scene, params: Params, state: State, nb: Neighbours) -> State:
    """The state with its rates evaluated (needed once before the first step). The ghost bands'
    populations in this evaluation are recorded in the returned list: use :func:`prime_checked`."""
    return prime_checked(scene, params, state, nb)[0]


def prime_checked(scene: Scene, params: Params, state: State, nb: Neighbours):
    """(primed state, nb with the band populations of this evaluation recorded)."""
    p = bind(scene, params, state.structure)
    a, d, need = rates_and_bands(scene, p, state.x, state.v, state.delta, state.t, nb)
    nb = dataclasses.replace(nb, band_need=jnp.maximum(nb.band_need, need))
    s = state.structure
    if scene.structure:
        s = s.at[2].set(acceleration(scene, p, state.t, a))
    return dataclasses.replace(state, dvdt=a, ddelta=d, structure=s), nb


def drift(scene: Scene, state: State, dt):
    """First half-kick and drift: returns (x', v½, δ½)."""
    vh = state.v + (0.5 * dt) * state.dvdt
    dh = state.delta + (0.5 * dt) * state.ddelta
    x1, vh = _wrap(scene, state.x + dt * vh, vh)
    return x1, vh, dh


def _shift(scene: Scene, params: Params, x, v, nb: Neighbours, dt):
    """Particle shifting (Lind et al. 2012, with the diffusivity of Skillen et al. 2013):
    δr_a = −D_a ∇C_a, D_a = A h |v_a| Δt, which moves particles down the gradient of their
    concentration C (towards a uniform distribution) by a fraction of their own step. Near a
    free surface (C < 0.95) only the component along the surface is kept, so that the
    surface does not diffuse outwards. Velocity and density are not corrected for the shift
    (a Taylor correction would be O(|δr| ∇φ), below the scheme's error for these shifts)."""
    c, g = concentration(scene, params, x, nb)
    speed = jnp.sqrt(jnp.sum(v * v, axis=-1))
    dr = -(params.shift * scene.h * dt) * speed[:, None] * g
    norm = g / (jnp.sqrt(jnp.sum(g * g, axis=-1, keepdims=True)) + 1e-12 / scene.dx)
    along = dr - jnp.sum(dr * norm, axis=-1, keepdims=True) * norm
    return jnp.where((c < 0.95)[:, None], along, dr)


def _add(t, err, dt):
    """t + dt by compensated (Kahan) summation: (new t, its owed round-off). A plain float32
    sum drifts by ~1e-4 relative over 10⁴ steps, a phase error of the sway forcing."""
    y = dt - err
    s = t + y
    return s, (s - t) - y


def kick(scene: Scene, params: Params, state: State, x1, vh, dh, nb: Neighbours, dt):
    """Force evaluation at x' and the second half-kick: returns (state', nb')."""
    vp = vh + (0.5 * dt) * state.dvdt
    dp = dh + (0.5 * dt) * state.ddelta
    t1, t_err = _add(state.t, state.t_err, dt)
    if scene.structure:  # the same kick-drift-kick, the acceleration lagged (sphjax.structure)
        xs, us, acc = state.structure[0], state.structure[1], state.structure[2]
        uh = us + (0.5 * dt) * acc
        xs = xs + dt * uh
        params = bind(scene, params, jnp.stack([xs, uh + (0.5 * dt) * acc, acc]))
    a1, d1, need = rates_and_bands(scene, params, x1, vp, dp, t1, nb)
    struct = state.structure
    if scene.structure:
        acc = acceleration(scene, params, t1, a1)
        struct = jnp.stack([xs, uh + (0.5 * dt) * acc, acc])
    if scene.shifting:
        x1, vh = _wrap(scene, x1 + _shift(scene, params, x1, vh, nb, dt), vh)
    new = State(
        x=x1,
        v=vh + (0.5 * dt) * a1,
        delta=dh + (0.5 * dt) * d1,
        t=t1,
        t_err=t_err,
        step=state.step + 1,
        dvdt=a1,
        ddelta=d1,
        structure=struct,
    )
    return new, dataclasses.replace(nb, band_need=jnp.maximum(nb.band_need, need))


def step(scene: Scene, params: Params, state: State, nb: Neighbours, dt, *, batched=False):
    """One step: (state', nb', rebuilt). The list is rebuilt (``rebuilt`` True) when some
    particle has used up half the skin.

    ``batched``: params, state, nb and dt carry a leading member axis; the members advance
    together (vmapped) and the rebuild and rezoning decisions are taken once for the batch,
    outside the vmap (under vmap a per-member decision becomes a select that rebuilds every
    member at every step): all rebuild when one needs to, and all rezone at the same step.
    """
    each = jax.vmap if batched else (lambda f: f)  # a function of one system, over the batch
    x1, vh, dh = each(lambda s, d: drift(scene, s, d))(state, dt)
    need = each(lambda x, n: needs_rebuild(scene, x, n))(x1, nb)
    if batched:
        need = jnp.any(need)
    nb = jax.lax.cond(
        need, lambda n: each(lambda x, m: rebuild_list(scene, x, m))(x1, n), lambda n: n, nb
    )
    state, nb = each(lambda p, s, x, v, d, n, h: kick(scene, p, s, x, v, d, n, h))(
        params, state, x1, vh, dh, nb, dt
    )
    if scene.rezone_every:
        steps = state.step[0] if batched else state.step  # the members step together
        state, nb = jax.lax.cond(
            steps % scene.rezone_every == 0,
            lambda s, n: each(lambda p, a, b: rezoned(scene, p, a, b))(params, s, n),
            lambda s, n: (s, n),
            state,
            nb,
        )
    return state, nb, need


def rezoned(scene: Scene, params: Params, state, nb):
    """The state rezoned (:func:`sphjax.rezone.rezone`), with the neighbour list rebuilt for the new
    positions and the rates evaluated there: (state, nb)."""
    p = bind(scene, params, state.structure)
    x, v, d = rezone(scene, p, state.x, state.v, state.delta, state.t)
    nb = rebuild_list(scene, x, nb)
    s = dataclasses.replace(state, x=x, v=v, delta=d)
    return prime_checked(scene, params, s, nb)
