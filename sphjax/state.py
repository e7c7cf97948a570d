"""The particle state: a frozen pytree; every step returns a new one."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .config import Params, Scene, Start
from .eos import delta_from_pressure
from .motion import body_force, lab_rest_velocity

__all__ = ["State", "initial_state"]


class State(eqx.Module):
    """Particle state at time t (SI units, tank frame).

    x: positions [n, 2] [m]; v: velocities [n, 2] [m/s];
    delta: relative density ρ/ρ0 − 1 [n] (see :mod:`sphjax.eos`);
    t: time [s] (scalar); t_err: the round-off that t owes (compensated summation of the
    steps, so that t stays exact to one rounding over 10⁶ float32 steps); step: number of
    steps taken (int32 scalar);
    dvdt [n, 2] and ddelta [n]: the rates at (x, v, delta, t), kept for the
    kick-drift-kick integrator (one force evaluation per step);
    structure: the structure's (X, X', X'') [3] [m, m/s, m/s²] relative to the ground, the
    last its acceleration at t (:mod:`sphjax.structure`; zeros without a structure).
    """

    x: jax.Array
    v: jax.Array
    delta: jax.Array
    t: jax.Array
    t_err: jax.Array
    step: jax.Array
    dvdt: jax.Array
    ddelta: jax.Array
    structure: jax.Array

    @property
    def n(self) -> int:
        return self.x.shape[-2]

    def density(self, params: Params):
        """ρ [kg/m³], shape [n]."""
        return params.rho0 * (1.0 + self.delta)


def initial_state(scene: Scene, params: Params, velocity=(0.0, 0.0)) -> State:
    """Fluid on the lattice of ``scene``, at rest (or with a uniform ``velocity``), with
    the hydrostatic density of each block's column under ``params.gravity`` (so that a still
    tank starts in equilibrium). Rates are zero until the first force evaluation.

    ``scene.start`` sets the tank-frame velocity of a swaying tank (added to ``velocity``):
    ``TANK_REST`` and ``RAMP`` none (the ramped tank starts at rest, x_T'(0) = 0);
    ``LAB_REST`` the liquid at rest in the laboratory (:func:`sphjax.motion.lab_rest_velocity`:
    (−Aω, 0) for the paper's sway). The density is hydrostatic under the vertical component of
    the tank-frame body force at t = 0 (:func:`sphjax.motion.body_force`): gravity alone for
    the paper's sway at every start (sin 0 = 0; r(0) = r''(0) = 0), −g cos Θ for a tank held
    at a roll angle Θ (whose flat start then sloshes towards the tilted surface).
    """
    dtype = params.dtype
    x = jnp.asarray(scene.lattice(), dtype=dtype)
    # Hydrostatic head below the top of the block each particle belongs to.
    tops = []
    for b in scene.fluid:
        nx, ny = scene.block_shape(b)
        tops.append(jnp.full((nx * ny,), b.y1, dtype=dtype))
    top = jnp.concatenate(tops)
    g_y = body_force(scene, params, jnp.zeros((), dtype))[1] if scene.moving else params.gravity[1]
    p = -g_y * (top - x[:, 1])  # P/ρ0 = g (y_top − y)
    delta = delta_from_pressure(p, params.c_s)
    v = jnp.broadcast_to(jnp.asarray(velocity, dtype=dtype), x.shape)
    if scene.start is Start.LAB_REST:
        v = v + lab_rest_velocity(scene, params, x)
    zero = jnp.zeros((), dtype)
    return State(
        x=x,
        v=v,
        delta=delta.astype(dtype),
        t=zero,
        t_err=zero,
        step=jnp.zeros((), jnp.int32),
        dvdt=jnp.zeros_like(x),
        ddelta=jnp.zeros_like(delta),
        structure=jnp.zeros((3,), dtype),
    )
