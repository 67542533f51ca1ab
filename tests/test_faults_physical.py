"""Issue 9, item 5: physical faults in virtual time (tests/support/fault_harness.py): a push during
the stand-up transition, rolling into a wall, a collision; and the host's fault that looks
like one, a stalled fakes process freezing the vehicle mid stand-up."""

from __future__ import annotations

import math

import pytest
from support.fault_harness import FaultSim, with_config

from rqd.config import Config
from rqd.drivers.fake.world import World, wall

pytestmark = pytest.mark.sim


def _push_during_stand_up(cfg: Config, push: float) -> tuple[FaultSim, float]:
    """Arm flat, stand up; on the way (theta 1.2..1.5 rad) the wheel plane gets an extra
    ``push`` rad/s toward and past upright (a gust, a hand)."""
    sim = FaultSim(cfg)
    t0 = sim.begin_standing_up()
    done: list[float] = []

    def hook(sim: FaultSim) -> None:
        th = sim.plant.theta()
        if not done and 1.2 < th < 1.5:
            sim.plant._thd += push  # the plant's rim-mode theta rate [rad/s]
            sim.plant._cache_n = -1  # its sensed state changes now, not at the next step
            done.append(sim.t)

    sim.hooks.append(hook)
    sim.run(6.0)
    assert done, "never got near upright"
    return sim, t0


def test_a_push_the_transition_can_absorb_is_absorbed(sim_config: Config) -> None:
    """3 rad/s toward upright: the computed-torque controller brakes with full reverse thrust
    on rotors 1 and 4 and the stand-up completes."""
    sim, t0 = _push_during_stand_up(sim_config, 3.0)
    assert not sim.failsafe_events("transition_aborted", t0)
    s = sim.state
    assert s is not None and s["mode"] == "rolling" and abs(s["theta"] - math.pi / 2) < 0.05


def test_push_past_upright_during_transition_aborts_back_flat(sim_config: Config) -> None:
    sim, t0 = _push_during_stand_up(sim_config, 4.0)
    assert sim.failsafe_events("transition_aborted", t0) == ["triggered", "cleared"]
    s = sim.state
    assert s is not None and s["mode"] == "landed" and abs(s["theta"]) < 0.2
    assert any(e["kind"] == "tip_over" for e in sim.plant_events)  # it did fall back
    assert sim.plant.theta() < 0.2  # flat, face down (not upside down)


@pytest.mark.parametrize("stall", [0.15, 0.3, 0.6])
def test_a_stalled_fakes_process_mid_stand_up_does_not_abort_it(sim_config: Config,
                                                                stall: float) -> None:
    """Plant, fake FC, servo and mocap stand still for ``stall`` seconds near the stand-up's
    top speed while the daemon's tick runs on (a loaded CI host did this to a real-time fleet
    run): theta goes stale, the transition controller holds its reference and last command,
    and the stand-up completes; only the pose's staleness is reported."""
    sim = FaultSim(sim_config)
    t0 = sim.begin_standing_up()
    sim.wait(lambda s: s["theta"] is not None and s["theta"] > 0.5, 5)
    sim.frozen_until = sim.t + stall
    s = sim.wait(lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 10)
    assert not sim.failsafe_events("transition_aborted", t0)
    assert abs(sim.plant.theta() - math.pi / 2) < 0.05
    held = [e for e in sim.events_since(t0) if e["kind"] == "failsafe"
            and e.get("what") == "triggered"]
    assert {e["failsafe"] for e in held} <= {"pose_stale", "fc_link_lost", "servo_link_lost"}
    assert s["armed"]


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
    """Pushing against the wall without the impact seen (the collision check off): the stall
    check, ArduPilot Rover's crash check, holds."""
    sim, t0 = _roll_into_wall(with_config(sim_config, failsafe={"collision_decel": 1000.0}))
    assert "triggered" in sim.failsafe_events("stall", t0)
    assert sim.state is not None and sim.state["wheel"]["command"] == "hold"


def test_collision_fires_the_collision_failsafe(sim_config: Config) -> None:
    sim, t0 = _roll_into_wall(sim_config)
    assert sim.failsafe_events("collision", t0)[:1] == ["triggered"]
    hit = min(e["t"] for e in sim.plant_events if e["kind"] == "collision")
    ev = next(e for e in sim.events_since(t0) if e.get("failsafe") == "collision")
    assert ev["t"] - hit <= 0.1, (ev["t"], hit)  # within a few ticks of the impact
    assert "the wheel stopped at" in ev["message"]
    assert sim.state is not None and sim.state["mode"] == "failsafe"
    assert sim.state["wheel"]["command"] == "hold"
    assert not sim.failsafe_events("stall", t0)  # the impact, not the stall, stopped it
    # the way out: stop, then roll away from the wall
    assert sim.command("stop")["ok"]
    sim.wait(lambda s: s["mode"] == "rolling", 5)
    assert "cleared" in sim.failsafe_events("collision", t0)


def test_rolling_the_circle_and_stopping_is_no_collision(sim_config: Config) -> None:
    sim = FaultSim(sim_config)
    sim.to_rolling()
    t0 = sim.t
    sim.roll_circle(radius=0.25, speed=0.3)
    sim.run(6.0)
    assert sim.command("stop")["ok"]
    sim.wait(lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 5)
    assert not sim.failsafe_events("collision", t0)


def test_a_collision_in_the_tunnel_stops_the_vehicle(sim_config: Config) -> None:
    """Experiment 4's tunnel, rolled into off-centre without its corridor: the wheel meets
    the tunnel's mouth, the collision failsafe holds the vehicle there and says why."""
    from rqd.drivers.fake.world import Box

    tunnel = World(boxes=(Box(center=(0.95, -0.025, 0.2), size=(0.5, 0.05, 0.4), name="left"),
                          Box(center=(0.95, -0.255, 0.2), size=(0.5, 0.05, 0.4), name="right")))
    sim = FaultSim(sim_config, world=tunnel)
    s = sim.to_rolling()
    x, y = s["position"][:2]
    t0 = sim.t
    r = sim.command("roll", {"path": {"kind": "line", "from": [x, y - 0.03],
                                      "to": [x + 2.0, y - 0.03], "speed": 0.18}})
    assert r["ok"], r
    sim.run(8.0)
    hits = [e for e in sim.plant_events if e["kind"] == "collision"]
    assert hits, "never touched the tunnel"
    assert sim.failsafe_events("collision", t0)[:1] == ["triggered"]
    assert sim.state is not None and sim.state["mode"] == "failsafe"
    assert sim.plant.position()[0] < 0.75  # held at the mouth, not pushed through
    assert abs(sim.plant.theta() - math.pi / 2) < 0.3  # still upright
