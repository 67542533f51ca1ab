"""Loop timing: lateness of rqd's deadline clock vs a bare ``time.sleep`` loop vs a bare
``asyncio.sleep`` loop, side by side in one run, at 50, 100 and 200 Hz.

``python -m rqd.bench.loop`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from rqd.bench.stats import summarize, table
from rqd.clock import MonotonicClock

STALL = 0.005  # s: lateness counted as a host stall, not in the percentiles


def _bare_sleep(period: float, n: int) -> list[float]:
    out = []
    t = time.monotonic()
    for _ in range(n):
        t += period
        d = t - time.monotonic()
        if d > 0:
            time.sleep(d)
        out.append(time.monotonic() - t)
    return out


async def _asyncio_sleep(period: float, n: int) -> list[float]:
    out = []
    t = time.monotonic()
    for _ in range(n):
        t += period
        await asyncio.sleep(max(0.0, t - time.monotonic()))
        out.append(time.monotonic() - t)
    return out


async def _rqd_clock(period: float, n: int) -> list[float]:
    c = MonotonicClock()
    out = []
    try:
        t = c.now()
        for _ in range(n):
            t += period
            await c.sleep_until(t)
            out.append(c.now() - t)
    finally:
        c.close()
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Lateness figures (microseconds) per rate and mechanism, plus rqd / bare ratios."""
    seconds = 1.0 if quick else 4.0
    res: dict[str, Any] = {"stall_threshold_s": STALL, "mechanism": MonotonicClock().mechanism,
                           "rates": {}}
    for hz in (50, 100, 200):
        n = int(hz * seconds)
        period = 1.0 / hz
        # interleave the three in short rounds so they see the same machine load
        lat: dict[str, list[float]] = {"time.sleep": [], "asyncio.sleep": [], "rqd": []}
        for _ in range(4):
            lat["time.sleep"] += _bare_sleep(period, n // 4)
            lat["asyncio.sleep"] += asyncio.run(_asyncio_sleep(period, n // 4))
            lat["rqd"] += asyncio.run(_rqd_clock(period, n // 4))
        entry: dict[str, Any] = {k: summarize(v, STALL).as_dict(1e6) for k, v in lat.items()}
        for k, v in lat.items():
            entry[k]["missed"] = sum(1 for x in v if x >= period)
        bare = entry["time.sleep"]["median"]
        entry["rqd_over_bare_median"] = entry["rqd"]["median"] / bare if bare > 0 else None
        res["rates"][str(hz)] = entry
    return res


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["rate", "mechanism", "median us", "p99 us", "stalls", "missed"]]
    for hz, e in res["rates"].items():
        for k in ("time.sleep", "asyncio.sleep", "rqd"):
            s = e[k]
            rows.append([f"{hz} Hz", k, f"{s['median']:.1f}", f"{s['p99']:.1f}",
                         str(s["stalls"]), str(s["missed"])])
        rows.append([f"{hz} Hz", "rqd/bare", f"{e['rqd_over_bare_median']:.2f}x", "", "", ""])
    return f"Loop lateness (rqd mechanism: {res['mechanism']})\n" + table(rows)


if __name__ == "__main__":
    print(render(run()))
