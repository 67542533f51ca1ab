"""The whole stack on the flight controller's firmware (marker ``sitl``, with ``$RQD_SITL``):
ArduCopter SITL flying rqd's plant (:mod:`rqd.drivers.fake.sitl`) under ``rqd run``.

* A disarmed vehicle with ``rqd run`` up does not move for 60 s of SITL's (simulated) time,
  and does not move after ``rqd run`` is SIGKILLed; arming spins nothing until a command asks
  (``transition``), and then the rotors do spin (the watch sees them).

The hybrid mission on SITL (``rqd sim --fc sitl --scenario hybrid``) has no test yet: it
does not pass while the daemon runs on the wall clock and lock-stepped SITL runs slower
(README, *Flying against ArduPilot SITL*).
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.sitl_fc import sitl_binary

from rqd.config import Config, load_config, parse_config
from rqd.drivers.fake.plant import Plant
from rqd.net.client import Client, StateWaiter
from rqd.runtime.procs import free_port, spawn, stop
from rqd.sim.fast import links_ready
from rqd.sim.realtime import write_run_config
from rqd.sim.rig import FakeHardware
from rqd.sim.scenario import Start

pytestmark = [pytest.mark.sitl, pytest.mark.realtime, pytest.mark.slow]

SPEEDUP = 4.0
"""SITL's cap on simulated/wall time while nothing is controlled (a vehicle at rest)."""


class Watch:
    """The plant's motion and rotor speeds since :meth:`reset`, read under the bridge's lock."""

    def __init__(self, hw: FakeHardware) -> None:
        self.hw = hw
        self.reset()

    def _read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        p: Plant = self.hw.plant
        with self.hw.runner.lock:
            return (p.position().copy(), p.attitude().copy(), p.rotor_speeds().copy(),
                    float(self.hw.sitl.bridge.sim_t if self.hw.sitl else p.t))

    def reset(self) -> None:
        self.p0, self.q0, _, self.t0 = self._read()
        self.moved = 0.0
        self.turned = 0.0
        self.spun = 0.0

    def sample(self) -> float:
        """Update the maxima; the simulated time now [s]."""
        p, q, w, t = self._read()
        self.moved = max(self.moved, float(np.max(np.abs(p - self.p0))))
        self.turned = max(self.turned, float(np.max(np.abs(q - self.q0))))
        self.spun = max(self.spun, float(np.max(np.abs(w))))
        return t

    def run_for(self, sim_seconds: float, wall_limit: float,
                check: Callable[[], None] = lambda: None) -> float:
        """Sample for ``sim_seconds`` of SITL's time; fail after ``wall_limit`` [s]."""
        t_end = self.sample() + sim_seconds
        end = time.monotonic() + wall_limit
        while (t := self.sample()) < t_end:
            check()
            assert self.hw.error is None, self.hw.error
            assert time.monotonic() < end, (f"SITL reached {t:.1f} of {t_end:.1f} s in "
                                            f"{wall_limit:g} s wall")
            time.sleep(0.01)
        return t


def _config(tmp: Path) -> tuple[Config, Path]:
    base = load_config(Path(__file__).resolve().parent.parent / "configs" / "sim.toml")
    data = base.model_dump(mode="json")
    data["fakes"]["fc"] = "sitl"
    data["fakes"]["sitl"]["speedup"] = SPEEDUP
    cfg = parse_config(data, "test")
    fc_port, servo_port, z_port = free_port(), free_port(), free_port()
    path = write_run_config(cfg, tmp, fc_port, servo_port, z_port)
    return load_config(path), path


def _daemon(path: Path, log: Path) -> subprocess.Popen[str]:
    return spawn(["run", "--config", str(path)], log)


def test_disarmed_nothing_moves_with_rqd_run_up_or_killed_and_arming_spins_nothing(
        tmp_path: Path) -> None:
    sitl_binary()
    cfg, path = _config(tmp_path)
    wall0 = time.monotonic()
    hw = FakeHardware(cfg, start=Start(posture="flat"))
    daemon: subprocess.Popen[str] | None = None
    client: Client | None = None
    try:
        hw.start_all()
        watch = Watch(hw)
        daemon = _daemon(path, tmp_path / "daemon.log")
        client = Client(cfg.zenoh)
        states = StateWaiter()
        was_ready: list[float] = []

        def on_state(s: dict[str, Any]) -> None:
            states(s)
            if links_ready(s) and s["mode"] == "disarmed":
                was_ready.append(float(s["t"]))
        client.on_state(on_state)

        def daemon_alive() -> None:
            assert daemon is not None and daemon.poll() is None, \
                (tmp_path / "daemon.log").read_text()[-3000:]

        # 60 s of simulated time from the daemon's start: links come up, nothing moves
        watch.run_for(60.0, 240.0, daemon_alive)
        # the daemon came up (links, pose) and stayed disarmed; a heartbeat gap of SITL
        # running slow on a loaded host may flap its FC link meanwhile
        assert was_ready, f"daemon never ready: {states.latest}"
        assert states.latest is not None and states.latest["mode"] == "disarmed"
        assert not hw.sitl.bridge.armed                       # type: ignore[union-attr]
        assert (watch.moved, watch.turned, watch.spun) == (0.0, 0.0, 0.0)
        # rqd run SIGKILLed: 20 s more, nothing moves
        daemon.kill()
        daemon.wait(10)
        watch.run_for(20.0, 90.0)
        assert (watch.moved, watch.turned, watch.spun) == (0.0, 0.0, 0.0)
        # a fresh daemon arms: armed and idle, no rotor turns until a command asks
        client.close()
        client = Client(cfg.zenoh)
        states = StateWaiter()       # the first daemon's last state is not the second's
        client.on_state(states)
        daemon = _daemon(path, tmp_path / "daemon2.log")
        ready = states.wait(lambda s: links_ready(s) and s["mode"] == "disarmed", 120.0)
        assert ready is not None, f"second daemon not ready: {states.latest}"
        # on a loaded host SITL runs slower than real time and MAVSDK's link may flap
        # (SITL's 1 Hz heartbeat vs its 3 s of wall time): an operator arms again then
        for _ in range(4):
            states.wait(links_ready, 60.0)
            reply = client.command("arm", timeout=15.0)
            if reply.get("ok"):
                break
        assert reply.get("ok"), reply
        assert states.wait(lambda s: s["mode"] == "landed", 20.0) is not None, states.latest
        assert hw.sitl.bridge.armed                           # type: ignore[union-attr]
        watch.run_for(10.0, 60.0, daemon_alive)
        assert (watch.moved, watch.turned, watch.spun) == (0.0, 0.0, 0.0), \
            "armed, no command: something moved"
        # the command asks: the rotors spin (the watch sees them), then disarm
        reply = client.command("transition", {"to": "rolling"}, timeout=10.0)
        assert reply.get("ok"), reply
        end = time.monotonic() + 30.0
        while watch.spun == 0.0 and time.monotonic() < end:
            watch.sample()
            time.sleep(0.01)
        assert watch.spun > 0.0, "the transition spun no rotor"
        client.command("disarm", {"force": True}, timeout=10.0)
        print(f"\nSITL disarmed/kill/arm test: {time.monotonic() - wall0:.1f} s wall, "
              f"SITL at {hw.sitl.bridge.speed()[0]:.1f} s simulated")  # type: ignore[union-attr]
    finally:
        if client is not None:
            client.close()
        stop(daemon)
        hw.stop_all()
