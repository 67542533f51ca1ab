"""The daemon's Zenoh API against a real remote client on loopback."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

from support.zenoh_util import daemon_zenoh, free_port

from rqd.net.api import ZenohApi, error_reply
from rqd.net.client import Client, StateWaiter
from rqd.net.session import build_config, config_dict, mocap_key

VERBS = ("arm", "status", "takeoff")


async def _serve(api: ZenohApi, stop: asyncio.Event, answer: Any) -> None:
    """A stand-in control loop: answers every pending command."""
    while not stop.is_set():
        for req in api.take_commands():
            req.reply(answer(req))
        await asyncio.sleep(0.002)


async def _with_api(port: int, body: Any, answer: Any = None, **zkw: Any) -> tuple[Any, ZenohApi]:
    api = ZenohApi(daemon_zenoh(port, **zkw), VERBS, time.monotonic)
    await api.start()
    stop = asyncio.Event()
    task = asyncio.create_task(_serve(api, stop, answer or (lambda r: {"ok": True,
                                                                        "verb": r.verb,
                                                                        "args": r.payload})))
    try:
        result = await asyncio.to_thread(body, port)
    finally:
        stop.set()
        await task
        await api.close()
    return result, api


def _client(port: int) -> Client:
    z = daemon_zenoh(port)
    return Client(z, connect=(f"tcp/127.0.0.1:{port}",))


def test_config_never_multicast() -> None:
    d = config_dict(daemon_zenoh(7447))
    assert d["scouting/multicast/enabled"] is False
    assert d["scouting/gossip/enabled"] is False
    c = json.loads(build_config(daemon_zenoh(7447)).get_json("scouting/multicast/enabled"))
    assert c is False


async def test_command_round_trip() -> None:
    def body(port: int) -> Any:
        with _client(port) as c:
            return c.command("takeoff", {"altitude": 1.5}), c.is_alive(), c.alive()

    (reply, alive, vids), api = await _with_api(free_port(), body)
    assert reply == {"ok": True, "verb": "takeoff", "args": {"altitude": 1.5}}
    assert alive and vids == ["rq1"]
    assert api.stats.commands == 1


async def test_malformed_and_unknown_are_refused_with_reason() -> None:
    def body(port: int) -> Any:
        with _client(port) as c:
            bad = list(c.session.get("rqd/rq1/cmd/arm", payload=b"{not json", timeout=3))
            unknown = c.command("fly_to_the_moon")
            return json.loads(bad[0].ok.payload.to_bytes()), unknown

    (bad, unknown), api = await _with_api(free_port(), body)
    assert bad["ok"] is False and bad["error"]["code"] == "malformed"
    assert "not JSON" in bad["error"]["message"]
    assert unknown["error"]["code"] == "unknown_verb"
    assert "arm" in unknown["error"]["message"]
    assert api.stats.malformed == 2


async def test_flood_is_refused_not_queued() -> None:
    def body(port: int) -> Any:
        with _client(port) as c:
            return [c.command("status", timeout=3)["ok"] for _ in range(60)]

    oks, api = await _with_api(free_port(), body, command_rate_limit=10.0)
    # burst of 5 (max(5, rate/2)) plus refills at 10/s during the run
    assert 0 < sum(oks) < 60
    assert api.stats.refused_rate == 60 - sum(oks)


async def test_no_reply_when_nobody_answers() -> None:
    port = free_port()
    c = await asyncio.to_thread(_client, port)
    try:
        r = await asyncio.to_thread(c.command, "status", None, timeout=0.3)
    finally:
        c.close()
    assert r["ok"] is False and r["error"]["code"] == "no_reply"


async def test_state_events_and_mocap() -> None:
    port = free_port()
    api = ZenohApi(daemon_zenoh(port), VERBS, time.monotonic)
    await api.start()
    c = await asyncio.to_thread(_client, port)
    try:
        states, events = StateWaiter(), StateWaiter()
        c.on_state(states)
        c.on_event(events)
        await asyncio.sleep(0.3)
        for i in range(5):
            api.publish_state({"t": float(i), "mode": "landed"})
            api.publish_event({"t": float(i), "level": "info", "kind": "test", "message": "m"})
            await asyncio.sleep(0.02)
        got = await asyncio.to_thread(states.wait, lambda s: s["t"] == 4.0, 3.0)
        assert got is not None and got["mode"] == "landed"
        assert await asyncio.to_thread(events.wait, lambda s: s["t"] == 4.0, 3.0) is not None
        c.session.put(mocap_key("rq1"), json.dumps({"t": 1.0, "position": [0, 0, 0],
                                                    "orientation": [1, 0, 0, 0]}))
        for _ in range(100):
            await asyncio.sleep(0.01)
            m = api.take_mocap()
            if m:
                break
        assert m and json.loads(m[0][1])["t"] == 1.0
    finally:
        c.close()
        await api.close()


async def test_pending_refused_on_close() -> None:
    port = free_port()
    api = ZenohApi(daemon_zenoh(port), VERBS, time.monotonic)
    await api.start()
    c = await asyncio.to_thread(_client, port)
    try:
        fut = asyncio.create_task(asyncio.to_thread(c.command, "arm", None, timeout=3))
        for _ in range(200):
            await asyncio.sleep(0.01)
            if api._pending:
                break
        await api.close()
        r = await fut
    finally:
        c.close()
    assert r["error"]["code"] == "shutting_down"


def test_error_reply_shape() -> None:
    assert error_reply("x", "y", mode="landed") == {"ok": False,
                                                    "error": {"code": "x", "message": "y"},
                                                    "mode": "landed"}
