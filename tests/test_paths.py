"""Path models (the Zenoh PATH contract) and the reference they generate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from rqd.config import Config
from rqd.controllers.paths import (
    CirclePath,
    LinePath,
    SpeedProfile,
    WaypointPath,
    build_path,
    parse_path,
)


def test_models_match_the_contract() -> None:
    c = parse_path('{"kind": "circle", "radius": 0.25, "clockwise": true, "speed": 0.18}')
    assert isinstance(c, CirclePath) and c.center is None and c.clockwise
    line = parse_path({"kind": "line", "from": [0, 0], "to": [1, 2], "speed": 0.2})
    assert isinstance(line, LinePath) and line.from_ == (0.0, 0.0)
    w = parse_path({"kind": "waypoints", "points": [[0, 0], [1, 0], [1, 1]], "speed": 0.2})
    assert isinstance(w, WaypointPath) and len(w.points) == 3


@pytest.mark.parametrize(("data", "where"), [
    ({"kind": "circle", "radius": 0.0, "clockwise": True, "speed": 0.1}, "radius"),
    ({"kind": "circle", "radius": -1, "clockwise": True, "speed": 0.1}, "radius"),
    ({"kind": "circle", "radius": 0.3, "clockwise": True, "speed": float("inf")}, "speed"),
    ({"kind": "circle", "radius": 0.3, "speed": 0.1, "colour": "red"}, "colour"),
    ({"kind": "line", "from": [0, 0], "to": [0, float("nan")], "speed": 0.1}, "to"),
    ({"kind": "line", "from": [0, 0], "to": [0, 0], "speed": 0.1}, "apart"),
    ({"kind": "waypoints", "points": [[0, 0]], "speed": 0.1}, "points"),
    ({"kind": "waypoints", "points": [[0, 0], [0, 0], [1, 1]], "speed": 0.1}, "apart"),
    ({"kind": "spiral", "speed": 0.1}, "spiral"),
    ({"kind": "line", "from": [0, 0], "to": [1, 0], "speed": -0.2}, "speed"),
    ({"kind": "line", "from": [0, 0], "to": [1, 0], "speed": 0.9}, "rolling limit"),
])
def test_bad_paths_are_refused_naming_the_field(data: dict[str, object], where: str) -> None:
    with pytest.raises(ValidationError) as err:
        parse_path(data, speed_max=0.6)
    assert where in str(err.value)


def test_circle_without_center_passes_through_vehicle(sim_config: Config) -> None:
    for cw in (True, False):
        spec = parse_path({"kind": "circle", "radius": 0.5, "clockwise": cw, "speed": 0.2})
        path = build_path(spec, sim_config.controllers, (1.0, 2.0, 0.7), 5.0)
        x, u, _ = path.sample(np.linspace(5.0, 40.0, 2000))
        assert x[0, :2] == pytest.approx([1.0, 2.0])
        assert x[0, 3] == pytest.approx(0.7)
        centre = np.array([1.0, 2.0]) + 0.5 * np.array(
            [-math.sin(0.7), math.cos(0.7)]) * (-1 if cw else 1)
        r = np.hypot(x[:, 0] - centre[0], x[:, 1] - centre[1])
        np.testing.assert_allclose(r, 0.5, atol=1e-9)
        # direction: the yaw rate feed-forward has the circle's sign and size at cruise
        assert u[-1, 1] == pytest.approx((-1 if cw else 1) * 0.2 / 0.5)
        assert x[-1, 2] == pytest.approx(0.2)


def test_circle_with_center_starts_at_nearest_point(sim_config: Config) -> None:
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": False, "speed": 0.18,
                       "center": [0.0, 0.0]})
    path = build_path(spec, sim_config.controllers, (0.5, 0.0, 0.0), 0.0)
    x, _, _ = path.sample(np.array([0.0]))
    assert x[0, :2] == pytest.approx([0.25, 0.0])
    assert x[0, 3] == pytest.approx(math.pi / 2)


def test_too_tight_circle_is_refused(sim_config: Config) -> None:
    spec = parse_path({"kind": "circle", "radius": 0.05, "clockwise": False, "speed": 0.5})
    with pytest.raises(ValueError, match="yaw rate"):
        build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0)


def test_reference_is_kinematically_consistent(sim_config: Config) -> None:
    """d/dt of the reference position is v [cos yaw, sin yaw]; d yaw/dt = w_ref, dv/dt = a_ref."""
    spec = parse_path({"kind": "waypoints", "points": [[0, 0], [1, 0], [1, 1], [0, 1.5]],
                       "speed": 0.25})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0)
    dt = 1e-3
    t = np.arange(0.0, path.profile.duration + 1.0, dt)
    x, u, _ = path.sample(t)
    vel = np.diff(x[:, :2], axis=0) / dt
    mid = 0.5 * (x[1:] + x[:-1])
    expect = mid[:, 2:3] * np.column_stack([np.cos(mid[:, 3]), np.sin(mid[:, 3])])
    np.testing.assert_allclose(vel, expect, atol=2e-3)
    same = u[1:, 1] == u[:-1, 1]  # away from the curvature steps between segments
    assert np.mean(same) > 0.99
    np.testing.assert_allclose((np.diff(x[:, 3]) / dt)[same], u[1:, 1][same], atol=1e-3)
    # speed profile limits and the stop at the last point
    pc = sim_config.controllers.paths
    assert np.all(u[:, 0] <= pc.accel + 1e-12) and np.all(u[:, 0] >= -pc.decel - 1e-12)
    assert np.max(np.abs(u[:, 1])) <= pc.yaw_rate_fraction * sim_config.controllers.mpc.\
        yaw_rate_max + 1e-9
    assert x[-1, :2] == pytest.approx([0.0, 1.5], abs=1e-6)
    assert x[-1, 2] == 0.0 and path.finished(t[-1])


def test_horizon_shape(sim_config: Config) -> None:
    spec = parse_path({"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.3})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 1.0)
    h = path.horizon(2.0, 20, 0.05)
    assert h.x.shape == (21, 4) and h.u.shape == (20, 2) and h.t[0] == 2.0
    assert h.t[-1] == pytest.approx(3.0)
    assert not h.finished


@settings(max_examples=60, deadline=None)
@given(v0=st.floats(0.0, 0.6), cruise=st.floats(0.01, 0.6), accel=st.floats(0.05, 2.0),
       decel=st.floats(0.05, 2.0), length=st.floats(0.01, 5.0))
def test_speed_profile_properties(v0: float, cruise: float, accel: float, decel: float,
                                  length: float) -> None:
    prof = SpeedProfile(v0=v0, cruise=cruise, accel=accel, decel=decel, length=length)
    t = np.linspace(0.0, prof.duration + 1.0, 4001)
    s, v, a = prof.sample(t)
    assert np.all(np.diff(s) >= -1e-12)  # never runs backwards
    assert s[-1] == pytest.approx(length, abs=1e-6)  # ends at the end
    assert v[-1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(v >= -1e-12) and np.all(v <= max(v0, cruise) + 1e-9)
    assert np.all(a <= accel + 1e-12)


points = st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=6)


@settings(max_examples=60, deadline=None)
@given(pts=points, speed=st.floats(0.01, 0.6))
def test_waypoint_paths_are_valid_or_refused(sim_config: Config, pts: list[tuple[float, float]],
                                             speed: float) -> None:
    """Any input either validates with a readable error or gives a finite, continuous path."""
    try:
        spec = parse_path({"kind": "waypoints", "points": pts, "speed": speed}, speed_max=0.6)
        path = build_path(spec, sim_config.controllers, (pts[0][0], pts[0][1], 0.0), 0.0)
    except ValidationError as e:
        assert "apart" in str(e)
        return
    except ValueError as e:
        assert "turn of" in str(e)
        return
    t = np.linspace(0.0, min(path.profile.duration, 200.0) + 0.5, 3000)
    x, u, _ = path.sample(t)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(u))
    step = np.hypot(*np.diff(x[:, :2], axis=0).T)
    assert np.all(step <= 0.6 * (t[1] - t[0]) + 1e-9)  # continuous, within the speed
    if path.profile.duration < 199.0:
        assert x[-1, :2] == pytest.approx(pts[-1], abs=1e-6)
