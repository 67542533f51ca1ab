"""A scripted pilot: experiment 1's hand-flying in ArduPilot Stabilize through MANUAL_CONTROL.

A scenario step ``verb = "pilot"`` with a ``[steps.pilot]`` table (:class:`PilotSpec`) is not a
request to rqd: it is the human with the RC transmitter. The pilot (a ground station with
MAVLink system id ``MAV_GCS_SYSID``, 255 by default) sends hover throttle, flips the flight
controller into STABILIZE, flies a roll and pitch waveform for ``duration`` seconds (sums of
sines under a smooth envelope, plus a weak position hold as a human pilot keeps the vehicle
over the same spot, all clipped to ``limit``) while holding its altitude with the throttle,
then flips back to GUIDED and hands the vehicle back to rqd.

An aggressive pilot (experiment 6's manual flight, the paper's run G3): with ``course`` set,
the pilot races from marker to marker (plan-view offsets from where it took over, cycled;
north/east or forward/right of the nose, ``course_frame``), as fast as ``speed`` and the lean
``limit`` allow, braking hard into each marker (and, with ``stop_speed``, turning back only
once stopped on it, or circling it for ``orbit_seconds`` with ``orbit_radius``) and punching
the throttle to each marker's height (``heights``; with ``climb_speed`` racing there and
braking as late as the thrust allows): back-and-forth dashes, climbs and dives at large
lean angles, as a human flies to empty a pack. With ``thrust_g`` (the vehicle's thrust over
weight, as the pilot knows it by feel) the pilot leans no further than full thrust still
holds the height at. The sticks act in the frame of the heading the flight controller holds
(the pilot leaves yaw alone), as ArduPilot's Stabilize reads them. The sines, if any, add on
top.

:class:`Pilot` is pure (time and observations come in, MAVLink field values go out); the
transports are :class:`rqd.sim.fast` (messages handed to the fake FC in-process) and
:class:`MavlinkPilot` (a pymavlink UDP client on the fake FC's port, real time). Angles are
ArduPilot's: roll right-down positive, pitch nose-up positive (FRD body, NED world) [rad].
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import Field, model_validator

from rqd.config.base import Model

STABILIZE = 0
ALT_HOLD = 2
GUIDED = 4
MODES = {"STABILIZE": STABILIZE, "ALT_HOLD": ALT_HOLD, "GUIDED": GUIDED}
GCS_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER
ENGAGE_SECONDS = 0.5  # s of hover throttle before the mode switch
SWITCH_RESEND = 0.5  # s between mode-switch messages until the heartbeat shows the mode
SWITCH_TIMEOUT = 5.0  # s to see the mode switch before the pilot gives up
G = 9.80665  # m/s^2, only to scale the pilot's own corrections (a human's feel, not physics)
LEAN_FLOOR = 0.35  # rad, the least lean a course pilot keeps to steer with while climbing
ORBIT_RADIAL_GAIN = 8.0  # 1/s^2, circling: pull per metre outside the circle
ORBIT_RADIAL_DAMPING = 4.0  # 1/s, circling: pull per m/s outward
ORBIT_GAIN = 3.0  # 1/s, circling: accel along the circle per m/s of speed error
ORBIT_LEAD = 0.12  # s, circling: the accel is aimed this far ahead (the FC's lag)
STOP_GAIN = 3.0  # 1/s, turn-back markers: speed per metre to go, near the marker
CLIMB_NEAR_GAIN = 2.0  # 1/s, racing heights: climb rate per metre to go, near the height


class Sine(Model):
    """One component of a stick waveform: amplitude * sin(2 pi t / period + phase)."""

    amplitude: float = Field(..., ge=0, le=1.0, description="[rad]")
    period: float = Field(..., gt=0.2, le=600, description="[s]")
    phase: float = Field(0.0, ge=-10, le=10, description="[rad]")


class PilotSpec(Model):
    """What the scripted pilot flies (``[steps.pilot]``)."""

    duration: float = Field(30.0, gt=0, le=3600, description="Hand-flying time [s]")
    rate: float = Field(50.0, ge=10, le=400, description="MANUAL_CONTROL rate [Hz]")
    mode: Literal["STABILIZE", "ALT_HOLD"] = "STABILIZE"
    handback: Literal["GUIDED"] = "GUIDED"
    limit: float = Field(0.3, gt=0, le=1.2, description="Largest roll/pitch command [rad] "
                                                         "(above ANGLE_MAX it is clipped)")
    course: tuple[tuple[float, float], ...] = Field(
        (), max_length=64, description="Aggressive flying: markers raced to in turn, "
                                       "(north, east) from where the pilot took over [m]")
    course_frame: Literal["world", "heading"] = Field(
        "world", description="Course offsets: (north, east), or (forward, right) of the "
                             "heading the pilot took over at")
    heights: tuple[float, ...] = Field(
        (), max_length=64, description="Height of each course marker [m] (empty: altitude)")
    speed: float = Field(4.0, gt=0, le=30, description="Course: top ground speed [m/s]")
    speed_gain: float = Field(4.0, gt=0, le=50,
                              description="Course: accel per m/s of speed error [1/s]")
    reach: float = Field(0.5, gt=0, le=10, description="Course: a marker counts as reached "
                                                       "this close [m]")
    stop_speed: float | None = Field(None, gt=0, le=30,
                                     description="Course: a marker counts as reached only "
                                                 "when this slow [m/s] (a turn-back point; "
                                                 "None: at any speed)")
    brake: float = Field(0.8, gt=0, le=1.0, description="Course: braking deceleration as a "
                                                         "fraction of g tan(limit) [-]")
    stick_rate: float | None = Field(None, gt=0, le=100,
                                     description="Course: fastest change of the roll/pitch "
                                                 "command, a thumb's speed [rad/s] "
                                                 "(None: no limit)")
    orbit_radius: float | None = Field(
        None, gt=0.05, le=20, description="Course: at each marker, circle it this close [m] "
                                          "(clockwise, then counter-clockwise at the next; "
                                          "None: fly on at once)")
    orbit_speed: float = Field(2.5, gt=0, le=30, description="Course: speed round a marker "
                                                             "[m/s]")
    orbit_seconds: float = Field(3.0, gt=0, le=600,
                                 description="Course: time circling each marker [s]")
    thrust_g: float | None = Field(None, gt=1.0, le=10,
                                   description="Course: the vehicle's full thrust over its "
                                               "weight as the pilot knows it by feel [-]; "
                                               "the lean is kept where that thrust still "
                                               "gives the climb wanted (None: limit only)")
    ramp: float = Field(2.0, ge=0, le=60, description="Envelope rise and fall time [s]")
    roll: tuple[Sine, ...] = ()
    pitch: tuple[Sine, ...] = ()
    altitude: float | None = Field(None, gt=0, le=100,
                                   description="Height the pilot holds [m] (None: where it is)")
    hold_accel: float = Field(0.6, ge=0, le=10,
                              description="Position hold: accel per metre off [1/s^2]")
    hold_damping: float = Field(1.2, ge=0, le=10,
                                description="Position hold: accel per m/s [1/s]")
    hold_limit: float = Field(0.06, ge=0, le=0.3, description="Largest hold correction [rad]")
    climb_speed: float | None = Field(
        None, gt=0, le=20, description="Course: race from height to height as fast as this "
                                       "climb rate [m/s] allows, braking as late as the "
                                       "thrust lets it (None: the height hold's P and D)")
    descent_speed: float = Field(2.0, gt=0, le=20,
                                 description="Course, with climb_speed: fastest descent [m/s]")
    climb_brake: float = Field(0.5, gt=0, le=1.0,
                               description="Course, with climb_speed: vertical braking as a "
                                           "fraction of what the thrust could do [-]")
    climb_gain: float = Field(6.0, gt=0, le=50,
                              description="Course, with climb_speed: vertical accel per m/s "
                                          "of climb-rate error [1/s]")
    climb_accel: float = Field(3.0, ge=0, le=20, description="Height hold P [1/s^2]")
    climb_damping: float = Field(2.5, ge=0, le=20, description="Height hold D [1/s]")
    throttle_swing: float = Field(0.8, gt=0, le=1.0,
                                  description="Height hold: largest throttle excursion from "
                                              "mid stick, as a fraction of half the stick [-]")

    @model_validator(mode="after")
    def _within_limit(self) -> PilotSpec:
        if self.heights and len(self.heights) != len(self.course):
            raise ValueError(f"heights: {len(self.heights)} values for {len(self.course)} "
                             f"course markers (give one per marker, or none)")
        if any(not (0 < h <= 100) for h in self.heights):
            raise ValueError("heights must be within 0..100 m")
        for axis in ("roll", "pitch"):
            amp = sum(s.amplitude for s in getattr(self, axis))
            if amp > self.limit + 1e-12:
                raise ValueError(f"{axis}: amplitudes add up to {amp:g} rad, above the "
                                 f"limit {self.limit:g} rad")
        return self


@dataclass(frozen=True)
class PilotObs:
    """What the pilot sees of the vehicle (the FC's own telemetry), NED/FRD, SI units."""

    mode: int | None
    """HEARTBEAT custom_mode (None: none yet)."""
    attitude: tuple[float, float, float] | None
    """ATTITUDE roll, pitch, yaw [rad]."""
    position: tuple[float, float, float] | None = None
    """LOCAL_POSITION_NED [m]."""
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """LOCAL_POSITION_NED velocity [m/s]."""


@dataclass(frozen=True)
class PilotOutput:
    """What to send now: MANUAL_CONTROL (x, y, z, r) and/or a SET_MODE custom mode."""

    manual: tuple[int, int, int, int] | None = None
    set_mode: int | None = None


@dataclass
class PilotSample:
    """One sent command and the attitude seen at the same moment [s, rad]."""

    t: float
    roll_cmd: float
    pitch_cmd: float
    roll: float
    pitch: float


def envelope(t: float, duration: float, ramp: float) -> float:
    """0 -> 1 -> 0 smoothly (raised cosine) over ``ramp`` seconds at both ends of [0, duration]."""
    if t <= 0 or t >= duration:
        return 0.0
    if ramp <= 0:
        return 1.0
    r = min(ramp, duration / 2)
    if t < r:
        return 0.5 * (1 - math.cos(math.pi * t / r))
    if t > duration - r:
        return 0.5 * (1 - math.cos(math.pi * (duration - t) / r))
    return 1.0


def waveform(sines: tuple[Sine, ...], t: float) -> float:
    """Sum of the sines at ``t`` [s] (no envelope) [rad]."""
    return sum(s.amplitude * math.sin(2 * math.pi * t / s.period + s.phase) for s in sines)


def _clip(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))


@dataclass
class Pilot:
    """The pilot's decisions; call :meth:`step` at ``spec.rate`` with the time and what it sees."""

    spec: PilotSpec
    angle_max: float
    """ANGLE_MAX of the FC [rad]: full stick."""
    phase: Literal["engage", "switch", "fly", "handback", "done", "failed"] = "engage"
    started: float | None = None
    fly_t0: float | None = None
    failure: str = ""
    samples: list[PilotSample] = field(default_factory=list)
    _switch_at: float = -math.inf
    _switch_since: float | None = None
    _home: tuple[float, float, float] | None = None
    _alt: float | None = None
    legs: int = 0
    """Course markers reached so far."""
    _last_cmd: tuple[float, float, float] | None = None
    _yaw_ref: float | None = None
    """Course: the heading [rad] the FC held when the pilot took over (the sticks' frame)."""
    _orbit_since: float | None = None
    """Course: fly time [s] the circling of the present marker began (None: not circling)."""
    """Course: (fly time [s], roll, pitch [rad]) last commanded, for the stick rate."""

    @property
    def finished(self) -> bool:
        """Done or failed."""
        return self.phase in ("done", "failed")

    def command(self, t: float, obs: PilotObs) -> tuple[float, float, float]:
        """(roll, pitch [rad], throttle 0..1) the pilot wants at fly time ``t`` [s]."""
        sp = self.spec
        env = envelope(t, sp.duration, sp.ramp)
        roll = env * waveform(sp.roll, t)
        pitch = env * waveform(sp.pitch, t)
        thr = 0.5
        if sp.course and obs.position is not None and self._home is not None \
                and self._alt is not None:
            r_c, p_c, thr = self._course(t, obs)
            return _clip(roll + r_c, sp.limit), _clip(pitch + p_c, sp.limit), thr
        if obs.position is not None and self._home is not None and self._alt is not None:
            n, e, d = obs.position
            vn, ve, vd = obs.velocity
            yaw = obs.attitude[2] if obs.attitude is not None else 0.0
            c, s = math.cos(yaw), math.sin(yaw)
            dn, de = n - self._home[0], e - self._home[1]
            fwd, right = c * dn + s * de, -s * dn + c * de
            vf, vr = c * vn + s * ve, -s * vn + c * ve
            a_f = -sp.hold_accel * fwd - sp.hold_damping * vf
            a_r = -sp.hold_accel * right - sp.hold_damping * vr
            # forward acceleration wants the nose down (pitch < 0), right wants roll right
            pitch += _clip(-a_f / G, sp.hold_limit)
            roll += _clip(a_r / G, sp.hold_limit)
            a_up = sp.climb_accel * (self._alt - (-d)) - sp.climb_damping * (-vd)
            thr = 0.5 * (1 + _clip(a_up / G, sp.throttle_swing))
        return _clip(roll, sp.limit), _clip(pitch, sp.limit), thr

    def _course(self, t: float, obs: PilotObs) -> tuple[float, float, float]:
        """Roll, pitch [rad] and throttle racing the course at fly time ``t`` [s]."""
        sp = self.spec
        assert obs.position is not None and self._home is not None and self._alt is not None
        n, e, d = obs.position
        vn, ve, vd = obs.velocity
        flying = self.phase == "fly" and 0 < t < sp.duration - sp.ramp
        k, (tn, te) = self._next_marker(t, n, e, vn, ve, flying)
        height = sp.heights[k] if sp.heights else self._alt
        a_up = self._vertical(height - (-d), -vd)
        lean = self._lean(a_up)
        a_max = G * math.tan(lean)
        if flying and sp.orbit_radius is not None and self._orbit_since is not None:
            an, ae = self._orbit(tn, te, n, e, vn, ve, sp.orbit_radius)
        else:
            an, ae = self._toward(t, tn - n, te - e, vn, ve, a_max)
        a = math.hypot(an, ae)
        if a > a_max:
            an, ae = an * a_max / a, ae * a_max / a
        roll, pitch = self._sticks(t, obs, an, ae, lean)
        thr = 0.5 * (1 + _clip(a_up / G, sp.throttle_swing))
        return roll, pitch, thr

    def _next_marker(self, t: float, n: float, e: float, vn: float, ve: float,
                     flying: bool) -> tuple[int, tuple[float, float]]:
        """The marker to head for (index, north/east [m]): the next one once this one is
        reached (and stopped on, or circled for ``orbit_seconds``)."""
        sp = self.spec
        k = self.legs % len(sp.course)
        tn, te = self._marker(k)
        orbit = sp.orbit_radius
        if flying and orbit is not None and self._orbit_since is None \
                and math.hypot(tn - n, te - e) < orbit + sp.reach:
            self._orbit_since = t
        done = self._orbit_since is not None and t - self._orbit_since >= sp.orbit_seconds \
            if orbit is not None else math.hypot(tn - n, te - e) < sp.reach and (
                sp.stop_speed is None or math.hypot(vn, ve) < sp.stop_speed)
        if flying and done:
            self.legs += 1
            self._orbit_since = None
            k = self.legs % len(sp.course)
            tn, te = self._marker(k)
        return k, (tn, te)

    def _lean(self, a_up: float) -> float:
        """The lean limit [rad] with climb acceleration ``a_up`` [m/s^2] wanted."""
        sp = self.spec
        lean = min(sp.limit, self.angle_max)
        if sp.thrust_g is not None and G + a_up > 0:
            # no more lean than full thrust can carry while giving the climb wanted (a
            # pilot levels out to stop a sink), but never so little that it cannot steer
            lean = min(lean, max(LEAN_FLOOR, math.acos(min(1.0, (G + a_up) / (sp.thrust_g * G)))))
        return lean

    def _toward(self, t: float, dn: float, de: float, vn: float, ve: float,
                a_max: float) -> tuple[float, float]:
        """Acceleration (north, east) [m/s^2] toward a marker ``dn``, ``de`` [m] away: the
        speed a braking distance allows; before and at the end a hover where it is."""
        sp = self.spec
        if 0 < t < sp.duration - sp.ramp:
            dist = math.hypot(dn, de)
            v_want = min(sp.speed, math.sqrt(2 * sp.brake * a_max * dist))
            if sp.stop_speed is not None:  # stopping on the marker: settle onto it
                v_want = min(v_want, STOP_GAIN * dist)
            wn, we = (v_want * dn / dist, v_want * de / dist) if dist > 1e-6 else (0.0, 0.0)
        else:  # before and at the end: brake to a hover where it is
            wn = we = 0.0
        return sp.speed_gain * (wn - vn), sp.speed_gain * (we - ve)

    def _sticks(self, t: float, obs: PilotObs, an: float, ae: float,
                lean: float) -> tuple[float, float]:
        """Roll and pitch [rad] for acceleration (north, east) [m/s^2], rate limited."""
        sp = self.spec
        # the sticks act in the frame of the heading the flight controller holds (the pilot
        # leaves the yaw stick alone, so that is the heading it took over at), not of the
        # nose, which swings about it in hard flying
        yaw = self._yaw_ref if self._yaw_ref is not None else \
            obs.attitude[2] if obs.attitude is not None else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        a_f, a_r = c * an + s * ae, -s * an + c * ae
        # forward acceleration wants the nose down (pitch < 0), right wants roll right
        pitch = _clip(-math.atan2(a_f, G), lean)
        roll = _clip(math.atan2(a_r * math.cos(pitch), G), lean)
        if sp.stick_rate is not None and self._last_cmd is not None:
            t0, r0, p0 = self._last_cmd
            step = sp.stick_rate * max(0.0, t - t0)
            roll, pitch = r0 + _clip(roll - r0, step), p0 + _clip(pitch - p0, step)
        self._last_cmd = (t, roll, pitch)
        return roll, pitch

    def _marker(self, k: int) -> tuple[float, float]:
        """Course marker k (north, east) [m]: its offsets are from where the pilot took
        over, north/east or (course_frame "heading") forward/right of the heading then."""
        sp = self.spec
        assert self._home is not None
        a, b = sp.course[k]
        if sp.course_frame == "heading":
            yaw = self._yaw_ref or 0.0
            a, b = a * math.cos(yaw) - b * math.sin(yaw), a * math.sin(yaw) + b * math.cos(yaw)
        return self._home[0] + a, self._home[1] + b

    def _orbit(self, cn: float, ce: float, n: float, e: float, vn: float, ve: float,
               radius: float) -> tuple[float, float]:
        """Course: the (north, east) acceleration [m/s^2] circling the marker at (cn, ce)
        [m] at ``radius`` [m] and orbit_speed: the pull toward the centre that the speed
        along the circle needs, plus corrections of speed and radius, aimed ahead by what
        the turn does while the flight controller follows (a pilot leads a tight turn)."""
        sp = self.spec
        rn, re_ = n - cn, e - ce
        rho = math.hypot(rn, re_)
        un, ue = (rn / rho, re_ / rho) if rho > 1e-6 else (1.0, 0.0)
        turn = 1.0 if self.legs % 2 == 0 else -1.0  # clockwise seen from above first
        tn, te = -turn * ue, turn * un  # along the circle
        v_t, v_r = vn * tn + ve * te, vn * un + ve * ue
        pull = v_t * v_t / max(rho, 0.5 * radius) + ORBIT_RADIAL_GAIN * (rho - radius) \
            + ORBIT_RADIAL_DAMPING * v_r
        push = min(sp.speed_gain, ORBIT_GAIN) * (sp.orbit_speed - v_t)
        an, ae = -un * pull + tn * push, -ue * pull + te * push
        lead = turn * ORBIT_LEAD * v_t / max(rho, 0.5 * radius)  # rad, the turn's rotation
        c, s = math.cos(lead), math.sin(lead)
        return c * an - s * ae, s * an + c * ae

    def _vertical(self, dh: float, v_up: float) -> float:
        """Course: the up acceleration [m/s^2] wanted with the marker's height dh [m] above
        and climbing at v_up [m/s]: the height hold's P and D, or (climb_speed set) a race
        to the height braking as late as it can: a climb is braked by cutting the throttle
        (g), a descent by the thrust left over the weight ((thrust_g - 1) g, or 1 g)."""
        sp = self.spec
        if sp.climb_speed is None:
            return sp.climb_accel * dh - sp.climb_damping * v_up
        spare = (sp.thrust_g - 1.0) * G if sp.thrust_g is not None else G
        if dh >= 0:
            v_want = min(sp.climb_speed, math.sqrt(2 * sp.climb_brake * G * dh),
                         CLIMB_NEAR_GAIN * dh)
        else:
            v_want = -min(sp.descent_speed, math.sqrt(2 * sp.climb_brake * spare * -dh),
                          CLIMB_NEAR_GAIN * -dh)
        return sp.climb_gain * (v_want - v_up)

    def _manual(self, roll: float, pitch: float, thr: float) -> tuple[int, int, int, int]:
        """MANUAL_CONTROL fields as ArduPilot reads them (y roll, x = -pitch, z throttle)."""
        am = max(self.angle_max, 1e-6)
        return (round(_clip(-pitch / am, 1.0) * 1000), round(_clip(roll / am, 1.0) * 1000),
                round(max(0.0, min(1.0, thr)) * 1000), 0)

    def step(self, now: float, obs: PilotObs) -> PilotOutput:
        """What to send at ``now`` [s]; records a sample while flying the waveform."""
        sp = self.spec
        if self.started is None:
            self.started = now
        want = MODES[sp.mode]
        if self.phase == "engage":
            if obs.position is not None and self._home is None:
                self._home = obs.position
                self._alt = sp.altitude if sp.altitude is not None else -obs.position[2]
            if now - self.started < ENGAGE_SECONDS or self._home is None:
                return PilotOutput(manual=self._manual(*self.command(0.0, obs)))
            self.phase = "switch"
            self._switch_since = now
        if self.phase == "switch":
            man = self._manual(*self.command(0.0, obs))
            if obs.mode == want:
                self.phase = "fly"
                self.fly_t0 = now
                if obs.attitude is not None:
                    self._yaw_ref = obs.attitude[2]
            else:
                return self._switching(now, want, man)
        if self.phase == "fly":
            assert self.fly_t0 is not None
            tf = now - self.fly_t0
            if tf >= sp.duration:
                self.phase = "handback"
                self._switch_since = now
                self._switch_at = -math.inf
            else:
                r, p, thr = self.command(tf, obs)
                att = obs.attitude
                self.samples.append(PilotSample(tf, r, p, att[0] if att else math.nan,
                                                att[1] if att else math.nan))
                return PilotOutput(manual=self._manual(r, p, thr))
        if self.phase == "handback":
            man = self._manual(*self.command(sp.duration, obs))
            if obs.mode == MODES[sp.handback]:
                self.phase = "done"
                return PilotOutput(manual=man)
            return self._switching(now, MODES[sp.handback], man)
        return PilotOutput()

    def _switching(self, now: float, mode: int, man: tuple[int, int, int, int]) -> PilotOutput:
        assert self._switch_since is not None
        if now - self._switch_since > SWITCH_TIMEOUT:
            self.phase = "failed"
            self.failure = f"the flight controller did not switch to mode {mode} within " \
                           f"{SWITCH_TIMEOUT:g} s"
            return PilotOutput()
        if now - self._switch_at >= SWITCH_RESEND:
            self._switch_at = now
            return PilotOutput(manual=man, set_mode=mode)
        return PilotOutput(manual=man)


def tracking_errors(samples: list[PilotSample]) -> dict[str, float | None]:
    """Max and RMS |command - attitude| for roll and pitch [rad], largest command [rad]; the
    response's lag behind the command [s] and the largest error with the lag taken out."""
    out: dict[str, float | None] = {}
    for axis in ("roll", "pitch"):
        errs = [abs(getattr(s, f"{axis}_cmd") - getattr(s, axis)) for s in samples
                if math.isfinite(getattr(s, axis))]
        out[f"pilot_{axis}_max_error_rad"] = max(errs) if errs else None
        out[f"pilot_{axis}_rms_error_rad"] = (math.sqrt(sum(e * e for e in errs) / len(errs))
                                              if errs else None)
    n = len(samples)
    k = _lag_samples(samples)
    if k is not None and n > 1:
        dt = (samples[-1].t - samples[0].t) / (n - 1)
        out["pilot_lag_s"] = k * dt
        for axis in ("roll", "pitch"):
            al = [abs(getattr(samples[i], f"{axis}_cmd") - getattr(samples[i + k], axis))
                  for i in range(n - k) if math.isfinite(getattr(samples[i + k], axis))]
            out[f"pilot_{axis}_max_error_lag_removed_rad"] = max(al) if al else None
    cmds = [max(abs(s.roll_cmd), abs(s.pitch_cmd)) for s in samples]
    out["pilot_max_command_rad"] = max(cmds) if cmds else None
    out["pilot_seconds"] = samples[-1].t - samples[0].t if len(samples) > 1 else 0.0
    return out


def _lag_samples(samples: list[PilotSample]) -> int | None:
    """The response's lag behind the command in samples (input shaping + loops + telemetry
    age): the shift (under 25) of least mean square error; None with too few samples. What
    error is left once it is taken out tells how much of the error is delay, not shape."""
    best: tuple[float, int] | None = None
    n = len(samples)
    for k in range(min(25, n // 2)):
        e2 = [(samples[i].roll_cmd - samples[i + k].roll) ** 2
              + (samples[i].pitch_cmd - samples[i + k].pitch) ** 2 for i in range(n - k)]
        e2 = [e for e in e2 if math.isfinite(e)]
        if e2 and (best is None or sum(e2) / len(e2) < best[0]):
            best = (sum(e2) / len(e2), k)
    return None if best is None else best[1]


def angle_max_of(cfg: Any) -> float:
    """The fake FC's ANGLE_MAX [rad] for a config (full stick; a real GCS reads the param)."""
    from rqd.drivers.fake.fc import PARAMS
    cdeg = cfg.fakes.fc_params.get("ANGLE_MAX", PARAMS["ANGLE_MAX"].default)
    return math.radians(float(cdeg) / 100)


def mav_messages(mav: Any, out: PilotOutput) -> list[Any]:
    """pymavlink messages for one output (``mav`` is the ardupilotmega dialect module)."""
    msgs: list[Any] = []
    if out.set_mode is not None:
        msgs.append(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                 out.set_mode))
    if out.manual is not None:
        x, y, z, r = out.manual
        msgs.append(mav.MAVLink_manual_control_message(1, x, y, z, r, 0))
    return msgs


class MavlinkPilot:
    """The pilot as a ground station over UDP (pymavlink), in a thread, in real time.

    Connects ``udpout`` to the fake FC's port with system id ``sysid`` (the FC's MAV_GCS_SYSID),
    sends a GCS heartbeat at 1 Hz and the pilot's output at ``spec.rate``; every socket call
    is non-blocking. :meth:`start` it, poll :attr:`finished`, :meth:`stop` it always.
    """

    def __init__(self, spec: PilotSpec, port: int, angle_max: float, sysid: int = 255,
                 clock: Callable[[], float] = time.monotonic, url: str | None = None) -> None:
        """``url``: a pymavlink connection string instead of ``udpout`` to ``port`` (SITL:
        ``tcp:127.0.0.1:PORT``, its second serial port, as a ground station's)."""
        self.pilot = Pilot(spec, angle_max)
        self.port = port
        self.url = url or f"udpout:127.0.0.1:{port}"
        self.sysid = sysid
        self.clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mode: int | None = None
        self._att: tuple[float, float, float] | None = None
        self._pos: tuple[float, float, float] | None = None
        self._vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.error = ""

    def start(self) -> None:
        """Open the link and fly in a background thread."""
        self._thread = threading.Thread(target=self._run, name="pilot", daemon=True)
        self._thread.start()

    @property
    def finished(self) -> bool:
        """The pilot is done, failed, or its thread died."""
        return self.pilot.finished or bool(self.error) or (
            self._thread is not None and not self._thread.is_alive())

    def stop(self) -> None:
        """Stop the thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)

    def _absorb(self, m: Any) -> None:
        t = m.get_type()
        if m.get_srcSystem() != 1:
            return
        if t == "HEARTBEAT" and m.get_srcComponent() == 1:
            self._mode = int(m.custom_mode)
        elif t == "ATTITUDE":
            self._att = (float(m.roll), float(m.pitch), float(m.yaw))
        elif t == "LOCAL_POSITION_NED":
            self._pos = (float(m.x), float(m.y), float(m.z))
            self._vel = (float(m.vx), float(m.vy), float(m.vz))

    def _run(self) -> None:
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mav
        conn: Any = None
        try:
            conn = mavutil.mavlink_connection(self.url,
                                              source_system=self.sysid,
                                              source_component=GCS_COMPONENT, dialect="ardupilotmega")
            period = 1.0 / self.pilot.spec.rate
            nxt = self.clock()
            next_hb = nxt
            while not self._stop.is_set() and not self.pilot.finished:
                now = self.clock()
                if now >= next_hb:
                    next_hb = now + 1.0
                    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                            mav.MAV_STATE_ACTIVE)
                while True:
                    m = conn.recv_match(blocking=False)
                    if m is None:
                        break
                    self._absorb(m)
                if self._att is not None:
                    out = self.pilot.step(now, PilotObs(self._mode, self._att, self._pos,
                                                        self._vel))
                    for msg in mav_messages(mav, out):
                        conn.mav.send(msg)
                nxt += period
                time.sleep(max(0.0, nxt - self.clock()))
        except Exception as e:  # the report says why; the thread must not die silently
            self.error = f"pilot: {type(e).__name__}: {e}"
        finally:
            if conn is not None:
                with contextlib.suppress(Exception):
                    conn.close()
