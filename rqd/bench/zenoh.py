"""Zenoh latency on loopback: state publish -> subscriber receive at 100 Hz, and command
round trip through the daemon's API (query -> loop -> reply), median and p99.

``python -m rqd.bench.zenoh`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from typing import Any

from rqd.bench.stats import summarize, table
from rqd.config.zenoh import Zenoh
from rqd.net.api import ZenohApi
from rqd.net.client import Client
from rqd.runtime.procs import free_port

STALL = 0.02


async def _measure(n_state: int, n_cmd: int) -> dict[str, Any]:
    port = free_port()
    z = Zenoh(mode="peer", vehicle_id="bench", listen=(f"tcp/127.0.0.1:{port}",),
              command_rate_limit=100000.0)
    api = ZenohApi(z, ("status",), time.monotonic, max_pending=1000)
    await api.start()
    client = await asyncio.to_thread(Client, z, (f"tcp/127.0.0.1:{port}",))
    lat: list[float] = []
    got = threading.Event()

    def on_state(s: dict[str, Any]) -> None:
        lat.append(time.monotonic() - s["sent"])
        if len(lat) >= n_state:
            got.set()

    client.on_state(on_state)
    await asyncio.sleep(0.5)
    t = time.monotonic()
    for _ in range(n_state):
        t += 0.01
        await asyncio.sleep(max(0.0, t - time.monotonic()))
        api.publish_state({"sent": time.monotonic(), "pad": "x" * 600})
    await asyncio.to_thread(got.wait, 5.0)

    stop = asyncio.Event()

    async def serve() -> None:
        while not stop.is_set():
            for r in api.take_commands():
                r.reply({"ok": True})
            await asyncio.sleep(0.0005)

    task = asyncio.create_task(serve())

    def commands() -> list[float]:
        out = []
        for _ in range(n_cmd):
            t0 = time.monotonic()
            client.command("status", timeout=2.0)
            out.append(time.monotonic() - t0)
        return out

    rtt = await asyncio.to_thread(commands)
    stop.set()
    await task
    client.close()
    await api.close()
    return {"state_latency_us": summarize(lat, STALL).as_dict(1e6),
            "command_rtt_us": summarize(rtt, STALL).as_dict(1e6),
            "state_received": len(lat), "state_sent": n_state}


def run(quick: bool = False) -> dict[str, Any]:
    """Latency figures in microseconds."""
    return asyncio.run(_measure(200 if quick else 1000, 100 if quick else 500))


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["what", "n", "median us", "p99 us", "stalls"]]
    for k in ("state_latency_us", "command_rtt_us"):
        s = res[k]
        rows.append([k.removesuffix("_us"), str(s["n"]), f"{s['median']:.0f}", f"{s['p99']:.0f}",
                     str(s["stalls"])])
    return "Zenoh on loopback\n" + table(rows)


if __name__ == "__main__":
    print(json.dumps(run(quick=True), indent=1))
