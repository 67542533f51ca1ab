"""Issue 9, item 4: battery low and critical in each mode (rqd's own battery failsafes,
thresholds cfg.failsafe.battery_*_remaining and cfg.vehicle.battery.*_voltage, delay
cfg.failsafe.battery_delay), in virtual time: charge is taken out of the plant's pack and the
fake FC reports it in BATTERY_STATUS, as on the vehicle."""

from __future__ import annotations

from typing import Any

import pytest
from support.fault_harness import FaultSim, with_config

from rqd.config import Config

pytestmark = pytest.mark.sim

LOW = 0.80
"""Fraction of the capacity drawn for 'low' (20 % left: below 25 %, above 10 %)."""
CRITICAL = 0.93
"""... and for 'critical' (7 % left)."""


def _in_mode(cfg: Config, mode: str) -> FaultSim:
    sim = FaultSim(cfg)
    if mode == "disarmed":
        sim.ready()
    elif mode == "landed":
        sim.ready()
        assert sim.command("arm")["ok"]
        sim.wait(lambda s: s["mode"] == "landed", 10)
    elif mode == "flying":
        sim.to_flying()
    elif mode == "rolling":
        sim.to_rolling()
        sim.roll_circle()
    elif mode == "transitioning":
        sim.ready()
        assert sim.command("arm")["ok"]
        sim.wait(lambda s: s["mode"] == "landed", 10)
        assert sim.command("transition", {"to": "rolling"})["ok"]
        sim.wait(lambda s: s["mode"] == "transitioning", 2)
    return sim


def _drain(sim: FaultSim, fraction: float) -> float:
    t0 = sim.t
    sim.plant.drain_battery(fraction * sim.cfg.vehicle.battery.capacity_mah - sim.plant.consumed_mah())
    return t0


def _event(sim: FaultSim, kind: str, t0: float) -> dict[str, Any]:
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == kind]
    assert ev, f"no {kind} event"
    return ev[0]


@pytest.mark.parametrize("mode", ["disarmed", "landed", "flying", "rolling"])
def test_battery_low_warns_and_refuses_to_go_up(sim_config: Config, mode: str) -> None:
    sim = _in_mode(sim_config, mode)
    t0 = _drain(sim, LOW)
    s = sim.wait(lambda s: "battery_low" in s["failsafes"], sim_config.failsafe.battery_delay + 3)
    assert s["t"] - t0 >= sim_config.failsafe.battery_delay - 0.05  # rides through sag
    assert s["mode"] == mode if mode != "rolling" else s["mode"] == "rolling"
    ev = _event(sim, "battery_low", t0)
    assert ev["what"] == "triggered" and ev["level"] == "warning" and "battery low" in ev["message"]
    assert "battery_critical" not in s["failsafes"]
    if mode == "landed":
        r = sim.command("takeoff", {"altitude": 0.5})
        assert r["ok"] is False and "battery" in r["error"]["message"]
        r = sim.command("transition", {"to": "rolling"})
        assert r["ok"] is False and "battery" in r["error"]["message"]
    # a warning only: still in the same mode a while later
    s2 = sim.settle(1.0)
    assert s2 is not None and s2["mode"] == s["mode"]


EXPECT_CRITICAL = {
    "disarmed": ("disarmed", "warning"),
    "landed": ("disarmed", "critical"),
    "flying": ("disarmed", "error"),        # lands, then disarms
    "rolling": ("disarmed", "critical"),
    "transitioning": ("disarmed", "error"),  # aborts to its side, then disarms there
}


@pytest.mark.parametrize("mode", list(EXPECT_CRITICAL))
def test_battery_critical_ends_disarmed(sim_config: Config, mode: str) -> None:
    if mode == "transitioning":  # fire within the transition (it lasts ~2 s)
        sim_config = with_config(sim_config, failsafe={"battery_delay": 0.1})
    sim = _in_mode(sim_config, mode)
    t0 = _drain(sim, CRITICAL)
    s = sim.wait(lambda s: "battery_critical" in s["failsafes"],
                 sim_config.failsafe.battery_delay + 3)
    end, level = EXPECT_CRITICAL[mode]
    ev = _event(sim, "battery_critical", t0)
    assert ev["what"] == "triggered" and ev["level"] == level, ev
    assert "battery critical" in ev["message"]
    if mode == "flying":
        sim.wait(lambda s: s["mode"] == "landing", 1)
    if mode == "transitioning":  # aborted back to lying flat first
        assert s["mode"] in ("transitioning", "failsafe") and "to_fly" in s["substate"], s
        sim.wait(lambda s: s["mode"] in ("landed", "disarmed"), 10)
    s = sim.wait(lambda s: s["mode"] == end and not s["armed"], 25)
    assert sim.plant.position()[2] < 0.3
    assert all(r["thrust"] in (0.0, None) for r in s["rotors"])
    # latched until the battery is replaced: arming is refused
    r = sim.command("arm")
    assert r["ok"] is False and "battery" in r["error"]["message"], r
