"""Simulation speed: how many times faster than real time ``rqd sim --fast`` runs a long
rolling scenario (the energy run's load: MPC at 50 Hz, plant and fakes at 1 kHz) and the
hybrid mission, with the plant alone beside them for the ratio.

``python -m rqd.bench.sim`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import math
import time
from typing import Any

from rqd.bench.stats import table
from rqd.config import bundled_config_dir, load_config
from rqd.sim.fast import run_fast
from rqd.sim.scenario import Scenario, Step, Wait, load_scenario


def rolling_scenario(seconds: float) -> Scenario:
    """Stand up, then roll the energy run's circle (w_w = 1 rad/s on r = 0.25 m)."""
    base = load_scenario("smoke")
    steps = (
        Step(verb="arm", wait=Wait(mode="landed", timeout=10)),
        Step(verb="transition", args={"to": "rolling"},
             wait=Wait(mode="rolling", substate="holding", timeout=15)),
        Step(verb="roll", args={"path": {"kind": "circle", "radius": 0.25, "clockwise": False,
                                         "speed": 0.18}},
             wait=Wait(seconds=seconds, mode="rolling", timeout=seconds + 10)),
    )
    return base.model_copy(update={"name": "bench-rolling", "steps": steps, "criteria": (),
                                   "time_limit": seconds + 30})


def run(quick: bool = False) -> dict[str, Any]:
    """Speed-ups (simulated seconds per wall second)."""
    cfg = load_config(bundled_config_dir() / "sim.toml")
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"enabled": False})})
    out: dict[str, Any] = {"target_rolling_speedup": 30.0}
    for name, sc in (("rolling", rolling_scenario(20.0 if quick else 120.0)),
                     ("hybrid", load_scenario("hybrid"))):
        c0 = time.process_time()
        t0 = time.perf_counter()
        r = run_fast(cfg, sc)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        # the CPU figure leaves out the host's other processes (a loaded machine's wall time)
        out[name] = {"sim_s": r.sim_time, "wall_s": wall, "speedup": r.sim_time / wall,
                     "cpu_s": cpu, "cpu_speedup": r.sim_time / cpu if cpu > 0 else math.inf,
                     "passed": r.passed or not sc.criteria}
    return out


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["run", "simulated s", "wall s", "speed-up", "cpu s", "speed-up on cpu"]]
    for k in ("rolling", "hybrid"):
        e = res[k]
        rows.append([k, f"{e['sim_s']:.1f}", f"{e['wall_s']:.2f}", f"{e['speedup']:.1f}x",
                     f"{e['cpu_s']:.2f}", f"{e['cpu_speedup']:.1f}x"])
    return (f"rqd sim --fast speed (target rolling >= {res['target_rolling_speedup']:.0f}x)\n"
            + table(rows))


if __name__ == "__main__":
    print(render(run(quick=True)))
