"""The daemon's shell: clocked loop, Zenoh commands in and replies out, state published,
READY and WATCHDOG to systemd, a failing tick made safe. The vehicle is a small stand-in IO."""

from __future__ import annotations

import asyncio
import socket
import threading
from pathlib import Path
from typing import Any

import pytest
from support.zenoh_util import daemon_zenoh, free_port

from rqd.config import Config
from rqd.net.client import Client, StateWaiter
from rqd.pipeline.ports import (
    Actuation,
    AttitudeSample,
    BatterySample,
    LinkHealth,
    PoseSample,
    Snapshot,
    WheelSample,
)
from rqd.runtime.clock import MonotonicClock, RelativeClock
from rqd.runtime.daemon import Daemon
from rqd.runtime.recorder import read_log
from rqd.runtime.sdnotify import Notifier


class StandInIO:
    """Lies flat, links up; arms when told to; records what it was asked to do."""

    def __init__(self) -> None:
        self.armed = False
        self.applied: list[Actuation] = []
        self.started = self.stopped = False
        self.fail_snapshot = False

    async def start(self) -> None:
        self.started = True

    async def stop(self) -> None:
        self.stopped = True

    def ready(self) -> bool:
        return True

    def snapshot(self, now: float) -> Snapshot:
        if self.fail_snapshot:
            raise RuntimeError("snapshot exploded")
        ok = LinkHealth("ok", 0.01)
        return Snapshot(t=now, fc=ok, servo=ok, rotors=ok, armed=self.armed, fc_mode="STABILIZE",
                        landed="on_ground",
                        pose=PoseSample(now, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                        attitude=AttitudeSample(now, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                        wheel=WheelSample(now, 0.0, 0.0), battery=BatterySample(now, 16.4,
                                                                                1.0, 10.0, 0.95))

    def apply(self, act: Actuation, heading: float, now: float) -> None:
        self.applied.append(act)
        for a in act.flight_actions:
            if a.kind == "arm":
                self.armed = True
            elif a.kind == "disarm":
                self.armed = False
        if act.disarm is not None:
            self.armed = False

    def take_errors(self) -> list[str]:
        return []

    def external_pose(self, sample: Any, now: float) -> None:
        return None


def _cfg(sim_config: Config, port: int, tmp: Path) -> Config:
    return sim_config.model_copy(update={
        "zenoh": daemon_zenoh(port),
        "logging": replace_model(sim_config.logging, directory=tmp)})


def replace_model(m: Any, **kw: Any) -> Any:
    return m.model_copy(update=kw)


@pytest.mark.realtime
async def test_commands_state_and_systemd(sim_config: Config, tmp_path: Path) -> None:
    port = free_port()
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.05)
    # drain the notify socket all along, as systemd does (a datagram queue holds only ~10)
    msgs: list[str] = []
    draining = threading.Event()

    def drain() -> None:
        while not draining.is_set():
            try:
                msgs.append(srv.recv(4096).decode())
            except (TimeoutError, OSError):
                continue

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    io = StandInIO()
    d = Daemon(_cfg(sim_config, port, tmp_path), io, clock=RelativeClock(MonotonicClock()),
               log_path=tmp_path / "log.mcap",
               notifier=Notifier(env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "300000"}))
    task = asyncio.create_task(d.run())
    client = None
    try:
        for _ in range(200):
            await asyncio.sleep(0.01)
            if d.api is not None and d.api.session is not None:
                break
        client = await asyncio.to_thread(Client, daemon_zenoh(port),
                                         (f"tcp/127.0.0.1:{port}",))
        states = StateWaiter()
        client.on_state(states)
        r = await asyncio.to_thread(client.command, "arm", None, timeout=5)
        assert r["ok"] is True, r
        assert io.armed
        st = await asyncio.to_thread(states.wait, lambda s: s["mode"] == "landed", 5)
        assert st is not None and st["armed"] is True
        assert st["health"]["fc"]["ok"] and st["loop"]["ticks"] > 0
        # the process's own figures: this test process's memory, within reason
        assert 20 < st["process"]["rss_mib"] < 4096 and st["process"]["py_blocks"] > 10_000
        bad = await asyncio.to_thread(client.command, "takeoff", {"altitude": -3}, timeout=5)
        assert bad["ok"] is False and bad["error"]["code"] == "invalid"
        assert "altitude" in bad["error"]["message"]
        refused = await asyncio.to_thread(client.command, "roll",
                                          {"path": {"kind": "circle", "radius": 0.3,
                                                    "clockwise": True, "speed": 0.1}}, timeout=5)
        assert refused["ok"] is False and refused["error"]["code"] == "refused"
        status = await asyncio.to_thread(client.command, "status", None, timeout=5)
        assert status["ok"] is True and status["mode"] == "landed"
        await asyncio.sleep(0.5)
        assert any(m.startswith("READY=1") for m in msgs)
        assert "WATCHDOG=1" in msgs
        assert any(m.startswith("STATUS=mode landed") for m in msgs)
    finally:
        if client is not None:
            client.close()
        d.supervisor.stop("test over")
        reason = await asyncio.wait_for(task, 10)
        draining.set()
        reader.join(2)
        srv.close()
    assert reason == "test over"
    assert io.stopped
    topics = {m.topic for m in read_log(tmp_path / "log.mcap")}
    assert {"/state", "/request", "/event", "/pose", "/command"} <= topics


async def test_tick_failure_makes_safe(sim_config: Config, tmp_path: Path) -> None:
    io = StandInIO()
    d = Daemon(_cfg(sim_config, free_port(), tmp_path), io, api_enabled=False)
    d.cfg = d.cfg.model_copy(update={"logging": replace_model(d.cfg.logging, enabled=False)})
    await d.start()
    try:
        assert d.step(d.clock.now()) is not None
        d.tick.step = lambda *a, **k: (_ for _ in ()).throw(ValueError("boom"))  # type: ignore[method-assign]
        assert d.step(d.clock.now()) is None
        assert d.stats.tick_errors == 1 and "boom" in d.stats.last_error
        last = io.applied[-1]
        assert last.wheel == "hold" and last.rotors == (0.0, 0.0, 0.0, 0.0)
    finally:
        await d.stop()


def test_safe_actuation_is_safe() -> None:
    from rqd.runtime.shell import SAFE
    assert SAFE.wheel == "hold" and SAFE.rotors == (0.0, 0.0, 0.0, 0.0)
    assert SAFE.setpoint is None and not SAFE.flight_actions and SAFE.disarm is None
