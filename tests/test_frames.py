"""Frames and rotations (controllers/frames.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rqd.controllers import frames as fr

ang = st.floats(-3.1, 3.1, allow_nan=False)


@given(ang, st.floats(-1.5, 1.5), ang)
def test_euler_round_trip(r: float, p: float, y: float) -> None:
    q = fr.quat_from_euler(r, p, y)
    assert np.allclose(fr.euler_from_quat(q), (r, p, y), atol=1e-9)


@given(ang, st.floats(-1.5, 1.5), ang, st.tuples(*[st.floats(-5, 5)] * 3))
def test_rotate_matches_matrix(r: float, p: float, y: float, v: tuple[float, ...]) -> None:
    q = fr.quat_from_euler(r, p, y)
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    m = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                  [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                  [-sp, cp * sr, cp * cr]])
    assert np.allclose(fr.rotate(q, v), m @ np.array(v), atol=1e-9)  # type: ignore[arg-type]


@given(ang, st.floats(-1.5, 1.5), ang)
def test_ned_frd_conversion_is_consistent(r: float, p: float, y: float) -> None:
    q = fr.quat_from_euler(r, p, y)
    q2 = fr.quat_enu_flu_to_ned_frd(q)
    v_body = (0.3, -0.2, 0.9)
    # the same physical vector, in both conventions
    a = fr.enu_to_ned(fr.rotate(q, v_body))
    b = fr.rotate(q2, fr.flu_to_frd(v_body))
    assert np.allclose(a, b, atol=1e-9)
    e = fr.euler_frd_ned_to_flu_enu(*fr.euler_from_quat(q2))
    assert np.allclose(fr.quat_from_euler(*e), fr.qnormalize(q), atol=1e-7) or np.allclose(
        fr.quat_from_euler(*e), tuple(-x for x in fr.qnormalize(q)), atol=1e-7)


def test_headings() -> None:
    assert fr.yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)  # north
    assert fr.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # east
    assert fr.wrap_pi(3 * math.pi) == pytest.approx(math.pi)
    assert fr.qmul(fr.quat_about_z(0.3), fr.qconj(fr.quat_about_z(0.3))) == pytest.approx(
        (1, 0, 0, 0))
    assert fr.rotate(fr.quat_about_x(math.pi / 2), (0, 1, 0)) == pytest.approx((0, 0, 1))


@given(ang, st.floats(-1.5, 1.5), ang, st.tuples(*[st.floats(-5, 5)] * 3))
def test_rotation_matrix_agrees_with_rotate(r: float, p: float, y: float,
                                            v: tuple[float, ...]) -> None:
    q = fr.quat_from_euler(r, p, y)
    m = np.array(fr.rotation_matrix(q))
    assert np.allclose(m @ np.array(v), fr.rotate(q, v), atol=1e-9)  # type: ignore[arg-type]
