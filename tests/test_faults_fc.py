"""Issue 9, items 2 and 3: the flight-controller link, the FC's own failsafes, pose dropout and
a velocity stream that stops, in virtual time (tests/support/fault_harness.py). Corrupted bytes on
the real UDP link are in tests/test_faults_daemon.py."""

from __future__ import annotations

import pytest
from support.fault_harness import FaultSim, with_config, without_extnav

from rqd.config import Config

pytestmark = pytest.mark.sim


def _types_sent(sim: FaultSim) -> list[str]:
    """Record the type of every message rqd offers the FC (even when the wire is cut)."""
    seen: list[str] = []
    inner = sim.fcw.handle

    def spy(msg, now, src=None):  # type: ignore[no-untyped-def]
        seen.append(msg.get_type())
        return inner(msg, now, src=src)

    sim.fcw.handle = spy  # type: ignore[method-assign]
    return seen


def test_heartbeat_loss_on_the_ground_warns_and_refuses(sim_config: Config) -> None:
    sim = FaultSim(sim_config)
    sim.ready()
    assert sim.command("arm")["ok"]
    sim.wait(lambda s: s["mode"] == "landed", 10)
    t0 = sim.t
    sim.fc_faults.silent = True
    s = sim.wait(lambda s: "fc_link_lost" in s["failsafes"], 3)
    assert s["mode"] == "landed" and s["health"]["fc"]["state"] == "lost"
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == "fc_link_lost"]
    assert ev[0]["what"] == "triggered" and ev[0]["level"] == "warning"
    r = sim.command("takeoff", {"altitude": 0.5})
    assert r["ok"] is False and "flight-controller link" in r["error"]["message"].lower()
    sim.fc_faults.silent = False
    sim.wait(lambda s: "fc_link_lost" not in s["failsafes"], 3)
    assert sim.failsafe_events("fc_link_lost", t0) == ["triggered", "cleared"]
    assert sim.state is not None and sim.state["mode"] == "landed"


def test_heartbeat_loss_in_flight_stops_setpoints_and_the_fc_lands(sim_config: Config) -> None:
    """In the air the FC's own GCS failsafe acts (FS_GCS_ENABLE=4: land) and rqd stops
    sending setpoints; when the link returns rqd reports where the FC left the vehicle."""
    cfg = with_config(sim_config, fakes__fc_params={"FS_GCS_ENABLE": 4, "FS_GCS_TIMEOUT": 2.0})
    sim = FaultSim(cfg)
    sim.to_flying()
    sim.run(1.0)
    sent = _types_sent(sim)
    t0 = sim.t
    sim.fc_faults.silent = True
    s = sim.wait(lambda s: "fc_link_lost" in s["failsafes"], 3)
    # fc_link_lost only warns in the air (the FC's failsafe flies the vehicle), but the pose
    # comes over the same link: pose_stale (0.3 s, before the 1.5 s link timeout) lands
    assert "pose_stale" in s["failsafes"] and s["mode"] == "landing"
    n = len(sent)
    sim.run(6.0)
    after = sent[n:]
    assert "SET_POSITION_TARGET_LOCAL_NED" not in after, "setpoints sent to a lost FC"
    assert sim.fake_fc.failsafe_gcs and not sim.fake_fc.armed  # landed and disarmed itself
    assert sim.plant.position()[2] < 0.05
    sim.fc_faults.silent = False
    s = sim.wait(lambda s: "fc_link_lost" not in s["failsafes"] and s["mode"] == "disarmed", 5)
    assert s["armed"] is False
    assert sim.failsafe_events("fc_link_lost", t0)[:1] == ["triggered"]
    assert any(e["kind"] == "mode" and e.get("mode") == "disarmed" for e in sim.events_since(t0))


def test_heartbeat_loss_while_rolling_holds_and_the_way_out_works(sim_config: Config) -> None:
    sim = FaultSim(sim_config)
    sim.to_rolling()
    sim.roll_circle()
    sim.run(1.0)
    t0 = sim.t
    sim.fc_faults.silent = True
    s = sim.wait(lambda s: "fc_link_lost" in s["failsafes"], 3)
    assert s["mode"] == "failsafe" and s["wheel"]["command"] == "hold"
    s = sim.settle(1.0)
    assert s is not None and s["mode"] == "failsafe"
    assert abs(s["theta"] - 1.5708) < 0.3  # still upright: the wheel holds it
    sim.fc_faults.silent = False
    sim.wait(lambda s: "fc_link_lost" not in s["failsafes"], 5)
    assert sim.command("stop")["ok"]
    sim.wait(lambda s: s["mode"] == "rolling", 5)
    assert sim.failsafe_events("fc_link_lost", t0) == ["triggered", "cleared"]
    # and it rolls again
    sim.roll_circle()


def test_link_drop_and_reconnect_repeatedly(sim_config: Config) -> None:
    """Five short drops while landed: every one triggers and clears, nothing sticks."""
    sim = FaultSim(sim_config)
    sim.ready()
    assert sim.command("arm")["ok"]
    sim.wait(lambda s: s["mode"] == "landed", 10)
    t0 = sim.t
    for _ in range(5):
        sim.fc_faults.silent = True
        sim.wait(lambda s: "fc_link_lost" in s["failsafes"], 3)
        sim.fc_faults.silent = False
        sim.wait(lambda s: "fc_link_lost" not in s["failsafes"], 3)
    assert sim.failsafe_events("fc_link_lost", t0) == ["triggered", "cleared"] * 5
    assert sim.state is not None and sim.state["mode"] == "landed" and sim.state["armed"]


def test_fc_gcs_failsafe_fires_when_only_rqd_heartbeats_stop(sim_config: Config) -> None:
    """rqd's heartbeats are the FC's GCS heartbeats (MAV_GCS_SYSID): when only they are lost,
    the FC lands on its own while its telemetry still flows. rqd follows the FC down (the
    touchdown and disarm are reported)."""
    cfg = with_config(sim_config, fakes__fc_params={"FS_GCS_ENABLE": 4, "FS_GCS_TIMEOUT": 2.0})
    sim = FaultSim(cfg)
    sim.to_flying()
    t0 = sim.t
    sim.fc_faults.rqd_heartbeats = False
    s = sim.wait(lambda s: s["fc_mode"] == "LAND", 5)
    assert "fc_link_lost" not in s["failsafes"]  # telemetry still flows
    s = sim.wait(lambda s: s["mode"] == "disarmed", 10)
    assert sim.plant.position()[2] < 0.05
    kinds = [(e["kind"], e.get("trigger")) for e in sim.events_since(t0)]
    assert ("mode", "fc_disarmed") in kinds


def test_fc_gcs_failsafe_is_reported_by_rqd(sim_config: Config) -> None:
    cfg = with_config(sim_config, fakes__fc_params={"FS_GCS_ENABLE": 4, "FS_GCS_TIMEOUT": 2.0})
    sim = FaultSim(cfg)
    sim.to_flying()
    t0 = sim.t
    sim.fc_faults.rqd_heartbeats = False
    sim.wait(lambda s: s["fc_mode"] == "LAND", 5)
    s = sim.settle(0.5)
    assert s is not None and s["mode"] == "landing"
    assert any("fc" in e["kind"] and "failsafe" in e["message"].lower()
               for e in sim.events_since(t0))


def test_fc_battery_failsafe_and_rqd_battery_critical_land_in_flight(sim_config: Config) -> None:
    """The FC's critical battery failsafe (BATT_FS_CRT_ACT=1: land, BATT_CRT_MAH) acts first
    (rqd's battery_critical waits failsafe.battery_delay): the FC lands and disarms, rqd
    follows and latches battery_critical. rqd's own battery_critical in flight, without the
    FC's failsafe, is in tests/test_faults_battery.py."""
    cfg = with_config(sim_config, fakes__fc_params={"BATT_FS_CRT_ACT": 1,
                                                    "BATT_CRT_MAH": 1800.0})
    sim = FaultSim(cfg)
    sim.to_flying()
    t0 = sim.t
    sim.plant.drain_battery(0.93 * cfg.vehicle.battery.capacity_mah)
    s = sim.wait(lambda s: s["fc_mode"] == "LAND", 5)
    assert s["armed"]
    assert any("critical" in m for m in sim.fc.statustext)
    s = sim.wait(lambda s: "battery_critical" in s["failsafes"], 5)
    sim.wait(lambda s: s["mode"] == "disarmed", 20)
    assert sim.plant.position()[2] < 0.05
    assert sim.fake_fc.failsafe_batt == 2
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == "battery_critical"]
    assert ev[0]["what"] == "triggered" and ev[0]["level"] in ("warning", "error")
    assert any(e["kind"] == "mode" and e.get("trigger") == "fc_disarmed"
               for e in sim.events_since(t0))
    # the latch: arming is refused until the battery is replaced
    r = sim.command("arm")
    assert r["ok"] is False and "battery" in r["error"]["message"]


# --- item 3: pose and setpoints ---------------------------------------------------------------


def test_pose_dropout_while_rolling_holds_and_clears(sim_config: Config) -> None:
    """With the flight controller as the pose source (the motion-capture source's dropout is
    tests/test_fusion.py's)."""
    cfg = with_config(without_extnav(sim_config), estimator={"pose_source": "fc"})
    sim = FaultSim(cfg)
    sim.to_rolling()
    sim.roll_circle()
    sim.run(1.0)
    t0 = sim.t
    sim.fc_faults.drop_types = {"LOCAL_POSITION_NED"}
    s = sim.wait(lambda s: "pose_stale" in s["failsafes"], 1.0)
    assert s["mode"] == "failsafe" and s["wheel"]["command"] == "hold"
    assert s["t"] - t0 <= sim_config.failsafe.pose_timeout + 0.1
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == "pose_stale"]
    assert "pose stale" in ev[0]["message"]
    sim.fc_faults.drop_types = set()
    sim.wait(lambda s: "pose_stale" not in s["failsafes"], 2)
    assert sim.command("stop")["ok"]
    sim.wait(lambda s: s["mode"] == "rolling", 5)


def test_pose_dropout_in_flight_lands(sim_config: Config) -> None:
    sim = FaultSim(sim_config)
    sim.to_flying()
    t0 = sim.t
    sim.fc_faults.drop_types = {"LOCAL_POSITION_NED"}
    s = sim.wait(lambda s: "pose_stale" in s["failsafes"], 1.0)
    assert s["mode"] in ("landing", "failsafe")
    sim.wait(lambda s: s["mode"] == "disarmed" or not s["armed"], 20)
    assert sim.plant.position()[2] < 0.05
    assert sim.failsafe_events("pose_stale", t0)[:1] == ["triggered"]


def test_velocity_stream_that_stops_holds_then_lands(sim_config: Config) -> None:
    sim = FaultSim(sim_config)
    sim.to_flying()
    for _ in range(10):  # a 10 Hz stream for a second
        assert sim.command("velocity", {"vx": 0.1, "vy": 0.0})["ok"]
        sim.run(0.1)
    t_stop = sim.t
    s = sim.wait(lambda s: "setpoint_stale" in s["failsafes"], 3)
    th = sim_config.failsafe
    assert s["t"] - t_stop >= th.setpoint_timeout - 0.2
    assert s["mode"] == "failsafe"
    ev = [e for e in sim.events_since(t_stop) if e.get("failsafe") == "setpoint_stale"]
    assert ev[0]["what"] == "triggered" and "setpoint stream stopped" in ev[0]["message"]
    # holding: it does not keep flying at 0.1 m/s
    x0 = sim.plant.position()[0]
    sim.run(2.0)
    assert abs(sim.plant.position()[0] - x0) < 0.1
    # after hold_then_land it escalates to landing
    sim.wait(lambda s: s["mode"] in ("landing", "disarmed"), th.hold_then_land + 3)
    assert "escalated" in sim.failsafe_events("setpoint_stale", t_stop)


def test_velocity_stream_that_stops_then_resumes_is_the_way_out(sim_config: Config) -> None:
    sim = FaultSim(sim_config)
    sim.to_flying()
    assert sim.command("velocity", {"vx": 0.0, "vy": 0.1})["ok"]
    sim.wait(lambda s: "setpoint_stale" in s["failsafes"], 3)
    assert sim.command("velocity", {"vx": 0.0, "vy": 0.0})["ok"]
    s = sim.wait(lambda s: "setpoint_stale" not in s["failsafes"], 2)
    assert s["mode"] == "flying"
