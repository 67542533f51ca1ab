"""The scripted RC pilot's aggressive course flying (experiment 6's G3), pure: markers in the
nose's frame, turn-backs only once stopped, the lean full thrust can carry, racing heights,
circling a marker, and sticks in the frame of the heading the flight controller holds."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rqd.sim.pilot import STABILIZE, G, Pilot, PilotObs, PilotSpec

AMAX = math.radians(65)


Vec3 = tuple[float, float, float]


def _flying(spec: dict[str, Any], yaw: float = 0.0, pos: Vec3 = (0.0, 0.0, -1.5)) -> Pilot:
    """A pilot past engage and the mode switch, flying from ``pos`` with heading ``yaw``."""
    p = Pilot(PilotSpec.model_validate({"duration": 60.0, "ramp": 1.0, **spec}), AMAX)
    obs = PilotObs(4, (0.0, 0.0, yaw), pos)
    p.step(0.0, obs)
    p.step(0.6, obs)  # engage over: asks for STABILIZE
    p.step(0.7, PilotObs(STABILIZE, (0.0, 0.0, yaw), pos))
    assert p.phase == "fly"
    return p


def _obs(yaw: float, pos: Vec3, vel: Vec3 = (0.0, 0.0, 0.0),
         att: tuple[float, float] = (0.0, 0.0)) -> PilotObs:
    return PilotObs(STABILIZE, (att[0], att[1], yaw), pos, vel)


def test_course_in_the_heading_frame_and_sticks_in_the_held_heading() -> None:
    """course_frame "heading": (forward, right) of the nose at take-over; a dash forward is
    all pitch, even when the nose has since swung (the FC still holds the old heading)."""
    yaw = 0.7
    p = _flying({"course": [(0.0, 0.0), (2.0, 0.0)], "course_frame": "heading", "limit": 1.0}, yaw)
    n, e = p._marker(1)
    assert n == pytest.approx(2 * math.cos(yaw)) and e == pytest.approx(2 * math.sin(yaw))
    # at marker 0, slow: it counts as reached, and the pilot dashes forward
    r, pitch, _ = p.command(2.0, _obs(yaw + 0.4, (0.0, 0.0, -1.5)))
    assert p.legs == 1
    assert pitch < -0.5 and abs(r) < 1e-9


def test_turn_back_only_when_stopped() -> None:
    spec = {"course": [(0.0, 0.0), (2.0, 0.0)], "stop_speed": 0.6, "reach": 0.2}
    p = _flying(spec)
    p.command(2.0, _obs(0.0, (0.0, 0.0, -1.5)))  # at marker 0, still: reached
    assert p.legs == 1
    p.command(2.1, _obs(0.0, (2.05, 0.0, -1.5), (3.0, 0.0, 0.0)))  # on marker 1, fast
    assert p.legs == 1
    p.command(2.2, _obs(0.0, (2.05, 0.0, -1.5), (0.3, 0.0, 0.0)))  # on it, nearly stopped
    assert p.legs == 2


@given(st.floats(-2.0, 2.0), st.floats(-3.0, 3.0), st.floats(1.5, 3.0))
def test_lean_never_past_what_full_thrust_carries(dh: float, vz: float, thrust_g: float) -> None:
    """With thrust_g the commanded lean leaves the thrust the climb wanted needs (or keeps
    LEAN_FLOOR to steer with); the sprint would like far more lean."""
    spec = {"course": [(0.0, 0.0), (30.0, 0.0)], "heights": [1.5, 1.5], "limit": 1.12,
            "thrust_g": thrust_g, "climb_speed": 2.5, "descent_speed": 2.5, "speed_gain": 12.0,
            "stick_rate": None, "speed": 8.0}
    p = _flying(spec)
    p.command(2.0, _obs(0.0, (0.0, 0.0, -1.5)))  # leg 1: 30 m north
    obs = _obs(0.0, (0.0, 0.0, -(1.5 - dh)), (0.0, 0.0, -vz))
    r, pitch, _ = p.command(2.1, obs)
    tilt = math.acos(math.cos(r) * math.cos(pitch))
    a_up = p._vertical(dh, vz)
    cap = 1.12 if G + a_up <= 0 else max(0.35, math.acos(min(1.0, (G + a_up) / (thrust_g * G))))
    assert tilt <= min(cap, 1.12) + 1e-9
    assert tilt >= min(cap, 1.12) - 0.05  # it leans all it may


def test_racing_heights_brakes_in_time() -> None:
    """climb_speed: far below, climb at climb_speed; near, the wanted climb rate falls to
    zero at the height; a fast descent near the height asks for a hard up-push."""
    p = _flying({"course": [(0.0, 0.0)], "heights": [2.0], "climb_speed": 2.5,
                 "descent_speed": 2.0, "climb_gain": 8.0, "thrust_g": 2.2})
    assert p._vertical(5.0, 2.5) == pytest.approx(0.0)  # at climb_speed, far below
    assert p._vertical(5.0, 0.0) == pytest.approx(8.0 * 2.5)
    assert p._vertical(0.0, 0.0) == pytest.approx(0.0)
    assert p._vertical(0.2, -1.5) > 8.0 * 1.5  # dropping onto the height: push up hard
    assert p._vertical(-5.0, -2.0) == pytest.approx(0.0)  # at descent_speed, far above


def test_circling_a_marker_pulls_toward_it_and_leads_the_turn() -> None:
    spec = {"course": [(0.0, 0.0), (3.0, 0.0)], "orbit_radius": 0.5, "orbit_speed": 2.5,
            "orbit_seconds": 3.0}
    p = _flying(spec)
    # on the circle, north of the marker, moving east (clockwise seen from above) at speed
    an, ae = p._orbit(0.0, 0.0, 0.5, 0.0, 0.0, 2.5, 0.5)
    assert math.hypot(an, ae) == pytest.approx(2.5 ** 2 / 0.5)  # the centripetal pull
    # toward the marker (south), aimed where the turn goes next (south-west)
    assert an < 0 and ae < 0
    p.command(2.0, _obs(0.0, (0.3, 0.0, -1.5)))
    assert p._orbit_since == 2.0 and p.legs == 0
    p.command(5.1, _obs(0.0, (0.3, 0.0, -1.5)))
    assert p.legs == 1 and p._orbit_since is None
