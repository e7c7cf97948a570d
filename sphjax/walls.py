"""Ghost particles for the walls of a rectangular domain (paper §IV-B and §V).

A ghost is the image of a fluid particle mirrored across a wall, or across two walls for a
corner. Its velocity has the normal component mirrored and the tangential one set by the
wall condition:

==================  ====================  ============================================
condition           tangential velocity   corner ghost (image across both walls)
==================  ====================  ============================================
free-slip           v_t (same)            −v
no-slip (paper)     U_w (the wall's)      0
no-slip Takeda      2 U_w − v_t           −v
==================  ====================  ============================================

Ghosts are never stored as particles. Reflection across a wall only increases distances
between points on the same side, so any ghost inside the support of a fluid particle a is the
image of a fluid neighbour of a (or of a itself). The ghosts of a wall are therefore visited
through the fluid neighbour list, for the fluid particles within one support radius of that
wall only: a fixed-capacity band per wall and per corner, whose overflow is reported.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp

from .config import Params, Scene, Wall, WallCondition

__all__ = ["Image", "ImageMap", "images", "image_map", "reflect", "band_mask", "band_geometry"]

_AXIS = {Wall.LEFT: 0, Wall.RIGHT: 0, Wall.BOTTOM: 1, Wall.TOP: 1}
_CORNERS = (
    (Wall.LEFT, Wall.BOTTOM),
    (Wall.RIGHT, Wall.BOTTOM),
    (Wall.LEFT, Wall.TOP),
    (Wall.RIGHT, Wall.TOP),
)


@dataclasses.dataclass(frozen=True)
class Image:
    """One family of ghosts: the images across one wall, or across two walls (a corner)."""

    walls: tuple[Wall, ...]

    @property
    def name(self) -> str:
        return "-".join(w.name.lower() for w in self.walls)


def images(scene: Scene) -> tuple[Image, ...]:
    """The ghost families a scene needs: one per wall, one per corner of two present walls."""
    out = [Image((w,)) for w in sorted(scene.walls)]
    out += [Image(c) for c in _CORNERS if set(c) <= scene.walls]
    return tuple(out)


def _plane(scene: Scene, wall: Wall) -> float:
    return {
        Wall.LEFT: 0.0,
        Wall.RIGHT: scene.length,
        Wall.BOTTOM: 0.0,
        Wall.TOP: scene.height,
    }[wall]


class ImageMap(NamedTuple):
    """The affine map from a fluid particle to its ghost: x_g = ox + sx·x, y_g = oy + sy·y,
    u_g = cu + su·u, v_g = cv + sv·v (floats, or arrays for the wall velocity terms)."""

    sx: float
    ox: float
    sy: float
    oy: float
    su: float
    cu: object
    sv: float
    cv: object


def image_map(scene: Scene, params: Params, image: Image) -> ImageMap:
    """The position and velocity map of one ghost family (see the table above)."""
    sx, ox, sy, oy = _position_map(scene, image)
    cond = scene.wall_condition
    if cond not in tuple(WallCondition):
        raise ValueError(f"unknown wall condition {cond!r}")
    if len(image.walls) == 2:
        s = 0.0 if cond is WallCondition.NO_SLIP else -1.0
        return ImageMap(sx, ox, sy, oy, s, 0.0, s, 0.0)
    (w,) = image.walls
    U = params.wall_velocity[int(w)]
    st, ct = {
        WallCondition.FREE_SLIP: (1.0, 0.0 * U),
        WallCondition.NO_SLIP: (0.0, U),
        WallCondition.NO_SLIP_TAKEDA: (-1.0, 2.0 * U),
    }[cond]
    if _AXIS[w] == 0:  # normal is x: u mirrored, v tangential
        return ImageMap(sx, ox, sy, oy, -1.0, 0.0, st, ct)
    return ImageMap(sx, ox, sy, oy, st, ct, -1.0, 0.0)


def reflect(scene: Scene, image: Image, x, y):
    """Image position of points (x, y) (arrays of any shape)."""
    sx, ox, sy, oy = _position_map(scene, image)
    return ox + sx * x, oy + sy * y


def _position_map(scene: Scene, image: Image):
    sx, ox, sy, oy = 1.0, 0.0, 1.0, 0.0
    for w in image.walls:
        if _AXIS[w] == 0:
            sx, ox = -1.0, 2.0 * _plane(scene, w)
        else:
            sy, oy = -1.0, 2.0 * _plane(scene, w)
    return sx, ox, sy, oy


def band_geometry(scene: Scene, image: Image) -> tuple[int, float, float]:
    """The band of ``image`` as (kind, px, py): kind 0 holds the particles with
    |x − px| < r, kind 1 those with |y − py| < r, kind 2 (a corner) those within r of
    (px, py), r the support radius."""
    if len(image.walls) == 1:
        (w,) = image.walls
        p = _plane(scene, w)
        return (0, p, 0.0) if _AXIS[w] == 0 else (1, 0.0, p)
    return 2, _plane(scene, image.walls[0]), _plane(scene, image.walls[1])


def band_mask(scene: Scene, image: Image, x, y):
    """Fluid particles whose support can reach a ghost of ``image`` ([n] bool)."""
    r = scene.support
    kind, px, py = band_geometry(scene, image)
    if kind == 0:
        return jnp.abs(x - px) < r
    if kind == 1:
        return jnp.abs(y - py) < r
    return (x - px) ** 2 + (y - py) ** 2 < r * r
