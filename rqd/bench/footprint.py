"""Footprint of the daemon: start-up time to READY and resident memory after start-up and
after a while, running ``rqd run`` against ``rqd fakes`` on free loopback ports.

``python -m rqd.bench.footprint`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from rqd.bench.stats import table
from rqd.config import bundled_config_dir, load_config
from rqd.runtime.procs import rss_mib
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
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        fakes = subprocess.Popen([sys.executable, "-m", "rqd", "fakes", "--config", str(conf)],
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                 env=env)
        daemon = None
        try:
            assert fakes.stdout is not None
            fakes.stdout.readline()
            t0 = time.monotonic()
            daemon = subprocess.Popen([sys.executable, "-m", "rqd", "run", "--config",
                                       str(conf)], stderr=subprocess.PIPE, text=True, env=env)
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
            for p in (daemon, fakes):
                if p is not None and p.poll() is None:
                    p.send_signal(signal.SIGTERM)
                    try:
                        p.wait(15)
                    except subprocess.TimeoutExpired:
                        p.kill()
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
