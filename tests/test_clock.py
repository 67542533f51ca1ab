"""Clocks and loop timing statistics (no wall-clock assertions: figures go to rqd bench)."""

from __future__ import annotations

import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rqd.runtime.clock import LoopTiming, MonotonicClock, VirtualClock


@pytest.mark.parametrize("use_timerfd", [True, False])
async def test_sleep_until_never_wakes_early(use_timerfd: bool) -> None:
    c = MonotonicClock(use_timerfd=use_timerfd)
    try:
        if use_timerfd:
            assert c.mechanism == "timerfd"
        for _ in range(20):
            d = c.now() + 0.002
            await c.sleep_until(d)
            assert time.monotonic() >= d
        await c.sleep_until(c.now() - 1.0)  # past deadlines return at once
    finally:
        c.close()


async def test_virtual_clock_jumps() -> None:
    v = VirtualClock(10.0)
    await v.sleep_until(12.5)
    assert v.now() == 12.5
    await v.sleep_until(11.0)
    assert v.now() == 12.5
    v.advance(0.5)
    assert v.now() == 13.0


def test_loop_timing_counts_misses_and_stalls() -> None:
    lt = LoopTiming(period=0.02, stall_threshold=0.05)
    for i in range(100):
        lt.record(i * 0.02, i * 0.02 + 0.0001)
    lt.record(2.0, 2.03)   # missed (late > period) but no stall
    lt.record(2.02, 2.2)   # a stall
    r = lt.report()
    assert r.ticks == 102 and r.missed == 2 and r.stalls == 1
    assert r.late_median_s == pytest.approx(0.0001)
    assert r.late_max_s == pytest.approx(0.18)


@given(st.lists(st.floats(0, 0.01, allow_nan=False), min_size=1, max_size=300))
def test_percentiles_ordered(lates: list[float]) -> None:
    lt = LoopTiming(period=0.02, stall_threshold=0.05)
    for i, x in enumerate(lates):
        lt.record(float(i), i + x)
    r = lt.report()
    assert 0 <= r.late_median_s <= r.late_p99_s <= r.late_max_s + 1e-12
    assert r.stalls == 0 and r.missed == 0
