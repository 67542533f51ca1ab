"""The simulated world: a floor at z = 0 plus boxes and walls from a scenario description.

A :class:`World` is a frozen pydantic model (scenario files validate into it). The vehicle's
collision shape against boxes is a cylinder: the wheel disc of radius R_w, as thick as the
rolling width, around the centre of mass, its axis the body z axis. :func:`collide` finds
the overlaps by separating axes (the box's three face normals) with the cylinder's support
function. World ENU, metres, yaw in radians about +z.

Other vehicles are moving obstacles (``rqd sim --vehicles N``): each is a box in the world
(:func:`wheel_box`, the tight yawed box around its wheel cylinder) that :meth:`Collider.move`
puts where that vehicle is now; :func:`wheel_gap` is the gap between two wheels.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from pydantic import Field, ValidationError

from rqd.config.base import Model

Vec3 = tuple[float, float, float]
PosLen = Annotated[float, Field(gt=0, le=1000)]


class Box(Model):
    """A solid box: centre [m] (ENU), full size along its own x, y, z [m], yaw [rad]."""

    center: tuple[float, float, float] = Field(..., description="Centre, world ENU [m]")
    size: tuple[PosLen, PosLen, PosLen] = Field(..., description="Full edge lengths [m]")
    yaw: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi,
                       description="Rotation about world +z [rad]")
    name: str = Field("box", min_length=1, max_length=64)


class World(Model):
    """A floor at z = 0 and a set of boxes."""

    name: str = Field("floor", min_length=1, max_length=64)
    boxes: tuple[Box, ...] = ()


def wall(start: tuple[float, float], end: tuple[float, float], height: float = 0.5,
         thickness: float = 0.05, name: str = "wall") -> Box:
    """A wall [m] standing on the floor from ``start`` to ``end`` (x, y), centred on that line."""
    dx, dy = end[0] - start[0], end[1] - start[1]
    length = math.hypot(dx, dy)
    if length <= 0.0:
        raise ValueError("wall: start and end must differ")
    return Box(center=((start[0] + end[0]) / 2, (start[1] + end[1]) / 2, height / 2),
               size=(length, thickness, height), yaw=math.atan2(dy, dx), name=name)


def load_world(path: str | Path) -> World:
    """Read a World from a TOML file (``name``, ``[[boxes]]`` tables); clear errors."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: world file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{p}: cannot read world: {e}") from None
    try:
        return World.model_validate(data)
    except ValidationError as e:
        msgs = "; ".join(f"{'.'.join(str(x) for x in er['loc'])}: {er['msg']}"
                         for er in e.errors())
        raise ValueError(f"{p}: {msgs}") from None


def tunnel(width: float = 0.18, length: float = 0.5, height: float = 0.4,
           wall: float = 0.05, start: float = 0.5, yaw: float = 0.0) -> World:
    """Experiment 4: two walls leaving a gap ``width`` [m] over ``length`` [m].

    The gap is centred on the line through the origin along ``yaw``; it begins ``start`` [m]
    ahead of the origin.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    mid = start + length / 2.0
    off = width / 2.0 + wall / 2.0
    boxes = []
    for side, name in ((1.0, "tunnel-left"), (-1.0, "tunnel-right")):
        x, y = mid, side * off
        boxes.append(Box(center=(c * x - s * y, s * x + c * y, height / 2.0),
                         size=(length, wall, height), yaw=yaw, name=name))
    return World(name="tunnel", boxes=tuple(boxes))


def obstacle(distance: float = 1.0, size: Vec3 = (0.4, 0.8, 0.3), yaw: float = 0.0) -> World:
    """Experiment 7: a box to fly over, ``distance`` [m] ahead of the origin along ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return World(name="obstacle", boxes=(Box(center=(c * distance, s * distance, size[2] / 2.0),
                                             size=size, yaw=yaw, name="obstacle"),))


@dataclass(frozen=True)
class Hit:
    """An overlap of the vehicle with a box."""

    box: int
    """Index of the box in ``World.boxes``."""
    depth: float
    """Penetration depth along ``normal`` [m]."""
    normal: Vec3
    """Unit vector from the box towards the vehicle (world) [-]."""
    point: Vec3
    """Contact point (world) [m]: the vehicle's deepest point, clamped onto the box."""


def body_axis(q: tuple[float, float, float, float]) -> Vec3:
    """The body z axis in the world of the attitude quaternion ``q`` = [w, x, y, z] (body FLU
    to world ENU): the wheel cylinder's axis."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _reach(axis: Vec3, d: Vec3, radius: float, half_width: float) -> float:
    """Half extent of the wheel cylinder (unit ``axis``) along unit direction ``d`` [m]."""
    a = axis[0] * d[0] + axis[1] * d[1] + axis[2] * d[2]
    return radius * math.sqrt(max(0.0, 1.0 - a * a)) + half_width * abs(a)


def wheel_box(center: Vec3, axis: Vec3, radius: float, half_width: float,
              name: str = "vehicle") -> Box:
    """The box around a wheel cylinder (radius ``radius``, half thickness ``half_width`` [m],
    centre ``center``, unit axis ``axis``, world): yawed to the axis' horizontal direction, as
    tight as a box with only a yaw can be (exact for an upright or a flat wheel)."""
    nx, ny, nz = axis
    s = math.hypot(nx, ny)
    yaw = math.atan2(ny, nx) if s > 1e-9 else 0.0
    ex = radius * abs(nz) + half_width * s
    ez = radius * s + half_width * abs(nz)
    return Box(center=center, size=(2 * ex, 2 * radius, 2 * ez), yaw=yaw, name=name)


def wheel_gap(a: Vec3, axis_a: Vec3, b: Vec3, axis_b: Vec3, radius: float,
              half_width: float) -> tuple[float, float]:
    """(centre distance, gap) [m] of two wheel cylinders: the gap is along the line of their
    centres (the distance minus both half extents along it), a lower bound of the true gap
    when positive; <= 0 means their shadows on that line overlap, not necessarily contact."""
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist < 1e-12:
        return 0.0, -2.0 * radius
    d = (dx / dist, dy / dist, dz / dist)
    return dist, dist - _reach(axis_a, d, radius, half_width) - _reach(axis_b, d, radius,
                                                                        half_width)


@dataclass(frozen=True)
class _BoxGeom:
    cx: float
    cy: float
    cz: float
    hx: float
    hy: float
    hz: float
    c: float
    s: float
    reach: float


class Collider:
    """Precomputed box geometry for fast per-step collision checks."""

    def __init__(self, world: World, radius: float, half_width: float) -> None:
        self.world = world
        self.radius = radius
        self.half_width = half_width
        self._boxes = [self._geom(b) for b in world.boxes]

    def _geom(self, b: Box) -> _BoxGeom:
        return _BoxGeom(b.center[0], b.center[1], b.center[2], b.size[0] / 2, b.size[1] / 2,
                        b.size[2] / 2, math.cos(b.yaw), math.sin(b.yaw),
                        math.sqrt((b.size[0] / 2) ** 2 + (b.size[1] / 2) ** 2
                                  + (b.size[2] / 2) ** 2)
                        + math.hypot(self.radius, self.half_width))

    def move(self, index: int, box: Box) -> None:
        """Box ``index`` of the world is now ``box`` (a moving obstacle: another vehicle). Its
        name stays the world's (contact events name ``World.boxes[index]``)."""
        if not 0 <= index < len(self._boxes):
            raise IndexError(f"no box {index} to move (the world has {len(self._boxes)})")
        self._boxes[index] = self._geom(box)

    @property
    def empty(self) -> bool:
        """True when there is nothing but the floor."""
        return not self._boxes

    def collide(self, cg: Vec3, axis: Vec3) -> list[Hit]:
        """Boxes the cylinder at ``cg`` with unit axis ``axis`` (world) overlaps."""
        out: list[Hit] = []
        px, py, pz = cg
        nx, ny, nz = axis
        r, hw = self.radius, self.half_width
        for k, b in enumerate(self._boxes):
            dx, dy, dz = px - b.cx, py - b.cy, pz - b.cz
            if dx * dx + dy * dy + dz * dz > b.reach * b.reach:
                continue
            # into the box frame
            lx = b.c * dx + b.s * dy
            ly = -b.s * dx + b.c * dy
            ax = b.c * nx + b.s * ny
            ay = -b.s * nx + b.c * ny
            best = math.inf
            bi = -1
            for i, (d, a, h) in enumerate(((lx, ax, b.hx), (ly, ay, b.hy), (dz, nz, b.hz))):
                ext = r * math.sqrt(max(0.0, 1.0 - a * a)) + hw * abs(a)
                pen = h + ext - abs(d)
                if pen <= 0.0:
                    best = -1.0
                    break
                if pen < best:
                    best, bi = pen, i
            if best <= 0.0:
                continue
            # unit normal (box -> vehicle) in the box frame, then world
            ln = [0.0, 0.0, 0.0]
            ln[bi] = 1.0 if (lx, ly, dz)[bi] >= 0 else -1.0
            wx = b.c * ln[0] - b.s * ln[1]
            wy = b.s * ln[0] + b.c * ln[1]
            wz = ln[2]
            # the cylinder's support point towards the box (-normal)
            dn = -(nx * wx + ny * wy + nz * wz)
            sx, sy, sz = -wx - dn * nx, -wy - dn * ny, -wz - dn * nz
            sn = math.sqrt(sx * sx + sy * sy + sz * sz)
            qx, qy, qz = px, py, pz
            if sn > 1e-9:
                qx, qy, qz = qx + r * sx / sn, qy + r * sy / sn, qz + r * sz / sn
            sg = hw if dn >= 0 else -hw
            qx, qy, qz = qx + sg * nx, qy + sg * ny, qz + sg * nz
            # clamp onto the box (edge and corner contacts), back to the world
            ex, ey, ez = qx - b.cx, qy - b.cy, qz - b.cz
            bx = min(b.hx, max(-b.hx, b.c * ex + b.s * ey))
            by = min(b.hy, max(-b.hy, -b.s * ex + b.c * ey))
            bz = min(b.hz, max(-b.hz, ez))
            point = (b.cx + b.c * bx - b.s * by, b.cy + b.s * bx + b.c * by, b.cz + bz)
            out.append(Hit(k, best, (wx, wy, wz), point))
        return out
