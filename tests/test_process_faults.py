"""The daemon process dying: SIGKILL mid-roll (the servo's comm-loss protection and the rotors'
actuator timeout stop the vehicle; the flight log is readable up to about a second before the
kill; a restart comes up safe, not where it left off) and SIGTERM (a clean stop)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from test_link_faults import _config

from rqd.config import Config
from rqd.drivers.fake.servo import Mode as ServoMode
from rqd.net.client import Client, StateWaiter
from rqd.runtime.procs import spawn, stop_all
from rqd.runtime.recorder import read_log
from rqd.sim.realtime import write_run_config
from rqd.sim.rig import FakeHardware
from rqd.sim.scenario import Start

pytestmark = pytest.mark.realtime


def _spawn(conf: Path, log: Path, err: Path) -> subprocess.Popen[str]:
    return spawn(["run", "--config", str(conf), "--log", str(log)], err)


def _wait(states: StateWaiter, pred: Any, timeout: float) -> dict[str, Any]:
    s = states.wait(pred, timeout)
    assert s is not None, (states.latest or {}).get("mode")
    return s


@pytest.mark.slow
def test_sigkill_mid_roll_then_restart_then_sigterm(sim_config: Config, tmp_path: Path) -> None:
    cfg = _config(sim_config, tmp_path)
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"enabled": True})})
    conf = write_run_config(cfg, tmp_path, int(cfg.links.fc.url.rsplit(":", 1)[1]),
                            cfg.links.servo.port,
                            int(cfg.zenoh.listen[0].rsplit(":", 1)[1]))
    hw = FakeHardware(cfg, start=Start(posture="flat"))
    hw.start_all()
    procs: list[subprocess.Popen[str]] = []
    client = None
    try:
        d = _spawn(conf, tmp_path / "run1.mcap", tmp_path / "run1.err")
        procs.append(d)
        client = Client(cfg.zenoh, connect=tuple(cfg.zenoh.listen))
        states = StateWaiter()
        client.on_state(states)
        _wait(states, lambda s: s["health"]["fc"]["ok"] and s["health"]["servo"]["ok"]
              and s.get("battery") and s.get("theta") is not None, 40)  # arm needs theta
        r = client.command("arm", timeout=5)
        assert r["ok"], r
        _wait(states, lambda s: s["mode"] == "landed", 10)
        assert client.command("transition", {"to": "rolling"}, timeout=5)["ok"]
        _wait(states, lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 15)
        assert client.command("roll", {"path": {"kind": "circle", "radius": 0.25,
                                                "clockwise": False, "speed": 0.18}},
                              timeout=5)["ok"]
        _wait(states, lambda s: s["substate"] == "tracking", 5)
        time.sleep(2.5)
        assert abs(hw.plant.wheel_rate()) > 0.5  # rolling at about 1 rad/s
        t_kill = time.monotonic()
        os.kill(d.pid, signal.SIGKILL)
        d.wait(10)
        # the motor brakes by itself after comm_loss_timeout_ms; rotors stop by actuator_timeout
        stopped_at = None
        rotors_at = None
        while time.monotonic() - t_kill < 5.0:
            with hw.runner.lock:
                w = abs(hw.plant.wheel_rate())
                r = float(max(abs(x) for x in hw.plant.rotor_speeds()))
            if stopped_at is None and w < 0.05:
                stopped_at = time.monotonic() - t_kill
            if rotors_at is None and r < 1.0:
                rotors_at = time.monotonic() - t_kill
            if stopped_at is not None and rotors_at is not None:
                break
            time.sleep(0.01)
        assert stopped_at is not None and stopped_at < 0.3 + 1.0, stopped_at
        assert rotors_at is not None and rotors_at < 0.25 + 0.5, rotors_at
        assert hw.servo.mode in (ServoMode.BRAKE, ServoMode.OFF)
        # the log of the killed run: readable, and it reaches to within about 1 s of the kill
        msgs = [m for m in read_log(tmp_path / "run1.mcap") if m.topic == "/state"]
        assert msgs and msgs[-1].data["mode"] == "rolling"
        # it rolled ~2.5 s before the kill: at most about a second of it may be lost
        live = [m.data["t"] for m in msgs if m.data["substate"] == "tracking"]
        assert live and live[-1] - live[0] > 1.5, "lost more than ~1 s before the kill"

        # restart: comes up safe, never resuming the roll
        d2 = _spawn(conf, tmp_path / "run2.mcap", tmp_path / "run2.err")
        procs.append(d2)
        states2 = StateWaiter()
        client.on_state(states2)
        s = _wait(states2, lambda s: s["health"]["fc"]["ok"] and s["health"]["servo"]["ok"]
                  and s["loop"]["ticks"] > 20, 40)
        assert s["substate"] != "tracking"
        assert s["mode"] in ("disarmed", "landed", "rolling", "failsafe")
        assert s["wheel"]["command"] in ("off", "hold")
        # SIGTERM: a clean stop, exit 0, motor output off, log finished with its index
        d2.send_signal(signal.SIGTERM)
        assert d2.wait(20) == 0
        time.sleep(0.2)
        assert hw.servo.mode in (ServoMode.OFF, ServoMode.BRAKE)
        with open(tmp_path / "run2.mcap", "rb") as f:
            assert make_reader(f).get_summary() is not None
    finally:
        if client is not None:
            client.close()
        stop_all(procs, 5.0)
        hw.stop_all()
