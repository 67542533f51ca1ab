"""Authenticated Zenoh: a daemon-side listener with a usrpwd dictionary admits an operator with
the right password and nobody else (the wiring the reliability issue builds on)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from zenoh_util import free_port

from rqd.api import ZenohApi
from rqd.client import Client
from rqd.config.zenoh import UserPassword, Zenoh


def _z(port: int, listen: bool, user: str, pw: str, dictionary: Path | None = None) -> Zenoh:
    ep = (f"tcp/127.0.0.1:{port}",)
    return Zenoh(mode="peer", vehicle_id="rq1", listen=ep if listen else (),
                 connect=() if listen else ep,
                 usrpwd=UserPassword(user=user, password=pw, dictionary_file=dictionary))


async def test_usrpwd_admits_only_known_operators(tmp_path: Path) -> None:
    dic = tmp_path / "users.txt"
    dic.write_text("operator:s3cret\nrq1:vehicle-pw\n")
    port = free_port()
    api = ZenohApi(_z(port, True, "rq1", "vehicle-pw", dic), ("status",), time.monotonic)
    await api.start()
    stop = asyncio.Event()

    async def serve() -> None:
        while not stop.is_set():
            for r in api.take_commands():
                r.reply({"ok": True, "mode": "disarmed"})
            await asyncio.sleep(0.005)

    task = asyncio.create_task(serve())

    def ask(user: str, pw: str) -> dict[str, object]:
        z = _z(port, False, user, pw)
        with Client(z, connect=z.connect) as c:
            time.sleep(0.3)
            return c.command("status", timeout=1.0)

    try:
        good = await asyncio.to_thread(ask, "operator", "s3cret")
        bad = await asyncio.to_thread(ask, "operator", "guess")
        stranger = await asyncio.to_thread(ask, "mallory", "s3cret")
    finally:
        stop.set()
        await task
        await api.close()
    assert good["ok"] is True
    assert bad["ok"] is False and bad["error"]["code"] == "no_reply"  # type: ignore[index]
    assert stranger["ok"] is False
