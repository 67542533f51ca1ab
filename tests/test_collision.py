"""The rolling collision check (rqd.pipeline.collision): a deceleration the MPC's torque cannot give."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from rqd.config.runtime import Failsafe
from rqd.pipeline.collision import CollisionDetector

CFG = Failsafe()
DT = 0.02  # the rolling tick


def _run(speeds: list[float], rolling: bool = True) -> list[float]:
    d = CollisionDetector(CFG)
    return [i * DT for i, v in enumerate(speeds) if d.step(i * DT, v, rolling) is not None]


@given(v0=st.floats(0.05, 1.0), decel=st.floats(0.0, 2.0), sign=st.sampled_from([1.0, -1.0]),
       noise=st.lists(st.floats(-0.005, 0.005), min_size=60, max_size=60))
def test_what_the_mpc_can_command_is_not_a_collision(v0: float, decel: float, sign: float,
                                                    noise: list[float]) -> None:
    """Slowing to a stop at up to twice the MPC's accel_max, forwards or backwards, with the
    odometry's noise: never a collision."""
    assert 2.0 <= 2 * 1.0 < CFG.collision_decel
    speeds = [sign * max(0.0, v0 - decel * i * DT) + n for i, n in enumerate(noise)]
    assert _run(speeds) == []


def test_the_servos_own_hard_stop_is_not_judged() -> None:
    """Holding the wheel, the servo brakes at 5 m/s^2: not driving, not judged."""
    speeds = [max(0.0, 0.6 - 5.0 * i * DT) for i in range(20)]
    assert _run(speeds, rolling=False) == []
    assert _run(speeds) != []  # the same on the MPC's torque would be one


@given(v0=st.floats(0.1, 1.0), left=st.floats(0.0, 0.3), sign=st.sampled_from([1.0, -1.0]),
       at=st.integers(3, 40))
def test_losing_most_of_the_speed_in_one_tick_is(v0: float, left: float, sign: float,
                                                 at: int) -> None:
    speeds = [sign * v0] * at + [sign * v0 * left] * 10
    hits = _run(speeds)
    assert hits == [(at + 1) * DT]  # confirmed a tick later
    d = CollisionDetector(CFG)
    for i, v in enumerate(speeds[:at + 2]):
        imp = d.step(i * DT, v, True)
    assert imp is not None and imp.speed == v0 and imp.t == at * DT
    assert imp.decel == v0 * (1 - left) / DT or math.isclose(imp.decel, v0 * (1 - left) / DT)
    assert "the wheel stopped" in imp.describe()


def test_not_rolling_slow_or_after_a_stall_gap_is_not_judged() -> None:
    assert _run([0.3] * 5 + [0.0] * 5, rolling=False) == []
    assert _run([0.04] * 5 + [0.0] * 5) == []  # below collision_speed
    d = CollisionDetector(CFG)
    assert d.step(0.0, 0.3, True) is None
    assert d.step(0.5, 0.0, True) is None  # a 0.5 s host stall between the ticks
    assert d.step(1.0, math.nan, True) is None and d.step(1.02, None, True) is None


@given(v0=st.floats(0.1, 1.0), dip=st.floats(0.0, 0.5), at=st.integers(3, 40))
def test_one_odd_reading_that_comes_back_is_not_a_collision(v0: float, dip: float,
                                                           at: int) -> None:
    """A lost or late wheel frame: one tick reads low, the next is back."""
    speeds = [v0] * at + [v0 * dip] + [v0] * 10
    d = CollisionDetector(CFG)
    assert [i for i, v in enumerate(speeds) if d.step(i * DT, v, True)] == []
    assert d.unconfirmed == (1 if v0 * (1 - dip) / DT > CFG.collision_decel else 0)
