"""External pose over the real protocols: the fakes publish mocap on rqd/<vid>/mocap over
Zenoh, the daemon fuses it and forwards it through MAVSDK's mocap plugin
(VISION_POSITION_ESTIMATE) to the fake flight controller, whose EKF flies on it."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from support.fault_harness import LiveRig

from rqd.config import Config

pytestmark = pytest.mark.realtime


@pytest.fixture
def rig(sim_config: Config, tmp_path: Any) -> Iterator[LiveRig]:
    assert sim_config.estimator.pose_source == "mocap"
    r = LiveRig(sim_config, tmp_path)
    try:
        yield r
    finally:
        r.close()


def _until(rig: LiveRig, pred: Any, timeout: float) -> dict[str, Any]:
    """Wait for a state; on failure say what went wrong (the warnings and errors published)."""
    s = rig.states.wait(pred, timeout)
    assert s is not None, ([e["message"] for e in rig.events if e["level"] != "info"][-6:],
                           rig.states.latest and rig.states.latest["mode"])
    return s


def _count(rig: LiveRig) -> tuple[float, int, int, int]:
    fc = rig.hw.fc
    with rig.hw.runner.lock:
        return (time.monotonic(), fc.extnav.received, rig.hw.mocap_published,
                rig.daemon.stats.mocap_forwarded)


def test_mocap_reaches_the_fake_fc_at_the_forward_rate(rig: LiveRig) -> None:
    rig.ready()
    rate = rig.cfg.estimator.forward_rate
    t0, fc0, pub0, fwd0 = _count(rig)
    time.sleep(3.0)
    t1, fc1, pub1, fwd1 = _count(rig)
    dt = t1 - t0
    published = (pub1 - pub0) / dt
    received = (fc1 - fc0) / dt
    assert published == pytest.approx(rig.cfg.fakes.sensors.mocap_rate, rel=0.2), published
    # the daemon forwards at forward_rate at most, never faster, and on a loaded shared
    # host not much slower
    assert received <= rate * 1.1, received
    assert received >= rate * 0.6, (received, fwd1 - fwd0)
    with rig.hw.runner.lock:
        assert rig.hw.fc.position_ok(rig.hw.plant.t)
        assert rig.hw.fc.extnav.refused == 0, rig.hw.fc.extnav.last_refusal
    s = rig.states.latest
    assert s is not None and s["api"]["mocap_refused"] == 0
    assert rig.daemon.api is not None and rig.daemon.api.stats.mocap > 0


def test_rolling_runs_on_the_estimator_over_live_mocap(rig: LiveRig) -> None:
    rig.ready()
    assert rig.cmd("arm")["ok"]
    _until(rig, lambda s: s["mode"] == "landed", 10)
    assert rig.cmd("transition", {"to": "rolling"})["ok"]
    s = _until(rig, lambda s: s["mode"] == "rolling", 20)
    s = _until(rig, lambda s: s.get("pose_source") == "estimator", 5)
    est = s["health"]["estimator"]
    assert est["ok"], (est, rig.daemon.tick.fusion.ekf.stats)
    assert est["position_std"] < 0.01
    with rig.hw.runner.lock:
        p = rig.hw.plant.position()
    assert abs(s["position"][0] - p[0]) < 0.02 and abs(s["position"][1] - p[1]) < 0.02


def test_guided_flight_flies_on_the_forwarded_pose_and_lands_without_it(rig: LiveRig) -> None:
    """GUIDED needs the FC's EKF position, which only the forwarded mocap gives: with it the
    vehicle takes off and holds; when the mocap stops the FC's EKF failsafe lands it and rqd
    follows."""
    rig.ready()
    assert rig.cmd("arm")["ok"]
    _until(rig, lambda s: s["mode"] == "landed", 10)
    assert rig.cmd("takeoff", {"altitude": 0.8})["ok"]
    s = _until(rig, lambda s: s["mode"] == "flying", 20)
    time.sleep(2.0)
    s = rig.states.latest
    assert s is not None and s["mode"] == "flying", s and s["failsafes"]
    with rig.hw.runner.lock:
        p = rig.hw.plant.position()
        assert rig.hw.fc.mode.name == "GUIDED"
    assert abs(p[2] - 0.8) < 0.15, p
    assert rig.hw.mocap is not None
    with rig.hw.runner.lock:
        t = rig.hw.plant.t
        rig.hw.mocap.faults.drop_from, rig.hw.mocap.faults.drop_until = t, t + 60.0
    _until(rig, lambda s: s["fc_mode"] == "LAND", 10)
    assert any("EKF Failsafe" in e for e in rig.hw.fc.events), rig.hw.fc.events[-5:]
    _until(rig, lambda s: s["mode"] in ("landing", "landed", "failsafe"), 10)
