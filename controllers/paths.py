"""Rolling paths: the Zenoh PATH models, their geometry and the MPC's reference horizon.

A path is a chain of lines and circular arcs (piecewise-constant curvature): a circle is one
endless arc, a line one segment, a waypoint polyline gets fillets of radius
``controllers.paths.corner_radius`` at its corners. A trapezoidal speed profile (accel and decel
limits from ``controllers.paths``; starting from the vehicle's current speed, stopping at the
end of a finite path) gives arc length s(t). The reference at time t is the point at s(t):
state [p_x, p_y, v, yaw] and feed-forward input [a, w] = [dv/dt, v * curvature], so tracking a
circle does not pay R for the circle's own yaw rate. Yaw is continuous (not wrapped) along a
path. Units: m, m/s, m/s^2, rad, rad/s, s.

The pydantic models match ``roll {path: PATH}`` in the interface contract:
``{"kind": "circle", "radius", "clockwise", "speed", "center"?}``,
``{"kind": "line", "from", "to", "speed"}``, ``{"kind": "waypoints", "points", "speed"}``;
each may carry ``"corridor": {"start": [x, y], "end": [x, y], "width": W}`` (experiment 4's
tunnel: the MPC holds the upright footprint between walls W apart along that centre line).
Pass ``context={"speed_max": ...}`` (or use :func:`parse_path`) to bound the speed by the
MPC's limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from itertools import pairwise
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationInfo, field_validator

from rqd.config.controllers import Controllers

F64 = NDArray[np.float64]

COORD_MAX = 1.0e4  # m, sanity bound on coordinates in a request
SPEED_CAP = 10.0  # m/s, the config schema's own bound on mpc.speed_max

Coord = Annotated[float, Field(ge=-COORD_MAX, le=COORD_MAX)]
Point = tuple[Coord, Coord]


class Corridor(BaseModel):
    """A straight gap to roll through: centre line ``start`` -> ``end`` [m], wall-to-wall
    ``width`` [m] (becomes :class:`rqd.controllers.corridor.CorridorSpec` for the MPC)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    start: Point = Field(..., description="Centre line start [x, y] [m]")
    end: Point = Field(..., description="Centre line end [x, y] [m]")
    width: float = Field(..., gt=0, le=100, description="Wall-to-wall width [m]")

    @field_validator("end")
    @classmethod
    def _length(cls, v: Point, info: ValidationInfo) -> Point:
        f = info.data.get("start")
        if f is not None and math.hypot(v[0] - f[0], v[1] - f[1]) < 1e-3:
            raise ValueError("corridor 'start' and 'end' must be at least 1 mm apart")
        return v


class _PathModel(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False,
                              populate_by_name=True)

    speed: float = Field(..., gt=0, le=SPEED_CAP, description="Cruise speed [m/s]")
    corridor: Corridor | None = Field(None, description="Hold the vehicle inside this gap")

    @field_validator("speed")
    @classmethod
    def _speed_bound(cls, v: float, info: ValidationInfo) -> float:
        ctx = info.context
        if isinstance(ctx, dict) and "speed_max" in ctx and v > float(ctx["speed_max"]):
            raise ValueError(f"speed {v} m/s is above the rolling limit {ctx['speed_max']} m/s")
        return v


class CirclePath(_PathModel):
    """A circle run forever; without ``center`` it passes through the current position,
    tangent to the current heading."""

    kind: Literal["circle"]
    radius: float = Field(..., gt=0, le=100, description="Radius [m]")
    clockwise: bool = Field(False, description="Direction seen from above")
    center: Point | None = Field(None, description="Centre [x, y] [m]")


class LinePath(_PathModel):
    """A straight run from ``from`` to ``to``, stopping at ``to``."""

    kind: Literal["line"]
    from_: Point = Field(..., alias="from", description="Start [x, y] [m]")
    to: Point = Field(..., description="End [x, y] [m]")

    @field_validator("to")
    @classmethod
    def _length(cls, v: Point, info: ValidationInfo) -> Point:
        f = info.data.get("from_")
        if f is not None and math.hypot(v[0] - f[0], v[1] - f[1]) < 1e-3:
            raise ValueError("'from' and 'to' must be at least 1 mm apart")
        return v


class WaypointPath(_PathModel):
    """A polyline through ``points`` with rounded corners, stopping at the last point."""

    kind: Literal["waypoints"]
    points: list[Point] = Field(..., min_length=2, max_length=1000,
                                description="Points [x, y] [m]")

    @field_validator("points")
    @classmethod
    def _distinct(cls, v: list[Point]) -> list[Point]:
        for i in range(1, len(v)):
            if math.hypot(v[i][0] - v[i - 1][0], v[i][1] - v[i - 1][1]) < 1e-3:
                raise ValueError(f"points {i - 1} and {i} are less than 1 mm apart")
        return v


PathSpec = Annotated[CirclePath | LinePath | WaypointPath, Field(discriminator="kind")]
_ADAPTER: TypeAdapter[CirclePath | LinePath | WaypointPath] = TypeAdapter(PathSpec)


def parse_path(data: Any, speed_max: float | None = None) -> CirclePath | LinePath | WaypointPath:
    """Validate a PATH (dict or JSON string); raises pydantic.ValidationError naming the field."""
    ctx = {"speed_max": speed_max} if speed_max is not None else None
    if isinstance(data, str | bytes):
        return _ADAPTER.validate_json(data, context=ctx)
    return _ADAPTER.validate_python(data, context=ctx)


# --- geometry -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Segment:
    """A line (curvature 0) or arc from (x0, y0) at heading yaw0, of given length [m]."""

    x0: float
    y0: float
    yaw0: float
    curvature: float
    """Signed [1/m], positive turning left (counter-clockwise)."""
    length: float
    """[m]; math.inf for an endless circle."""


def _seg_points(seg: Segment, s: F64) -> tuple[F64, F64, F64]:
    """x, y, yaw at arc lengths s (local to the segment)."""
    yaw = seg.yaw0 + seg.curvature * s
    if abs(seg.curvature) < 1e-12:
        return seg.x0 + s * math.cos(seg.yaw0), seg.y0 + s * math.sin(seg.yaw0), yaw
    r = 1.0 / seg.curvature
    x = seg.x0 + r * (np.sin(yaw) - math.sin(seg.yaw0))
    y = seg.y0 - r * (np.cos(yaw) - math.cos(seg.yaw0))
    return x, y, yaw


def _seg_end(seg: Segment) -> tuple[float, float, float]:
    x, y, yaw = _seg_points(seg, np.array([seg.length]))
    return float(x[0]), float(y[0]), float(yaw[0])


# --- speed profile ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SpeedProfile:
    """Trapezoidal speed along arc length: v0 -> cruise at ``accel``, cruise, -> 0 at ``decel``.

    Times relative to the start of the path [s]; ``length`` may be math.inf (no stop).
    """

    v0: float
    cruise: float
    accel: float
    decel: float
    length: float

    @cached_property
    def phases(self) -> tuple[float, float, float, float, float, float]:
        """:meth:`_phases`, computed once (the profile is frozen)."""
        return self._phases()

    def _phases(self) -> tuple[float, float, float, float, float, float]:
        """(t1, a1, t2, t3, d3, vpeak): ramp time and signed accel, cruise time, stop time."""
        v0, vc, a, d, big_l = self.v0, self.cruise, self.accel, self.decel, self.length
        a1 = a if vc >= v0 else -d
        t1 = abs(vc - v0) / a if vc >= v0 else (v0 - vc) / d
        s1 = 0.5 * (v0 + vc) * t1
        if math.isinf(big_l):
            return t1, a1, math.inf, 0.0, d, vc
        s3 = vc * vc / (2 * d)
        if s1 + s3 <= big_l:
            return t1, a1, (big_l - s1 - s3) / vc, vc / d, d, vc
        # no room to cruise: peak speed vp, or brake from v0 at once
        if v0 * v0 / (2 * d) >= big_l:
            d3 = v0 * v0 / (2 * big_l)
            return 0.0, 0.0, 0.0, v0 / d3, d3, v0
        vp2 = (big_l + v0 * v0 / (2 * a)) / (1 / (2 * a) + 1 / (2 * d))
        vp = math.sqrt(max(vp2, v0 * v0))
        return (vp - v0) / a, a, 0.0, vp / d, d, vp

    def sample(self, tau: F64, ordered: bool = False) -> tuple[F64, F64, F64]:
        """(s, v, a) at times tau [s] since the start (clamped at 0). ``ordered``: tau is
        non-decreasing (a horizon), which allows the cruise-only shortcut (same values)."""
        tau = np.maximum(np.asarray(tau, dtype=float), 0.0)
        t1, a1, t2, t3, d3, vp = self.phases
        v0 = self.v0
        if ordered and tau.shape[0] and tau[0] >= t1 and tau[-1] < t1 + t2:
            # the whole of tau cruises: the general expressions below reduce to these
            # (each evaluated the same way, so the values are the same to the bit)
            s1 = v0 * t1 + 0.5 * a1 * t1 * t1
            sc = s1 + vp * (tau - t1)
            if math.isfinite(self.length):
                sc = np.minimum(sc, self.length)
            return sc, np.full(tau.shape, v0 + a1 * t1), np.zeros(tau.shape)
        s1 = v0 * t1 + 0.5 * a1 * t1 * t1
        s2 = s1 + vp * (t2 if math.isfinite(t2) else 0.0)
        # phase 1
        t = np.minimum(tau, t1)
        s = v0 * t + 0.5 * a1 * t * t
        v = v0 + a1 * t
        acc = np.where(tau < t1, a1, 0.0)
        if math.isinf(t2):
            cr = np.maximum(tau - t1, 0.0)
            return s + vp * cr, v, acc
        # phase 2 (cruise)
        in2 = (tau >= t1) & (tau < t1 + t2)
        s = np.where(in2, s1 + vp * (tau - t1), s)
        # phase 3 (stop)
        t3l = np.clip(tau - t1 - t2, 0.0, t3)
        in3 = tau >= t1 + t2
        s = np.where(in3, s2 + vp * t3l - 0.5 * d3 * t3l * t3l, s)
        v = np.where(in3, np.maximum(vp - d3 * t3l, 0.0), v)
        acc = np.where(in3 & (tau < t1 + t2 + t3), -d3, acc)
        if math.isfinite(self.length):
            s = np.minimum(s, self.length)
        return s, v, acc

    @cached_property
    def duration(self) -> float:
        """Time to the stop [s] (inf for an endless path)."""
        t1, _, t2, t3, _, _ = self.phases
        return t1 + t2 + t3


@dataclass(frozen=True)
class Horizon:
    """The reference over an MPC horizon: times t_k = t + k dt, k = 0..N.

    x: (N+1, 4) [p_x, p_y, v, yaw]; u: (N, 2) feed-forward [a, w]; curvature: (N+1,) [1/m].
    """

    t: F64
    x: F64
    u: F64
    curvature: F64
    finished: bool


class Path:
    """A time-parametrised reference path built from a PATH model (see :func:`build_path`)."""

    def __init__(self, segments: list[Segment], profile: SpeedProfile, t0: float) -> None:
        self.segments = segments
        self.profile = profile
        self.t0 = t0
        lengths = np.array([s.length for s in segments])
        self._starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        self.length = float(np.sum(lengths))
        self._steps: dict[tuple[int, float], F64] = {}  # dt * arange(n + 1) per horizon

    def sample(self, times: F64, ordered: bool = False) -> tuple[F64, F64, F64]:
        """(x (n, 4), u (n, 2), curvature (n,)) at absolute times [s]; ``ordered``: the times
        are non-decreasing (see :meth:`SpeedProfile.sample`)."""
        s, v, a = self.profile.sample(np.asarray(times, dtype=float) - self.t0, ordered)
        n = s.shape[0]
        x = np.empty((n, 4))
        kap = np.empty(n)
        last = len(self.segments) - 1
        if last == 0:  # a circle or a line
            seg = self.segments[0]
            x[:, 0], x[:, 1], x[:, 3] = _seg_points(seg, s - self._starts[0])
            kap.fill(seg.curvature)
        else:
            idx = np.clip(np.searchsorted(self._starts, s, side="right") - 1, 0, last)
            # runs of one segment are slices (one run per segment for ordered times)
            cuts = np.flatnonzero(np.diff(idx)) + 1
            bounds = [0, *cuts.tolist(), n]
            for j0, j1 in pairwise(bounds):
                i = int(idx[j0])
                seg = self.segments[i]
                sl = slice(j0, j1)
                x[sl, 0], x[sl, 1], x[sl, 3] = _seg_points(seg, s[sl] - self._starts[i])
                kap[sl] = seg.curvature
        x[:, 2] = v
        u = np.empty((n, 2))
        u[:, 0] = a
        np.multiply(v, kap, out=u[:, 1])
        return x, u, kap

    def horizon(self, t: float, n: int, dt: float) -> Horizon:
        """Reference states at t + k dt (k = 0..n) and inputs for k = 0..n-1."""
        steps = self._steps.get((n, dt))
        if steps is None:
            if len(self._steps) > 8:
                self._steps.clear()
            steps = self._steps[(n, dt)] = np.asarray(dt * np.arange(n + 1), dtype=np.float64)
        times = np.asarray(t + steps, dtype=np.float64)
        x, u, kap = self.sample(times, ordered=True)
        return Horizon(t=times, x=x, u=u[:n], curvature=kap, finished=self.finished(t))

    def finished(self, t: float) -> bool:
        """True once a finite path's profile has stopped at its end."""
        return (t - self.t0) >= self.profile.duration


def _waypoint_segments(pts: list[tuple[float, float]], radius: float,
                       max_turn: float) -> list[Segment]:
    p = np.asarray(pts, dtype=float)
    d = np.diff(p, axis=0)
    lens = np.hypot(d[:, 0], d[:, 1])
    heads = np.arctan2(d[:, 1], d[:, 0])
    n = len(lens)
    turns = np.array([(heads[i + 1] - heads[i] + math.pi) % (2 * math.pi) - math.pi
                      for i in range(n - 1)])
    for i, phi in enumerate(turns):
        if abs(phi) > max_turn:
            raise ValueError(f"turn of {math.degrees(abs(phi)):.0f} deg at point {i + 1} is "
                             f"sharper than {math.degrees(max_turn):.0f} deg")
    # tangent lengths, radius reduced where segments are short
    tl = np.zeros(n + 1)
    rad = np.zeros(max(n - 1, 0))
    for i, phi in enumerate(turns):
        half = math.tan(abs(phi) / 2)
        if half < 1e-9:
            continue
        r = min(radius, 0.5 * lens[i] / half, 0.5 * lens[i + 1] / half)
        rad[i] = r
        tl[i + 1] = r * half
    segs: list[Segment] = []
    x, y, yaw = float(p[0, 0]), float(p[0, 1]), float(heads[0])
    for i in range(n):
        line_len = float(lens[i] - tl[i] - tl[i + 1])
        if line_len > 1e-9:
            seg = Segment(x, y, yaw, 0.0, line_len)
            segs.append(seg)
            x, y, yaw = _seg_end(seg)
        if i < n - 1 and rad[i] > 0:
            phi = float(turns[i])
            seg = Segment(x, y, yaw, math.copysign(1.0 / rad[i], phi), rad[i] * abs(phi))
            segs.append(seg)
            x, y, yaw = _seg_end(seg)
        elif i < n - 1:
            yaw += float(turns[i])
    return segs


def build_path(spec: CirclePath | LinePath | WaypointPath, cfg: Controllers,
               pose: tuple[float, float, float], t0: float, v0: float = 0.0) -> Path:
    """Geometry and speed profile for ``spec``, starting at time ``t0`` [s].

    ``pose`` is the vehicle's (x, y, yaw) [m, m, rad] (used by a circle without a centre and to
    keep the reference yaw continuous with the vehicle's); ``v0`` its speed [m/s]. Raises
    ValueError with a readable message when the path cannot be driven within the limits.
    """
    px, py, yaw = pose
    if not all(math.isfinite(v) for v in (px, py, yaw, v0, t0)):
        raise ValueError("vehicle pose, speed or time is not finite")
    pc = cfg.paths
    w_lim = pc.yaw_rate_fraction * cfg.mpc.yaw_rate_max
    if spec.speed > cfg.mpc.speed_max:
        raise ValueError(f"speed {spec.speed} m/s is above the rolling limit "
                         f"{cfg.mpc.speed_max} m/s")
    segs: list[Segment]
    if isinstance(spec, CirclePath):
        sign = -1.0 if spec.clockwise else 1.0
        kap = sign / spec.radius
        if spec.speed * abs(kap) > w_lim:
            raise ValueError(f"circle of radius {spec.radius} m at {spec.speed} m/s needs a "
                             f"yaw rate of {spec.speed / spec.radius:.2f} rad/s, above "
                             f"{w_lim:.2f} rad/s")
        if spec.center is None:
            cx = px - sign * spec.radius * math.sin(yaw)
            cy = py + sign * spec.radius * math.cos(yaw)
            y0 = yaw
        else:
            cx, cy = spec.center
            if math.hypot(px - cx, py - cy) < 1e-9:
                ang = yaw - sign * math.pi / 2
            else:
                ang = math.atan2(py - cy, px - cx)
            y0 = ang + sign * math.pi / 2
            # keep the reference yaw on the vehicle's branch
            y0 = yaw + ((y0 - yaw + math.pi) % (2 * math.pi) - math.pi)
        sx = cx + sign * spec.radius * math.sin(y0)
        sy = cy - sign * spec.radius * math.cos(y0)
        segs = [Segment(sx, sy, y0, kap, math.inf)]
        cruise = spec.speed
    else:
        pts = ([spec.from_, spec.to] if isinstance(spec, LinePath)
               else [tuple(q) for q in spec.points])
        segs = _waypoint_segments([(float(a), float(b)) for a, b in pts],
                                  pc.corner_radius, pc.max_turn)
        # shift the whole chain's yaw onto the vehicle's branch
        shift = 2 * math.pi * round((yaw - segs[0].yaw0) / (2 * math.pi))
        segs = [Segment(s.x0, s.y0, s.yaw0 + shift, s.curvature, s.length) for s in segs]
        kmax = max(abs(s.curvature) for s in segs)
        cruise = spec.speed if kmax == 0 else min(spec.speed, w_lim / kmax)
    total = float(sum(s.length for s in segs))
    prof = SpeedProfile(v0=min(max(v0, 0.0), cfg.mpc.speed_max), cruise=cruise,
                        accel=pc.accel, decel=pc.decel, length=total)
    return Path(segs, prof, t0)


def polyline(path: Path, spacing: float = 0.01, max_points: int = 2000) -> F64:
    """(M, 2) points [m] along ``path``, about ``spacing`` [m] apart (at most ``max_points``):
    what to draw of it. An endless circle is drawn once round."""
    if spacing <= 0 or max_points < 2:
        raise ValueError("polyline: spacing must be > 0 and max_points >= 2")
    lengths = [s.length if math.isfinite(s.length)
               else 2 * math.pi / max(abs(s.curvature), 1e-9) for s in path.segments]
    total = sum(lengths)
    step = max(spacing, total / (max_points - 1))
    parts: list[F64] = []
    for seg, length in zip(path.segments, lengths, strict=True):
        s = np.linspace(0.0, length, max(2, math.ceil(length / step) + 1))
        x, y, _ = _seg_points(seg, s)
        parts.append(np.column_stack([np.broadcast_to(x, s.shape), np.broadcast_to(y, s.shape)]))
    return np.vstack(parts)
