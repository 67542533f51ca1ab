"""Zenoh latency on loopback: state publish -> subscriber receive at 100 Hz, and command
round trip through the daemon's API (query -> loop -> reply), median and p99; over plain TCP
and, side by side, over mutual TLS (jetson.toml's default; certificates made by rqd.net.pki
in a temporary folder).

``python -m rqd.bench.zenoh`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import asyncio
import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from rqd.bench.stats import summarize, table
from rqd.config.zenoh import Tls, Zenoh
from rqd.net.api import ZenohApi
from rqd.net.client import Client
from rqd.runtime.procs import free_port

STALL = 0.02


def _mtls(folder: Path) -> tuple[Tls, Tls]:
    """(vehicle, operator) TLS sections from a fresh CA in ``folder``."""
    from rqd.net.pki import init_ca, issue
    init_ca(folder, days=1)
    v = issue(folder, "bench", "vehicle", sans=("127.0.0.1",), days=1)
    o = issue(folder, "operator", "operator", days=1)
    ca = folder / "ca.pem"
    return (Tls(root_ca_certificate=ca, listen_certificate=v.certificate,
                listen_private_key=v.private_key),
            Tls(root_ca_certificate=ca, connect_certificate=o.certificate,
                connect_private_key=o.private_key))


async def _measure(n_state: int, n_cmd: int, tls: tuple[Tls, Tls] | None = None
                   ) -> dict[str, Any]:
    port = free_port()
    ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    z = Zenoh(mode="peer", vehicle_id="bench", listen=(ep,), command_rate_limit=100000.0,
              tls=tls[0] if tls else None)
    api = ZenohApi(z, ("status",), time.monotonic, max_pending=1000)
    await api.start()
    zc = Zenoh(mode="peer", vehicle_id="bench", connect=(ep,), tls=tls[1] if tls else None)
    client = await asyncio.to_thread(Client, zc, (ep,))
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
    """Latency figures in microseconds (plain TCP at the top level, mutual TLS under
    ``mtls``)."""
    n_state, n_cmd = (200, 100) if quick else (1000, 500)
    res = asyncio.run(_measure(n_state, n_cmd))
    with tempfile.TemporaryDirectory(prefix="rqd-bench-pki-") as d:
        res["mtls"] = asyncio.run(_measure(n_state, n_cmd, _mtls(Path(d) / "pki")))
    return res


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["what", "n", "median us", "p99 us", "stalls"]]
    for link, r in (("tcp", res), ("mtls", res.get("mtls"))):
        if r is None:
            continue
        for k in ("state_latency_us", "command_rtt_us"):
            s = r[k]
            rows.append([f"{k.removesuffix('_us')} ({link})", str(s["n"]), f"{s['median']:.0f}",
                         f"{s['p99']:.0f}", str(s["stalls"])])
    return "Zenoh on loopback\n" + table(rows)


if __name__ == "__main__":
    print(json.dumps(run(quick=True), indent=1))
