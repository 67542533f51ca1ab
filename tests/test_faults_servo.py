"""Issue 9, item 1: faults on the servo's CAN link and in the servo, in virtual time (the
stack of ``rqd sim --fast`` with the wire between rqd's adapter and the fake RMD-X made
faulty, tests/support/fault_harness.py). Each test injects, asserts the safe outcome and the event.

Covered elsewhere, referenced: no stale command after a bus-off or a reconnect is the servo
driver's own test (tests/test_servo_driver.py); a CAN error frame through the real driver is
in tests/test_faults_daemon.py; undecodable frames into the decoders in tests/test_rmdx.py,
tests/test_odrive.py and tests/test_faults_fuzz.py.
"""

from __future__ import annotations

import pytest
from support.fault_harness import FaultSim

from rqd.config import Config
from rqd.drivers import rmdx

pytestmark = pytest.mark.sim

TRACK_BOUND_M = 0.05
"""Tracking error a degraded but working servo link must stay within (rms) [m]."""


def _rolling_circle(cfg: Config, seed: int = 7) -> FaultSim:
    sim = FaultSim(cfg, seed=seed)
    sim.to_rolling()
    sim.roll_circle()
    sim.run(2.0)
    return sim


def test_silent_motor_holds_stops_rotors_and_clears(sim_config: Config) -> None:
    sim = _rolling_circle(sim_config)
    t0 = sim.t
    sim.servo_faults.silent = True
    s = sim.wait(lambda s: "servo_link_lost" in s["failsafes"], 1.0)
    assert s["mode"] == "failsafe"
    s = sim.settle(0.2)
    assert s is not None and s["wheel"]["command"] == "hold"
    assert all(r["thrust"] in (0.0, None) for r in s["rotors"])
    assert s["health"]["servo"]["state"] == "lost"
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == "servo_link_lost"]
    assert ev and ev[0]["what"] == "triggered" and ev[0]["level"] in ("error", "warning")
    assert "servo link lost" in ev[0]["message"]
    refused = sim.command("roll", {"path": {"kind": "line", "from": [0, 0], "to": [1, 0],
                                            "speed": 0.1}})
    assert refused["ok"] is False and "servo link lost" in refused["error"]["message"]
    sim.servo_faults.silent = False
    sim.wait(lambda s: "servo_link_lost" not in s["failsafes"], 2.0)
    assert sim.failsafe_events("servo_link_lost", t0) == ["triggered", "cleared"]
    assert sim.command("stop")["ok"]
    sim.wait(lambda s: s["mode"] == "rolling", 5)
    # nothing fell over on the way
    assert sim.state is not None and abs(sim.state["theta"] - 1.5708) < 0.3


def test_twenty_percent_frame_loss_tracks_without_failsafe(sim_config: Config) -> None:
    sim = _rolling_circle(sim_config)
    sim.servo_faults.drop = 0.2
    t0 = sim.t
    sim.run(8.0)
    assert sim.servo_faults.dropped > 50
    s = sim.state
    assert s is not None and s["mode"] == "rolling" and s["substate"] == "tracking", s and s["failsafes"]
    assert not [e for e in sim.events_since(t0) if e["kind"] == "failsafe"]
    assert all(st["health"]["servo"]["ok"] for st in sim.states if st["t"] > t0)
    rms, worst = sim.tracking_error(t0 + 1.0)
    print(f"20 % servo frame loss: tracking rms {100 * rms:.2f} cm, max {100 * worst:.2f} cm")
    assert rms < TRACK_BOUND_M


def test_fifty_ms_reply_delay_tracks_without_failsafe(sim_config: Config) -> None:
    sim = _rolling_circle(sim_config)
    sim.servo_faults.delay = 0.05
    t0 = sim.t
    sim.run(8.0)
    s = sim.state
    assert s is not None and s["mode"] == "rolling" and s["substate"] == "tracking", s and s["failsafes"]
    assert not [e for e in sim.events_since(t0) if e["kind"] == "failsafe"]
    rms, worst = sim.tracking_error(t0 + 1.0)
    print(f"50 ms servo delay: tracking rms {100 * rms:.2f} cm, max {100 * worst:.2f} cm")
    assert rms < TRACK_BOUND_M


def test_garbage_frames_are_dropped_not_fatal(sim_config: Config) -> None:
    sim = _rolling_circle(sim_config)
    sim.servo_faults.garbage = 0.2
    t0 = sim.t
    sim.run(6.0)
    assert sim.servo_faults.garbled > 50
    s = sim.state
    assert s is not None and s["mode"] == "rolling" and s["substate"] == "tracking", s and s["failsafes"]
    assert not [e for e in sim.events_since(t0) if e["kind"] == "failsafe"]
    omegas = [st["wheel"]["omega"] for st in sim.states if st["t"] > t0]
    assert all(o is not None and abs(o) < 100 for o in omegas)  # no garbage decoded as a speed
    rms, _ = sim.tracking_error(t0 + 1.0)
    assert rms < TRACK_BOUND_M
    # all garbage: the link is lost (nothing decodable), the failsafe holds
    sim.servo_faults.garbage = 1.0
    sim.wait(lambda s: "servo_link_lost" in s["failsafes"], 1.0)


@pytest.mark.parametrize("bit", [rmdx.ErrorBits.OVER_TEMPERATURE, rmdx.ErrorBits.STALL],
                         ids=["over_temperature", "stall"])
def test_servo_error_bits_raise_a_servo_failsafe(sim_config: Config,
                                                 bit: rmdx.ErrorBits) -> None:
    sim = _rolling_circle(sim_config)
    sim.motor.inject_errors(bit)
    s = sim.run(1.0, lambda s: "servo_fault" in s["failsafes"])
    assert s is not None, "no servo_fault failsafe"
    assert s["mode"] == "failsafe" and s["wheel"]["command"] == "hold"
    assert any(e["kind"] == "failsafe" and e.get("failsafe") == "servo_fault"
               for e in sim.events)


def test_servo_error_bits_reach_the_snapshot(sim_config: Config) -> None:
    """What does work today: the bits are decoded and reported (state of the wheel sample)."""
    sim = _rolling_circle(sim_config)
    sim.motor.inject_errors(rmdx.ErrorBits.OVER_TEMPERATURE)
    sim.run(0.5)
    assert sim.servo.errors & int(rmdx.ErrorBits.OVER_TEMPERATURE)
