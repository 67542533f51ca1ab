"""``rqd sim --vehicles N``: N vehicles in one world, each an obstacle to the others.

Pure parts: the wheel's box and gap, moving a box of the collider, the fleet's placement and
plan (ids, offsets, headings, worlds with one box per other vehicle), the proximity figures.
Fast mode: the default fleet of three in one virtual time; a vehicle rolled into a parked one
is stopped by it and the contact is reported. Real time: two vehicles through one router
(two daemons, two fakes processes), every process gone afterwards.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.cli.sim import scenario_config
from rqd.config import Config
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.world import Box, Collider, World, body_axis, wheel_box, wheel_gap
from rqd.runtime.procs import port_free
from rqd.sim.fleet import (
    Proximity,
    collider_of,
    fleet_table,
    mover_name,
    plan,
    run_fleet_fast,
    run_fleet_realtime,
    start_pose,
)
from rqd.sim.scenario import Fleet, FleetVehicle, Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
R, HW = 0.18, 0.06


def _config_of(sc: Scenario, i: int) -> Config:
    cfg, _ = scenario_config(None, sc.config_overrides, 1 + i)
    return cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"enabled": False})})


# -- geometry ------------------------------------------------------------------------------

def test_wheel_box_fits_upright_and_flat_wheels() -> None:
    up = wheel_box((1.0, 2.0, R), (0.0, 1.0, 0.0), R, HW)  # upright, rolling along x
    assert up.center == (1.0, 2.0, R)
    assert up.yaw == pytest.approx(math.pi / 2)  # its x along the axis (world y)
    assert up.size == pytest.approx((2 * HW, 2 * R, 2 * R))
    flat = wheel_box((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), R, HW)
    assert flat.size == pytest.approx((2 * R, 2 * R, 2 * HW))


@settings(max_examples=60, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(0.0, math.pi / 2),
       st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_wheel_box_holds_the_whole_wheel(az: float, tilt: float, bx: float, by: float) -> None:
    axis = (math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt))
    box = wheel_box((bx, by, 0.5), axis, R, HW)
    # points of the cylinder's rims, in the box frame, lie inside the box
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    # two unit vectors perpendicular to the axis
    ref = (0.0, 0.0, 1.0) if abs(axis[2]) < 0.9 else (1.0, 0.0, 0.0)
    u = _unit(_cross(axis, ref))
    v = _cross(axis, u)
    for k in range(24):
        a = 2 * math.pi * k / 24
        for side in (-HW, HW):
            p = [(bx, by)[i] + R * (math.cos(a) * u[i] + math.sin(a) * v[i]) + side * axis[i]
                 for i in range(2)]
            pz = 0.5 + R * (math.cos(a) * u[2] + math.sin(a) * v[2]) + side * axis[2]
            lx = c * (p[0] - bx) + s * (p[1] - by)
            ly = -s * (p[0] - bx) + c * (p[1] - by)
            assert abs(lx) <= box.size[0] / 2 + 1e-9
            assert abs(ly) <= box.size[1] / 2 + 1e-9
            assert abs(pz - 0.5) <= box.size[2] / 2 + 1e-9


def _cross(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in a))
    return (a[0] / n, a[1] / n, a[2] / n)


def test_wheel_gap_along_the_line_of_centres() -> None:
    up = (0.0, 1.0, 0.0)  # upright wheels rolling along x
    d, gap = wheel_gap((0, 0, R), up, (1.0, 0, R), up, R, HW)  # one behind the other
    assert d == pytest.approx(1.0) and gap == pytest.approx(1.0 - 2 * R)
    d, gap = wheel_gap((0, 0, R), up, (0, 0.5, R), up, R, HW)  # side by side
    assert gap == pytest.approx(0.5 - 2 * HW)
    assert wheel_gap((0, 0, R), up, (0, 0.1, R), up, R, HW)[1] < 0


def test_collider_moves_a_box() -> None:
    far = Box(center=(50.0, 0.0, 0.0), size=(0.1, 0.1, 0.1), name="vehicle rq2")
    c = Collider(World(boxes=(far,)), R, HW)
    cg, axis = (0.0, 0.0, R), (0.0, 1.0, 0.0)
    assert c.collide(cg, axis) == []
    c.move(0, wheel_box((0.3, 0.0, R), axis, R, HW))  # the other wheel 0.3 m ahead
    (hit,) = c.collide(cg, axis)
    assert hit.box == 0 and hit.normal[0] == pytest.approx(-1.0)
    assert hit.depth == pytest.approx(2 * R - 0.3)
    with pytest.raises(IndexError, match="no box 1"):
        c.move(1, far)


def test_body_axis() -> None:
    assert body_axis((1.0, 0.0, 0.0, 0.0)) == (0.0, 0.0, 1.0)
    h = math.sqrt(0.5)
    assert body_axis((h, h, 0.0, 0.0)) == pytest.approx((0.0, -1.0, 0.0))  # rolled 90 deg


# -- planning ------------------------------------------------------------------------------

def test_fleet_placement_and_overrides() -> None:
    f = Fleet(spacing=(0.5, 1.0), yaw_step=0.5,
              vehicles=(FleetVehicle(), FleetVehicle(offset=(9.0, 9.0), yaw=-1.0)))
    assert f.placement(0, 0.1) == ((0.0, 0.0), 0.1)
    assert f.placement(1, 0.1) == ((9.0, 9.0), -1.0)
    assert f.placement(3, 0.1) == ((1.5, 3.0), pytest.approx(1.6))


def test_plan_gives_ids_offsets_and_worlds() -> None:
    sc = load_scenario("exp4")  # a world with two walls
    members = plan(3, sc, _config_of)
    assert [m.vid for m in members] == ["rq1", "rq2", "rq3"]
    assert [m.cfg.zenoh.vehicle_id for m in members] == ["rq1", "rq2", "rq3"]
    assert len({m.cfg.fakes.seed for m in members}) == 3
    assert [m.offset for m in members] == [(0.0, 0.0), (0.0, 2.0), (0.0, 4.0)]
    walls = len(sc.world.boxes)
    for m in members:
        # every vehicle's walls, then one box per other vehicle, named after it
        assert len(m.world.boxes) == 3 * walls + 2
        assert set(m.movers) == {o.vid for o in members} - {m.vid}
        for vid, k in m.movers.items():
            assert m.world.boxes[k].name == mover_name(vid)
    # rq1's world holds rq2's walls 2 m along y, and rq2's wheel where it starts
    rq1, rq2 = members[0], members[1]
    shifted = [b for b in rq1.world.boxes if b.name.endswith("(rq2)")]
    assert [b.center[1] for b in shifted] == pytest.approx(
        [b.center[1] + 2.0 for b in sc.world.boxes])
    (x, y, _), _ = start_pose(rq2.cfg, rq2.sc)
    box = rq1.world.boxes[rq1.movers["rq2"]]
    assert box.center[:2] == pytest.approx((x, y + 2.0))
    with pytest.raises(ValueError, match=r"1\.\.256"):
        plan(0, sc, _config_of)


def test_proximity_pairs_and_contacts() -> None:
    p = Proximity(["rq1", "rq2", "rq3"], R, HW)
    up = (0.0, 1.0, 0.0)
    p.update("rq1", (0.0, 0.0, R), up, 0.0)
    p.update("rq2", (1.0, 0.0, R), up, 0.0)
    p.update("rq2", (0.6, 0.0, R), up, 1.0)
    p.update("rq3", (5.0, 0.0, R), up, 1.0)
    p.contact("rq1", "vehicle rq2")
    p.contact("rq1", "tunnel-left")  # a wall, not a vehicle
    f = p.figures("rq1")
    assert f["nearest_vehicle"] == "rq2" and f["vehicle_contacts"] == 1
    assert f["min_vehicle_distance_m"] == pytest.approx(0.6)
    assert f["min_vehicle_gap_m"] == pytest.approx(0.6 - 2 * R)
    assert p.figures("rq3")["nearest_vehicle"] == "rq2"
    assert p.figures("rq3")["min_vehicle_distance_m"] == pytest.approx(4.4)
    assert [r["pair"] for r in p.table()] == [["rq1", "rq2"], ["rq1", "rq3"], ["rq2", "rq3"]]


# -- fast ----------------------------------------------------------------------------------

@pytest.mark.sim
@pytest.mark.slow
def test_fast_fleet_of_three(tmp_path: Path) -> None:
    sc = load_scenario("fleet", {"duration": 8.0})
    members = plan(3, sc, _config_of)
    res = run_fleet_fast(sc, members, tmp_path)
    text = fleet_table(res)
    by = {m.vid: r for m, r in zip(members, res.results, strict=True)}
    for vid, r in by.items():
        f = r.figures
        assert f["steps_completed_fraction"] == 1.0, (vid, r.failure)
        assert f["vehicle_contacts"] == 0 and f["collisions"] == 0
        assert f["circle_laps"] > 0.5
        assert 0.1 < f["min_vehicle_gap_m"] < f["min_vehicle_distance_m"] < 1.0
        assert {c["metric"] for c in r.criteria} >= {"vehicle_contacts", "min_vehicle_gap_m"}
        assert vid in text
    assert by["rq1"].figures["nearest_vehicle"] == "rq2"
    assert by["rq3"].figures["nearest_vehicle"] == "rq2"
    # the middle one swings past both neighbours the same way (the fleet is symmetric)
    pairs = {tuple(p["pair"]): p for p in res.pairs}
    assert pairs[("rq1", "rq2")]["min_distance_m"] == pytest.approx(
        pairs[("rq2", "rq3")]["min_distance_m"], abs=0.01)
    assert pairs[("rq1", "rq3")]["min_distance_m"] > pairs[("rq1", "rq2")]["min_distance_m"]
    # each flew in its own frame: the same circle, turned round for rq2
    assert by["rq1"].trace["y"][-1] == pytest.approx(-by["rq2"].trace["y"][-1], abs=0.02)
    assert res.passed == all(r.passed for r in res.results)


PARK = """name = "park"
[start]
posture = "flat"
[[steps]]
verb = "status"
wait = { seconds = 14 }
"""

RAM = """name = "ram"
time_limit = 30.0
[start]
posture = "flat"
[fleet]
vehicles = [{{}}, {{ offset = [0.6, -0.18], scenario = "{park}" }}]
[[steps]]
verb = "arm"
wait = {{ mode = "landed", timeout = 10 }}
[[steps]]
verb = "transition"
args = {{ to = "rolling" }}
wait = {{ mode = "rolling", substate = "holding", timeout = 15 }}
[[steps]]
verb = "roll"
args = {{ path = {{ kind = "line", from = [0.0, -0.18], to = [1.2, -0.18], speed = 0.15 }} }}
wait = {{ seconds = 8 }}
"""


@pytest.mark.sim
@pytest.mark.slow
def test_fast_vehicle_is_stopped_by_a_parked_one(tmp_path: Path) -> None:
    park = tmp_path / "park.toml"
    park.write_text(PARK)
    ram = tmp_path / "ram.toml"
    ram.write_text(RAM.format(park=park))
    sc = load_scenario(str(ram))
    members = plan(2, sc, _config_of)
    assert members[1].sc.name == "park" and members[1].offset == (0.6, -0.18)
    res = run_fleet_fast(sc, members, None)
    rq1, rq2 = res.results
    # rq1 rolls at the parked rq2 lying flat 0.6 m ahead and is held off by it
    assert rq1.figures["vehicle_contacts"] >= 1 and rq1.figures["collisions"] >= 1
    assert max(rq1.trace["x"]) < 0.6 - 0.18  # its centre never got past rq2's near edge
    assert max(rq1.trace["x"]) > 0.15  # it did roll up to it
    assert rq2.figures["steps_completed_fraction"] == 1.0
    assert rq1.figures["min_vehicle_gap_m"] < 0.05  # the collider tests box faces only
    assert not rq1.passed and not res.passed
    assert any(c["metric"] == "vehicle_contacts" and not c["pass"] for c in rq1.criteria)


def test_cli_refuses_bad_fleet_usage(capsys: pytest.CaptureFixture[str]) -> None:
    from rqd.cli import main
    assert main(["sim", "--vehicles", "0", "--fast"]) == 2
    assert "1..256" in capsys.readouterr().err
    assert main(["sim", "--vehicles", "2", "--scenario", "all"]) == 2


# -- real time -----------------------------------------------------------------------------

def _leftovers(marks: list[str]) -> list[str]:
    """Processes whose command line names one of ``marks`` (the run's folder, its ports)."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True,
                         check=True).stdout.splitlines()[1:]
    return [x for x in out if any(m in x for m in marks) and "ps -eo" not in x]


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_fleet_of_two(tmp_path: Path) -> None:
    sc = load_scenario("fleet", {"duration": 4.0})
    members = plan(2, sc, lambda sc_i, i: scenario_config(None, sc_i.config_overrides, 1 + i)[0])
    said: list[str] = []
    res = run_fleet_realtime(sc, members, tmp_path, announce=said.append)
    assert said and "through the router tls/127.0.0.1:" in said[0]  # mutual TLS
    for m, r in zip(members, res.results, strict=True):
        f = r.figures
        # both came up over the real protocols and took commands through the router: armed
        # (step 1) and started standing up (step 2). The whole mission is test_sim_realtime's
        # and, in virtual time, test_fast_fleet_of_three's: two real-time vehicles take about
        # 1.5 of this machine's 2 cores, so on a loaded host a daemon starved to a 50 Hz loop
        # can rightly trip the transition's tracking or servo-link failsafe; the vehicle then
        # lies back down, the runner reports it failed, and that is what is checked here.
        assert f["steps_completed_fraction"] >= 0.2, (m.vid, r.failure)
        assert f["transitions"] >= 1, (m.vid, r.failure)
        assert f["tip_overs"] == 0, (m.vid, r.failure)
        assert r.passed == (not r.failure and all(c["pass"] for c in r.criteria))
        assert f["daemon_exit"] == 0 and f["fakes_exit"] == 0 and f["router_exit"] == 0
        # each saw the other through the truth both fakes publish over the router
        assert f["nearest_vehicle"] == ("rq2" if m.vid == "rq1" else "rq1")
        assert 0.4 < f["min_vehicle_distance_m"] < 0.7
        assert f["vehicle_contacts"] == 0 and f["min_vehicle_gap_m"] > 0.05
        assert (tmp_path / m.vid / "log.mcap").stat().st_size > 0
        cfg = (tmp_path / m.vid / "run-config.toml").read_text()
        assert 'mode = "client"' in cfg and f'vehicle_id = "{m.vid}"' in cfg
        assert "[zenoh.tls]" in cfg and f"{m.vid}-key.pem" in cfg
    # no process of the run is left (router, fakes, daemons, their MAVSDK servers), and
    # every port it used is free again
    ports = []
    for m in members:
        text = (tmp_path / m.vid / "run-config.toml").read_text()
        ports += [int(text.split(f"{k} = ")[1].split()[0]) for k in ("fc_port", "servo_port")]
    router = int(said[0].split("tls/127.0.0.1:")[1].split()[0])
    assert _leftovers([str(tmp_path), *(f"127.0.0.1:{p}" for p in (*ports, router))]) == []
    assert port_free(ports[0], socket.SOCK_DGRAM)
    assert _nobody_listens(ports[1]) and _nobody_listens(router)


def _nobody_listens(port: int) -> bool:
    """No socket listens on TCP ``port`` (closed connections may linger in TIME_WAIT)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
    return True


@pytest.mark.sim
@pytest.mark.slow
def test_cli_fleet_fast_reports(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "rqd", "sim", "--vehicles", "2", "--fast",
                        "--quiet", "--set", "duration=3", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert "fleet of 2 (fast)" in r.stdout and "[rq1] scenario fleet" in r.stdout, r.stderr
    fleet = json.loads((tmp_path / "fleet.json").read_text())
    assert [m["vehicle"] for m in fleet["members"]] == ["rq1", "rq2"]
    assert r.returncode == (0 if fleet["passed"] else 1)
    for vid in ("rq1", "rq2"):
        rep = json.loads((tmp_path / vid / "report.json").read_text())
        assert rep["vehicle"] == vid and "min_vehicle_gap_m" in rep["figures"]


def test_plant_collider_is_reachable() -> None:
    from rqd.config import bundled_config_dir, load_config
    cfg = load_config(bundled_config_dir() / "sim.toml")
    plant = Plant(cfg.vehicle, world=World(boxes=(Box(center=(9, 9, 9), size=(1, 1, 1)),)))
    assert isinstance(collider_of(plant), Collider)
