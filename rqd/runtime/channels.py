"""The typed channels of the live Foxglove view and the flight log, built by pure functions
of the state message (``rqd.pipeline.tick.state_message``), the tick's controller preview and the
static scene (vehicle, world): no I/O, no clock, no memory (the wheel angle is the caller's).

Frames (Foxglove ``/tf``): ``world`` (ENU, z up), ``body`` (FLU: world -> body is the state's
position and attitude), ``wheel`` (the body turned about its own z axis, the wheel's axle,
by the wheel angle: the rim turns in the live view as it turns on the vehicle).

Well-known Foxglove schemas (protobuf, as the SDK encodes them): ``/tf``
(foxglove.FrameTransforms), ``/pose`` (foxglove.PoseInFrame), ``/scene``
(foxglove.SceneUpdate), ``/event`` (foxglove.Log). Numeric JSON channels for plots:
``/plot/tracking``, ``/plot/theta``, ``/plot/battery``, ``/plot/loop``, ``/plot/status``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)

from rqd.config.vehicle import Vehicle
from rqd.controllers.frames import quat_from_euler
from rqd.controllers.mixer import rotor_positions
from rqd.controllers.mpc import rollout
from rqd.pipeline.dispatch import Preview

WORLD, BODY, WHEEL = "world", "body", "wheel"


class Box(Protocol):
    """An obstacle as the scene draws it (a scenario world's box: ``rqd.drivers.fake.world``;
    not imported, so the daemon loads nothing of the simulation)."""

    @property
    def center(self) -> tuple[float, float, float]: ...
    @property
    def size(self) -> tuple[float, float, float]: ...
    @property
    def yaw(self) -> float: ...
    @property
    def name(self) -> str: ...

PLOTS: dict[str, tuple[str, dict[str, str]]] = {
    "/plot/tracking": ("rqd.plot.Tracking", {
        "along_cm": "along-track error [cm]", "cross_cm": "cross-track error [cm]",
        "distance_cm": "distance to the reference [cm]", "yaw_deg": "heading error [deg]"}),
    "/plot/theta": ("rqd.plot.Theta", {
        "theta_deg": "pivot angle theta [deg] (0 flat, 90 upright)",
        "reference_deg": "theta's reference in a transition [deg]"}),
    "/plot/battery": ("rqd.plot.Battery", {
        "voltage": "pack voltage [V]", "current": "pack current [A]",
        "remaining_pct": "charge remaining [%]", "watts": "electrical power [W]"}),
    "/plot/loop": ("rqd.plot.Loop", {
        "period_ms": "loop period [ms]", "late_median_ms": "median lateness [ms]",
        "late_p99_ms": "p99 lateness [ms]", "missed": "missed deadlines [-]"}),
    "/plot/status": ("rqd.plot.Status", {
        "mode": "mode", "substate": "substate", "failsafe": "failsafes active ('none')",
        "armed": "armed"}),
}
"""Numeric channels: topic -> (schema name, field -> description with unit)."""

_STRING_FIELDS = {"mode", "substate", "failsafe"}

TOPICS: dict[str, str] = {
    "/tf": "foxglove.FrameTransforms",
    "/pose": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
    "/event": "foxglove.Log",
    **{k: v[0] for k, v in PLOTS.items()},
}
"""Every typed channel: topic -> schema name."""

ARROW_PER_NEWTON = 0.02
"""Thrust arrow length per newton [m/N]: hover (about 3.7 N a rotor) draws 7 cm."""
_FORWARD = (0.15, 0.75, 0.25)
_REVERSE = (0.9, 0.2, 0.15)


@dataclass(frozen=True)
class Other:
    """Another vehicle of a fleet, as the scene draws it."""

    vid: str
    position: tuple[float, float, float]
    """[m] world ENU."""
    orientation: tuple[float, float, float, float]
    """Its body's attitude, quaternion [w, x, y, z] (body FLU -> world ENU)."""


@dataclass(frozen=True)
class Extras:
    """What the state message does not carry: the MPC's preview and the other vehicles."""

    preview: Preview | None = None
    others: tuple[Other, ...] = ()


NO_EXTRAS = Extras()


@dataclass(frozen=True)
class Scene:
    """The static part of the scene: the vehicle (wheel, rotors) and the world's boxes."""

    vehicle: Vehicle
    boxes: tuple[Box, ...] = ()
    vid: str = "rq1"
    entities: tuple[SceneEntity, ...] = field(default=(), compare=False)
    """Entities that never change, built once by :func:`scene_for`."""


# -- helpers ---------------------------------------------------------------------------------
def stamp(t: float) -> Timestamp:
    """A Foxglove timestamp of t [s] (the daemon's clock)."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"timestamp must be finite and >= 0 s (got {t})")
    sec = int(t)
    return Timestamp(sec, min(round((t - sec) * 1e9), 999_999_999))


def _quat(wxyz: Sequence[float]) -> Quaternion:
    w, x, y, z = (float(v) for v in wxyz)
    return Quaternion(x=x, y=y, z=z, w=w)


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0,
          q: Sequence[float] = (1.0, 0.0, 0.0, 0.0)) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(q))


def _points(xy: np.ndarray, z: float) -> list[Point3]:
    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in np.asarray(xy).tolist()]


def body_pose(state: dict[str, Any]) -> tuple[list[float], tuple[float, float, float, float]] | None:
    """(position [m], attitude quaternion [w, x, y, z]) of the body in the world, or None when
    the state has no position or attitude."""
    pos, att = state.get("position"), state.get("attitude")
    if pos is None or att is None or None in pos or None in att:
        return None
    return [float(v) for v in pos], quat_from_euler(float(att[0]), float(att[1]), float(att[2]))


def wheel_angle(previous: float, omega: float | None, dt: float) -> float:
    """The wheel angle [rad] about the body's z axis ``dt`` [s] after ``previous``, turning at
    the wheel's spin rate ``omega`` [rad/s] (positive rolls forward: the rim's front goes
    down, a negative turn about body z, which points out of the right side upright)."""
    if omega is None or not math.isfinite(omega) or not math.isfinite(dt) or dt <= 0:
        return previous
    return math.remainder(previous - omega * dt, 2 * math.pi)


# -- typed messages --------------------------------------------------------------------------
def frame_transforms(t: float, state: dict[str, Any], angle: float) -> FrameTransforms | None:
    """world -> body -> wheel at t [s], the wheel turned by ``angle`` [rad]; None without a
    pose."""
    bp = body_pose(state)
    if bp is None:
        return None
    pos, q = bp
    ts = stamp(t)
    half = 0.5 * angle
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=BODY,
                       translation=Vector3(x=pos[0], y=pos[1], z=pos[2]), rotation=_quat(q)),
        FrameTransform(timestamp=ts, parent_frame_id=BODY, child_frame_id=WHEEL,
                       translation=Vector3(x=0.0, y=0.0, z=0.0),
                       rotation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))),
    ])


def pose_in_frame(t: float, state: dict[str, Any]) -> PoseInFrame | None:
    """The body's pose in the world at t [s]; None without a pose."""
    bp = body_pose(state)
    if bp is None:
        return None
    pos, q = bp
    return PoseInFrame(timestamp=stamp(t), frame_id=WORLD, pose=_pose(pos[0], pos[1], pos[2], q))


_LEVELS = {"debug": LogLevel.Debug, "info": LogLevel.Info, "warning": LogLevel.Warning,
           "error": LogLevel.Error, "critical": LogLevel.Fatal}


def event_log(ev: dict[str, Any]) -> Log:
    """An rqd event ``{t, level, kind, message, ...}`` as a foxglove.Log (name ``rqd.KIND``)."""
    t = ev.get("t", 0.0)
    t = float(t) if isinstance(t, int | float) and math.isfinite(t) and t >= 0 else 0.0
    kind = str(ev.get("kind", "event"))
    return Log(timestamp=stamp(t), level=_LEVELS.get(str(ev.get("level")), LogLevel.Unknown),
               message=f"{kind}: {ev.get('message', '')}", name=f"rqd.{kind}")


def _num(x: Any, scale: float = 1.0) -> float | None:
    return float(x) * scale if isinstance(x, int | float) and math.isfinite(x) else None


def plots(state: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The numeric channels of one state message: topic -> JSON message; a value not known
    is left out (Foxglove's plot draws no point for it), so that each field is a plain JSON-schema
    number (Foxglove Studio 1.x rejects ``["number", "null"]``)."""
    ref = state.get("reference") or {}
    err = ref.get("error") if ref.get("kind") == "path" else None
    tracking: dict[str, float | None] = {"along_cm": None, "cross_cm": None,
                                         "distance_cm": None, "yaw_deg": None}
    if err is not None and len(err) == 4:
        tracking = {"along_cm": _num(err[0], 100), "cross_cm": _num(err[1], 100),
                    "distance_cm": _num(math.hypot(err[0], err[1]), 100),
                    "yaw_deg": _num(err[3], 180 / math.pi)}
    bat = state.get("battery") or {}
    rem = _num(bat.get("remaining"))
    loop = state.get("loop") or {}
    fs = state.get("failsafes") or []
    out: dict[str, dict[str, Any]] = {
        "/plot/tracking": tracking,
        "/plot/theta": {"theta_deg": _num(state.get("theta"), 180 / math.pi),
                        "reference_deg": (_num(ref.get("theta"), 180 / math.pi)
                                          if ref.get("kind") == "transition" else None)},
        "/plot/battery": {"voltage": _num(bat.get("voltage")), "current": _num(bat.get("current")),
                          "remaining_pct": rem * 100 if rem is not None and rem <= 1 else rem,
                          "watts": _num((state.get("energy") or {}).get("watts"))},
        "/plot/loop": {"period_ms": _num(loop.get("period_s"), 1e3),
                       "late_median_ms": _num(loop.get("late_median_s"), 1e3),
                       "late_p99_ms": _num(loop.get("late_p99_s"), 1e3),
                       "missed": _num(loop.get("missed"))},
        "/plot/status": {"mode": str(state.get("mode", "")),
                         "substate": str(state.get("substate", "")),
                         "failsafe": ",".join(str(f) for f in fs) if fs else "none",
                         "armed": bool(state.get("armed", False))},
    }
    return {topic: {k: v for k, v in msg.items() if v is not None} for topic, msg in out.items()}


def plot_schema(topic: str) -> dict[str, Any]:
    """The JSON schema of a numeric channel (a field not known is absent, never null)."""
    name, fields = PLOTS[topic]
    props: dict[str, Any] = {}
    for k, desc in fields.items():
        kind = ("string" if k in _STRING_FIELDS else "boolean" if k == "armed"
                else "number")
        props[k] = {"type": kind, "description": desc}
    return {"title": name, "type": "object", "properties": props}


# -- the scene -------------------------------------------------------------------------------
def _wheel_entity(vehicle: Vehicle, ts: Timestamp, segments: int = 48) -> SceneEntity:
    """The rim as a band of the wheel's radius and width, in the wheel frame (its axle z),
    with three spokes so that its turning shows."""
    g = vehicle.geometry
    r, hw = g.wheel_radius, 0.5 * g.width_rolling
    a = np.linspace(0.0, 2 * math.pi, segments + 1)
    cx, cy = (r * np.cos(a)).tolist(), (r * np.sin(a)).tolist()
    tri: list[Point3] = []
    for i in range(segments):
        p00 = Point3(x=cx[i], y=cy[i], z=-hw)
        p01 = Point3(x=cx[i], y=cy[i], z=hw)
        p10 = Point3(x=cx[i + 1], y=cy[i + 1], z=-hw)
        p11 = Point3(x=cx[i + 1], y=cy[i + 1], z=hw)
        tri += [p00, p10, p11, p00, p11, p01]
    spokes: list[Point3] = []
    for k in range(3):
        ang = 2 * math.pi * k / 3
        spokes += [Point3(x=0.0, y=0.0, z=0.0),
                   Point3(x=r * math.cos(ang), y=r * math.sin(ang), z=0.0)]
    edges = [LinePrimitive(type=LinePrimitiveLineType.LineLoop, thickness=0.004,
                           points=[Point3(x=x, y=y, z=z) for x, y in zip(cx[:-1], cy[:-1],
                                                                            strict=True)],
                           color=_color((0.1, 0.1, 0.1)))
             for z in (-hw, hw)]
    marks = LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.006, points=spokes,
                          color=_color((0.95, 0.55, 0.1)))
    return SceneEntity(timestamp=ts, frame_id=WHEEL, id="wheel", frame_locked=True,
                       triangles=[TriangleListPrimitive(pose=_pose(), points=tri,
                                                        color=_color((0.3, 0.3, 0.35), 0.45))],
                       lines=[*edges, marks])


def _box_entities(boxes: Sequence[Box], ts: Timestamp) -> list[SceneEntity]:
    return [SceneEntity(timestamp=ts, frame_id=WORLD, id=f"obstacle/{i}/{b.name}",
                        cubes=[CubePrimitive(pose=_pose(b.center[0], b.center[1], b.center[2],
                                                        quat_from_euler(0.0, 0.0, b.yaw)),
                                             size=Vector3(x=b.size[0], y=b.size[1], z=b.size[2]),
                                             color=_color((0.55, 0.5, 0.45), 0.8))])
            for i, b in enumerate(boxes)]


def scene_for(vehicle: Vehicle, boxes: Sequence[Box] = (), vid: str = "rq1") -> Scene:
    """The static scene with its never-changing entities built once."""
    ts = stamp(0.0)
    return Scene(vehicle, tuple(boxes), vid, (_wheel_entity(vehicle, ts),
                                              *_box_entities(boxes, ts)))


def rotor_thrusts(state: dict[str, Any], vehicle: Vehicle) -> list[float | None]:
    """Each rotor's thrust [N], signed (negative: reversed): rqd's command when it commands
    the rotors (rolling, transitions), else from the ESC's rpm through k_f (flying)."""
    out: list[float | None] = []
    for r in (state.get("rotors") or [])[:4]:
        f = _num(r.get("thrust"))
        if f is None and (rpm := _num(r.get("rpm"))) is not None:
            w = rpm * 2 * math.pi / 60
            f = math.copysign(vehicle.rotor.k_f * w * w, w)
        out.append(f)
    return out + [None] * (4 - len(out))


def _rotor_entity(state: dict[str, Any], vehicle: Vehicle, ts: Timestamp) -> SceneEntity:
    """Rotor discs and thrust arrows in the body frame: length |F| x ARROW_PER_NEWTON along
    body +z (forward thrust, green) or -z (reversed, red); brighter the harder."""
    pos = rotor_positions(vehicle)
    arrows: list[ArrowPrimitive] = []
    discs: list[CylinderPrimitive] = []
    d = vehicle.power.prop_diameter
    up = (math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0)  # arrow x -> body +z
    down = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # arrow x -> body -z
    fmax = max(vehicle.rotor.thrust_max, vehicle.rotor.thrust_rev_max)
    for (x, y), f in zip(pos.tolist(), rotor_thrusts(state, vehicle), strict=True):
        discs.append(CylinderPrimitive(pose=_pose(x, y, 0.0), size=Vector3(x=d, y=d, z=0.004),
                                       bottom_scale=1.0, top_scale=1.0,
                                       color=_color((0.2, 0.2, 0.8), 0.25)))
        if f is None or abs(f) < 1e-3:
            continue
        length = abs(f) * ARROW_PER_NEWTON
        base = _FORWARD if f > 0 else _REVERSE
        k = 0.4 + 0.6 * min(1.0, abs(f) / fmax)
        arrows.append(ArrowPrimitive(pose=_pose(x, y, 0.0, q=up if f > 0 else down),
                                     shaft_length=0.75 * length, shaft_diameter=0.008,
                                     head_length=0.25 * length, head_diameter=0.02,
                                     color=_color((base[0] * k, base[1] * k, base[2] * k))))
    return SceneEntity(timestamp=ts, frame_id=BODY, id="rotors", frame_locked=True,
                       arrows=arrows, cylinders=discs)


def _line(ts: Timestamp, eid: str, xy: np.ndarray, z: float, rgb: tuple[float, float, float],
          thickness: float) -> SceneEntity:
    return SceneEntity(timestamp=ts, frame_id=WORLD, id=eid, lines=[
        LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=thickness,
                      points=_points(xy, z), color=_color(rgb))])


def _corridor_entity(pv: Preview, ts: Timestamp) -> SceneEntity | None:
    c = pv.corridor
    if c is None:
        return None
    (x0, y0), (x1, y1) = c.start, c.end
    length = math.hypot(x1 - x0, y1 - y0)
    if length <= 0:
        return None
    yaw = math.atan2(y1 - y0, x1 - x0)
    nx, ny = -math.sin(yaw), math.cos(yaw)
    q = quat_from_euler(0.0, 0.0, yaw)
    mx, my = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    walls = [CubePrimitive(pose=_pose(mx + s * nx * c.width / 2, my + s * ny * c.width / 2,
                                      0.1, q=q),
                           size=Vector3(x=length, y=0.004, z=0.2),
                           color=_color((0.95, 0.8, 0.1), 0.35)) for s in (-1.0, 1.0)]
    return SceneEntity(timestamp=ts, frame_id=WORLD, id="corridor", cubes=walls)


def _others(others: Sequence[Other], vehicle: Vehicle, ts: Timestamp) -> list[SceneEntity]:
    g = vehicle.geometry
    out = []
    for o in others:
        q = o.orientation
        out.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id=f"vehicle/{o.vid}",
            cylinders=[CylinderPrimitive(pose=_pose(o.position[0], o.position[1], o.position[2], q),
                                         size=Vector3(x=2 * g.wheel_radius, y=2 * g.wheel_radius,
                                                      z=g.width_rolling),
                                         bottom_scale=1.0, top_scale=1.0,
                                         color=_color((0.2, 0.5, 0.9), 0.5))],
            texts=[TextPrimitive(pose=_pose(o.position[0], o.position[1],
                                            o.position[2] + g.wheel_radius + 0.1),
                                 billboard=True, font_size=14.0, scale_invariant=True,
                                 color=_color((1.0, 1.0, 1.0)), text=o.vid)]))
    return out


def scene_update(t: float, state: dict[str, Any], scene: Scene,
                 extras: Extras = NO_EXTRAS) -> SceneUpdate:
    """The whole scene at t [s]: the wheel and rotors (their frames come from ``/tf``), the
    obstacles, and while rolling the path, the reference over the horizon, the MPC's predicted
    horizon and the corridor; a flight setpoint as a sphere; the other vehicles of a fleet.
    Entities that are not there this time are deleted (the update is complete)."""
    ts = stamp(t)
    ents: list[SceneEntity] = list(scene.entities)
    ents.append(_rotor_entity(state, scene.vehicle, ts))
    gone: list[str] = []
    pv = extras.preview
    if pv is not None:
        ents.append(_line(ts, "path", pv.path, 0.002, (0.6, 0.6, 0.6), 0.006))
        ents.append(_line(ts, "horizon/reference", pv.reference, 0.006, (0.95, 0.6, 0.1),
                          0.01))
        ents.append(_line(ts, "horizon/predicted", rollout(pv.start, pv.plan, pv.dt), 0.01,
                          (0.85, 0.1, 0.85), 0.012))
        cor = _corridor_entity(pv, ts)
        if cor is not None:
            ents.append(cor)
        else:
            gone.append("corridor")
    else:
        gone += ["path", "horizon/reference", "horizon/predicted", "corridor"]
    ref = state.get("reference") or {}
    target = ref.get("target") if ref.get("kind") not in (None, "path", "transition") else None
    if target is not None and len(target) == 3 and None not in target:
        ents.append(SceneEntity(timestamp=ts, frame_id=WORLD, id="setpoint", spheres=[
            SpherePrimitive(pose=_pose(float(target[0]), float(target[1]), float(target[2])),
                            size=Vector3(x=0.05, y=0.05, z=0.05),
                            color=_color((0.1, 0.8, 0.9), 0.8))]))
    else:
        gone.append("setpoint")
    ents += _others(extras.others, scene.vehicle, ts)
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts,
                                                      type=SceneEntityDeletionType.MatchingId,
                                                      id=i) for i in gone],
                       entities=ents)
