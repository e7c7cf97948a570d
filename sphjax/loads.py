"""What the liquid does to the tank: force, moment and wall pressure (per metre of span).

**Force and moment.** The walls act on the liquid only through the ghost pairs, so the force
the walls exert on the liquid is the ghost pairs' sum, F_w = m Σ_a a_w,a (m = ρ0 V0 the
particle mass, a_w the ghost pairs' acceleration of particle a:
:func:`sphjax.forces.wall_accelerations`, the pair kernel over the ghost pairs alone), and
their moment about the pivot M_w = m Σ_a (r_a − p) × a_w,a. (Each ghost pair's pressure and
Cleary terms act along the line through the particle and its image, so the moment is the
same taken at either.) The liquid's load on the tank is the opposite, −F_w and −M_w:
:func:`tank_loads` gives the force in the laboratory's axes (R(θ) applied: the base shear
and lift a designer reads) and the moment, which is the same in both frames.

The liquid's momentum balance checks them: in the tank frame d/dt Σ m v = F_w + Σ m f(r, v)
(the fluid pairs cancel in pairs), tested step by step in ``tests/test_loads.py``.

**Wall pressure.** A sensor at r_s (tank coordinates, so it moves with the tank) reads the
kernel-weighted average P(r_s) = Σ_b V_b W(r_s − r_b) P_b / Σ_b V_b W(r_s − r_b) over the
particles and their wall images (whose pressure carries the hydrostatic head, as the ghosts'
in the pair sums; V_b = V0 / (1 + δ_b)), so that a sensor on a wall sees the liquid on its
side mirrored onto the other. A sensor whose kernel holds less than half its full weight
(Σ V W < 0.5, dry or at the surface) reads 0. :func:`wall_pressure` also gives the share of
the kernel the liquid itself fills, Σ_fluid V W (≈ 0.5 on a flat wall under water, 0.25 in a
corner, 0 dry): the sensor's normalisation.
"""

from __future__ import annotations

import jax.numpy as jnp

from .config import ConfigError, GhostPressure, Params, Scene
from .eos import pressure_over_rho0
from .equations import body_head
from .forces import wall_accelerations
from .kernels import kernel_w
from .motion import affine_field, frame, tank_pose
from .neighbours import Neighbours
from .walls import image_map, images

__all__ = ["wall_loads", "tank_loads", "lab_loads", "wall_pressure", "check_sensors", "WET"]

WET = 0.5  # the kernel weight Σ V W below which a sensor reads 0 (dry)


def check_sensors(scene: Scene, sensors) -> None:
    """Refuse pressure sensors outside the tank [0, L] × [0, height] (before any compute)."""
    for x, y in sensors:
        if not (0.0 <= x <= scene.length and 0.0 <= y <= scene.height):
            raise ConfigError(
                f"pressure sensor at ({x:g}, {y:g}) m lies outside the tank [0, {scene.length:g}]"
                f" × [0, {scene.height:g}] m (on the left wall: 0,Y; the floor: X,0)"
            )


def wall_loads(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours):
    """(F_w [2] [N/m], M_w [N m/m]): the force and moment (about ``params.pivot``) that the
    walls exert on the liquid, in the tank frame."""
    a = wall_accelerations(scene, params, x, v, delta, t, nb)
    m = params.rho0 * scene.volume
    r = x - params.pivot[None, :]
    return m * jnp.sum(a, axis=0), m * jnp.sum(r[:, 0] * a[:, 1] - r[:, 1] * a[:, 0])


def tank_loads(scene: Scene, params: Params, x, v, delta, t, nb: Neighbours) -> dict:
    """The liquid's load on the tank: ``force`` [2] [N/m] in the laboratory's axes and
    ``moment`` [N m/m] about the pivot (counter-clockwise positive)."""
    return lab_loads(scene, params, t, *wall_loads(scene, params, x, v, delta, t, nb))


def lab_loads(scene: Scene, params: Params, t, f, m) -> dict:
    """:func:`tank_loads` from the walls' force ``f`` and moment ``m`` on the liquid
    (:func:`wall_loads`)."""
    _, th = tank_pose(scene, params, t)
    c, s = jnp.cos(th), jnp.sin(th)
    return {"force": -jnp.stack([c * f[0] - s * f[1], s * f[0] + c * f[1]]), "moment": -m}


def wall_pressure(scene: Scene, params: Params, x, delta, t, sensors):
    """(P [S] [Pa], normalisation Σ_fluid V W [S]) at the points ``sensors`` [S, 2] [m] of the
    tank frame (module docstring)."""
    p = pressure_over_rho0(delta, params.c_s)
    vol = scene.volume / (1.0 + delta)
    f = affine_field(frame(scene, params, t))

    def sums(xb, pb):  # Σ V W and Σ V W p̃ over sources xb [n, 2] at each sensor
        d = sensors[:, None, :] - xb[None, :, :]
        w = vol[None, :] * kernel_w(scene.kernel, jnp.sum(d * d, axis=-1), scene.h)
        return jnp.sum(w, axis=1), jnp.sum(w * pb[None, :], axis=1)

    own, wp = sums(x, p)
    total = own
    hydrostatic = scene.ghost_pressure is GhostPressure.HYDROSTATIC
    for im in images(scene):
        m = image_map(scene, params, im)
        gx, gy = m.ox + m.sx * x[:, 0], m.oy + m.sy * x[:, 1]
        mid_x, mid_y = 0.5 * (gx + x[:, 0]), 0.5 * (gy + x[:, 1])
        head = body_head(f, mid_x, mid_y, gx - x[:, 0], gy - x[:, 1]) if hydrostatic else 0.0
        w, gwp = sums(jnp.stack([gx, gy], axis=-1), p + (1.0 + delta) * head)
        total, wp = total + w, wp + gwp
    wet = total >= WET
    pressure = jnp.where(wet, params.rho0 * wp / jnp.where(wet, total, 1.0), 0.0)
    return pressure, own
