"""Killing a link while the vehicle rolls produces the failsafe the table says, and the way
out works: the daemon with its real drivers (MAVSDK over UDP, python-can over socketcand,
Zenoh) against the fakes, all in this process so the test can pull the plugs."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path
from typing import Any

import pytest

from rqd.config import Config
from rqd.net.client import Client, StateWaiter
from rqd.runtime.clock import MonotonicClock, RelativeClock
from rqd.runtime.daemon import Daemon
from rqd.runtime.hardware import DriverIO
from rqd.runtime.procs import free_port
from rqd.sim.rig import FakeHardware
from rqd.sim.scenario import Start

pytestmark = pytest.mark.realtime


def _config(base: Config, tmp: Path) -> Config:
    fc, servo, zp = free_port(socket.SOCK_DGRAM), free_port(), free_port()
    d = base.model_dump(mode="json", exclude_none=True)
    d["links"]["fc"]["url"] = f"udpout://127.0.0.1:{fc}"
    d["links"]["servo"].update(interface="socketcand", host="127.0.0.1", port=servo)
    d["fakes"].update(fc_port=fc, servo_port=servo)
    d["zenoh"].update(listen=[f"tcp/127.0.0.1:{zp}"], connect=[])
    d["logging"].update(enabled=False, directory=str(tmp))
    return Config.model_validate(d)


async def _until(states: StateWaiter, pred: Any, timeout: float) -> dict[str, Any]:
    s = await asyncio.to_thread(states.wait, pred, timeout)
    assert s is not None, (states.latest or {}).get("mode")
    return s


@pytest.mark.slow
async def test_unplugging_links_while_rolling(sim_config: Config, tmp_path: Path) -> None:
    cfg = _config(sim_config, tmp_path)
    hw = FakeHardware(cfg, start=Start(posture="flat"))
    hw.start_all()
    clock = RelativeClock(MonotonicClock())
    d = Daemon(cfg, DriverIO(cfg, clock.now), clock=clock)
    task = asyncio.create_task(d.run())
    client = None
    try:
        for _ in range(300):
            await asyncio.sleep(0.02)
            if d.api is not None and d.api.session is not None:
                break
        client = await asyncio.to_thread(Client, cfg.zenoh, tuple(cfg.zenoh.listen))
        states, events = StateWaiter(), []
        client.on_state(states)
        client.on_event(events.append)

        async def cmd(verb: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
            assert client is not None
            return await asyncio.to_thread(client.command, verb, args, timeout=5)

        await _until(states, lambda s: s["health"]["fc"]["ok"] and s["health"]["servo"]["ok"]
                     and s.get("battery"), 30)
        assert (await cmd("arm"))["ok"]
        await _until(states, lambda s: s["mode"] == "landed", 10)
        assert (await cmd("transition", {"to": "rolling"}))["ok"]
        await _until(states, lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 15)
        r = await cmd("roll", {"path": {"kind": "circle", "radius": 0.25, "clockwise": False,
                                        "speed": 0.15}})
        assert r["ok"], r
        await _until(states, lambda s: s["substate"] == "tracking", 5)
        await asyncio.sleep(1.0)

        # the servo goes silent: servo_link_lost -> hold, rotors stop
        hw.can_server.device_host.faults.silent = True
        s = await _until(states, lambda s: s["mode"] == "failsafe", 3)
        assert "servo_link_lost" in s["failsafes"]
        assert s["wheel"]["command"] == "hold"
        assert all(r["thrust"] in (0.0, None) for r in s["rotors"])
        refused = await cmd("roll", {"path": {"kind": "line", "from": [0, 0], "to": [1, 0],
                                              "speed": 0.1}})
        assert refused["ok"] is False and "servo link lost" in refused["error"]["message"]
        # plugged back in: the failsafe clears; `stop` is the documented way out of the hold
        hw.can_server.device_host.faults.silent = False
        await _until(states, lambda s: "servo_link_lost" not in s["failsafes"], 10)
        out = await cmd("stop")
        assert out["ok"], out
        await _until(states, lambda s: s["mode"] == "rolling", 5)

        # the flight controller goes silent while rolling: fc_link_lost -> hold
        hw.udp.faults.silent = True
        s = await _until(states, lambda s: "fc_link_lost" in s["failsafes"], 6)
        assert s["mode"] == "failsafe"
        hw.udp.faults.silent = False
        await _until(states, lambda s: "fc_link_lost" not in s["failsafes"], 15)
        kinds = {(e.get("failsafe"), e.get("what")) for e in events if e["kind"] == "failsafe"}
        assert ("servo_link_lost", "triggered") in kinds and ("fc_link_lost", "triggered") in kinds
        assert ("servo_link_lost", "cleared") in kinds
    finally:
        if client is not None:
            client.close()
        d.supervisor.stop("test over")
        await asyncio.wait_for(task, 20)
        hw.stop_all()
