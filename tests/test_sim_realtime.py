"""The daemon against the fakes over the real protocols (MAVSDK/UDP, python-can/socketcand,
Zenoh), three processes on loopback; `rqd cmd` and `rqd watch` from a second "terminal"; and
the same scenario run fast and real-time giving the same flight."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from rqd.config import Config
from rqd.runtime.recorder import read_log
from rqd.sim.fast import run_fast
from rqd.sim.realtime import run_realtime
from rqd.sim.scenario import load_scenario


def _modes(trace_modes: list[str]) -> list[str]:
    """The sequence of top-level modes. A landing the FC ends with its own disarm may pass
    through "landed" for as long as its landed state (2 Hz) arrives before its heartbeat
    (1 Hz): which comes first depends on when the streams were asked for, so that step is
    left out."""
    out: list[str] = []
    for m in trace_modes:
        top = m.split("/")[0]
        if out and top == "disarmed" and out[-1] == "landed" and len(out) > 1 \
                and out[-2] == "landing":
            out.pop()
        if not out or out[-1] != top:
            out.append(top)
    return out


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_smoke_with_remote_cli(sim_config: Config, tmp_path: Path) -> None:
    sc = load_scenario("smoke")
    box: dict[str, Any] = {}
    endpoint: list[str] = []

    def announce(msg: str) -> None:
        endpoint.append(msg.split("--connect ")[1].split(")")[0])

    def run() -> None:
        box["rt"] = run_realtime(sim_config, sc, tmp_path / "rt", free_ports=True,
                                 announce=announce)

    th = threading.Thread(target=run)
    th.start()
    try:
        for _ in range(300):
            if endpoint:
                break
            time.sleep(0.05)
        assert endpoint, "the run never said where its Zenoh endpoint is"
        cli = [sys.executable, "-m", "rqd"]
        deadline = time.monotonic() + 40
        status: dict[str, Any] = {}
        while time.monotonic() < deadline:
            r = subprocess.run([*cli, "cmd", "status", "--connect", endpoint[0], "--timeout",
                                "2"], capture_output=True, text=True, timeout=30)
            if r.returncode == 0:
                status = json.loads(r.stdout)
                break
            time.sleep(0.5)
        assert status.get("ok") is True, status
        assert "mode" in status
        w = subprocess.run([*cli, "watch", "--json", "--duration", "1.5", "--connect",
                            endpoint[0]], capture_output=True, text=True, timeout=30)
        assert w.returncode == 0, w.stderr
        lines = [json.loads(x) for x in w.stdout.splitlines() if x.startswith("{")]
        assert len(lines) > 20  # >= 50 Hz state
        assert {"t", "mode", "position", "battery", "health", "loop"} <= set(lines[-1])
        bad = subprocess.run([*cli, "cmd", "takeoff", "altitude=-1", "--connect", endpoint[0]],
                             capture_output=True, text=True, timeout=30)
        assert bad.returncode == 1 and '"invalid"' in bad.stdout
    finally:
        th.join(120)
    rt = box["rt"]
    assert rt.passed, (rt.failure, rt.criteria)
    assert rt.figures["daemon_exit"] == 0 and rt.figures["fakes_exit"] == 0
    topics = {m.topic for m in read_log(tmp_path / "rt" / "log.mcap")}
    assert {"/state", "/pose", "/event", "/request", "/command"} <= topics

    # the same scenario in virtual time flies the same way
    fast = run_fast(sim_config, sc, tmp_path / "fast")
    assert fast.passed, fast.failure
    assert _modes(fast.modes) == _modes(rt.modes), (fast.modes, rt.modes)
    for key in ("x", "y"):
        assert abs(fast.trace[key][-1] - rt.trace[key][-1]) < 0.05, key
    assert abs(fast.figures["max_altitude_m"] - rt.figures["max_altitude_m"]) < 0.05
    assert abs(fast.figures["transition_overshoot_deg"]
               - rt.figures["transition_overshoot_deg"]) < 1.0

    # one shell: what the daemon logs and publishes, the fast run logs and publishes too
    rt_log, fast_log = (list(read_log(tmp_path / d / "log.mcap")) for d in ("rt", "fast"))
    assert {m.topic for m in rt_log} == {m.topic for m in fast_log}
    rt_fields, fast_fields = ({k for m in log if m.topic == "/state" for k in m.data}
                              for log in (rt_log, fast_log))
    # the daemon alone has an API (its counters); everything else is the same state
    assert rt_fields - {"api"} == fast_fields, (rt_fields ^ fast_fields)


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_hybrid_mission_over_the_real_protocols(sim_config: Config,
                                                         tmp_path: Path) -> None:
    """`make sim`: the hybrid mission (roll, lie down, fly over the obstacle, land, stand up,
    roll away) in real time, daemon and fakes as processes over MAVLink/socketcand/Zenoh,
    rolling on the mocap EKF and flying on the pose forwarded to the FC."""
    r = run_realtime(sim_config, load_scenario("hybrid"), tmp_path / "hyb", free_ports=True)
    assert r.figures["daemon_exit"] == 0 and r.figures["fakes_exit"] == 0
    failed = {c["metric"] for c in r.criteria if not c["pass"]}
    if failed and not r.failure and failed <= TRACKING and r.figures["plant_stalls"]:
        # every step done, no failsafe, but the host froze the plant while the reference ran
        # on (a 75 ms stall while rolling at 0.18 m/s is 1.4 cm): the tracking figure is the
        # host's; it is still bounded, and the fast run judges tracking without a host
        print(f"tracking {failed} missed with {r.figures['plant_stalls']} plant stall(s) up to "
              f"{r.figures['plant_longest_stall_s']:.3f} s on this host")
        assert r.figures["roll_rms_error_cm"] < 3.0
        return
    assert r.passed, (r.failure, [c for c in r.criteria if not c["pass"]],
                      r.figures["plant_stalls"])


TRACKING = {"roll_rms_error_cm", "roll_max_error_cm", "circle_radial_rms_cm",
            "circle_radial_max_cm"}
"""Figures a host stall of the fakes moves (the plant stands still, the reference does not)."""


def test_plant_stalls_are_read_from_the_fakes_log(tmp_path: Path) -> None:
    from rqd.sim.realtime import plant_stalls

    log = tmp_path / "fakes.log"
    assert plant_stalls(log) == (0, 0.0)  # no log
    log.write_text("rqd fakes: the plant fell 0.075 s behind real time at plant t = 47.16 s "
                   "and skipped ahead (stall 1); the vehicle stood still meanwhile\n"
                   "rqd fakes: 2 stalls, the longest 0.075 s\n")
    assert plant_stalls(log) == (2, 0.075)
    log.write_text("nothing of the kind\n")
    assert plant_stalls(log) == (0, 0.0)


def test_a_timed_out_wait_says_what_the_vehicle_did_instead() -> None:
    """The failure of a step whose wait timed out carries the mode changes and failsafes since
    it was sent (what a CI log needs to tell a real fault from a slow host)."""
    from rqd.sim.realtime import with_trail
    from rqd.sim.scenario import ScriptRunner

    runner = ScriptRunner(load_scenario("fleet"))
    assert runner.poll(0.0, {"mode": "disarmed"}) is not None
    runner.on_reply(0.0, {"ok": True})
    assert runner.poll(1.0, {"mode": "landed"}) is not None  # arm done: transition sent
    runner.on_reply(1.0, {"ok": True})
    assert runner.poll(17.0, {"mode": "landed", "substate": ""}) is None
    assert "waited 15 s" in runner.failed
    events = [{"t": 0.5, "kind": "mode", "message": "disarmed -> landed"},
              {"t": 1.2, "kind": "failsafe", "message": "transition_aborted triggered"},
              {"t": 1.3, "kind": "command", "message": "not a trail"},
              {"t": 1.4, "kind": "mode", "message": "to_roll.lift -> failsafe.hold"}]
    said = with_trail(runner.failed, runner, events)
    assert said.startswith(runner.failed) and "disarmed -> landed" not in said
    assert said.endswith("since it was sent: failsafe: transition_aborted triggered | "
                         "mode: to_roll.lift -> failsafe.hold")
    assert with_trail("", runner, events) == ""
    assert with_trail(runner.failed, runner, []) == runner.failed
