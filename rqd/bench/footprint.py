"""Footprint of the daemon: start-up time to READY and resident memory after start-up and
after a while, running ``rqd run`` against ``rqd fakes`` on free loopback ports.

``python -m rqd.bench.footprint`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from rqd.bench.stats import table
from rqd.config import bundled_config_dir, load_config
from rqd.runtime.procs import first_line, rss_mib, spawn, stop_all
from rqd.sim.realtime import choose_ports, write_run_config

HOLD_S = 600.0
"""How long the daemon runs before its second RSS reading [s] (``rqd bench footprint``)."""
HOLD_IN_ALL_S = 60.0
"""The hold when every section runs (``rqd bench``), so the whole run stays under 10 minutes;
name the section for the 10-minute figure, and see ``rqd bench soak`` for 30 minutes."""


def run(quick: bool = False, hold: float | None = None) -> dict[str, Any]:
    """Start-up to READY [s] and RSS [MiB] at READY and after ``hold`` seconds (default
    HOLD_S; 20 s quick)."""
    hold = hold if hold is not None else (20.0 if quick else HOLD_S)
    cfg = load_config(bundled_config_dir() / "sim.toml")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        fc, servo, z = choose_ports(cfg, free=True)
        conf = write_run_config(cfg, out, fc, servo, z)
        fakes = spawn(["fakes", "--config", str(conf)], subprocess.DEVNULL)
        daemon = None
        try:
            first_line(fakes, 30.0)
            t0 = time.monotonic()
            daemon = spawn(["run", "--config", str(conf)], subprocess.PIPE)
            ready = None
            assert daemon.stderr is not None
            for line in daemon.stderr:
                if "READY" in line:
                    ready = time.monotonic() - t0
                    break
                if time.monotonic() - t0 > 60:
                    break
            rss0 = rss_mib(daemon.pid)
            time.sleep(hold)
            rss1 = rss_mib(daemon.pid)
        finally:
            stop_all([p for p in (daemon, fakes) if p is not None], 15.0)
    return {"startup_to_ready_s": ready, "rss_at_ready_mib": rss0,
            "rss_after_mib": rss1, "after_s": hold}


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["what", "value"],
            ["start-up to READY", f"{res['startup_to_ready_s']:.2f} s"
             if res["startup_to_ready_s"] is not None else "never"],
            ["RSS at READY", f"{res['rss_at_ready_mib']:.0f} MiB"],
            [f"RSS after {res['after_s']:.0f} s", f"{res['rss_after_mib']:.0f} MiB"]]
    return "Daemon footprint\n" + table(rows)


if __name__ == "__main__":
    print(render(run(quick=True)))
