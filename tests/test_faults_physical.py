"""Issue 9, item 5: physical faults in virtual time (tests/fault_harness.py): a push during
the stand-up transition, rolling into a wall, a collision."""

from __future__ import annotations

import math

import pytest
from fault_harness import FaultSim

from rqd.config import Config
from rqd.drivers.fake.world import World, wall


def _push_during_stand_up(cfg: Config, push: float) -> tuple[FaultSim, float]:
    """Arm flat, stand up; on the way (theta 1.2..1.5 rad) the wheel plane gets an extra
    ``push`` rad/s toward and past upright (a gust, a hand)."""
    sim = FaultSim(cfg)
    sim.ready()
    assert sim.command("arm")["ok"]
    sim.wait(lambda s: s["mode"] == "landed", 10)
    t0 = sim.t
    assert sim.command("transition", {"to": "rolling"})["ok"]
    done: list[float] = []

    def hook(sim: FaultSim) -> None:
        th = sim.plant.theta()
        if not done and 1.2 < th < 1.5:
            sim.plant._thd += push  # the plant's rim-mode theta rate [rad/s]
            done.append(sim.t)

    sim.hooks.append(hook)
    sim.run(6.0)
    assert done, "never got near upright"
    return sim, t0


def test_push_past_upright_during_transition_aborts_back_flat(sim_config: Config) -> None:
    sim, t0 = _push_during_stand_up(sim_config, 3.0)
    assert sim.failsafe_events("transition_aborted", t0) == ["triggered", "cleared"]
    s = sim.state
    assert s is not None and s["mode"] == "landed" and abs(s["theta"]) < 0.2
    assert any(e["kind"] == "tip_over" for e in sim.plant_events)  # it did fall back
    assert sim.plant.theta() < 0.2  # flat, face down (not upside down)


def test_flipped_over_during_transition_disarms(sim_config: Config) -> None:
    sim, t0 = _push_during_stand_up(sim_config, 6.0)
    assert sim.plant.theta() > 2.5  # on its back
    assert "triggered" in sim.failsafe_events("tip_over", t0)
    assert sim.state is not None and not sim.state["armed"]


def _roll_into_wall(cfg: Config) -> tuple[FaultSim, float]:
    """Stand up at the origin and roll a line east through a wall at x = 0.5 m."""
    sim = FaultSim(cfg, world=World(boxes=(wall((0.5, -1.0), (0.5, 1.0)),)))
    s = sim.to_rolling()
    x, y = s["position"][:2]
    t0 = sim.t
    r = sim.command("roll", {"path": {"kind": "line", "from": [x, y], "to": [x + 1.5, y],
                                      "speed": 0.2}})
    assert r["ok"], r
    sim.run(4.0 + cfg.failsafe.stall_time)
    assert any(e["kind"] == "collision" for e in sim.plant_events), "never hit the wall"
    assert sim.plant.position()[0] < 0.5
    return sim, t0


def test_rolling_into_a_wall_stays_upright_and_armed_safe(sim_config: Config) -> None:
    """What works today: hitting the wall does not tip the vehicle or crash the stack."""
    sim, _ = _roll_into_wall(sim_config)
    s = sim.state
    assert s is not None and s["mode"] in ("rolling", "failsafe")
    assert abs(s["theta"] - math.pi / 2) < 0.3
    assert all(abs(st["wheel"]["torque_cmd"]) <= 1.6 for st in sim.states)


def test_stall_against_a_wall_holds(sim_config: Config) -> None:
    sim, t0 = _roll_into_wall(sim_config)
    assert "triggered" in sim.failsafe_events("stall", t0)
    assert sim.state is not None and sim.state["wheel"]["command"] == "hold"


@pytest.mark.xfail(strict=True, reason=(
    "Nothing sets Snapshot.collision (rqd/vehicle_io.py): neither rqd/driver_io.py nor "
    "rqd/inproc.py detects a collision, so the 'collision' failsafe in rqd/failsafe.py can "
    "never fire. Needed: a detector (an acceleration spike in the FC's HIGHRES_IMU/"
    "SCALED_IMU beyond a configured g, or a wheel-speed drop with high demand) in the "
    "drivers' snapshot, with its threshold in cfg.failsafe."))
def test_collision_fires_the_collision_failsafe(sim_config: Config) -> None:
    sim, t0 = _roll_into_wall(sim_config)
    assert "triggered" in sim.failsafe_events("collision", t0)
    assert sim.state is not None and sim.state["mode"] == "failsafe"
