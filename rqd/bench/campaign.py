"""Campaign throughput: runs per minute per core of ``rqd campaign`` (one run = one
``run_fast`` of a scenario on a plant drawn from the ``default`` profile), measured on CPU
time in this process so that other load on the host does not count.

``python -m rqd.bench.campaign`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import time
from typing import Any

from rqd.bench.stats import table
from rqd.sim.campaign import RunSpec, run_one

SCENARIOS = ("exp2", "exp4", "exp5_1")
QUICK = ("smoke",)


def run(quick: bool = False, runs: int = 2) -> dict[str, Any]:
    """Per scenario: simulated and CPU seconds per run, runs per minute per core."""
    out: dict[str, Any] = {"profile": "default", "scenarios": {}}
    for name in QUICK if quick else SCENARIOS:
        cpu = sim = wall = 0.0
        passed = 0
        for seed in range(runs):
            c0, t0 = time.process_time(), time.perf_counter()
            rec = run_one(RunSpec(name, seed, "default"))
            cpu += time.process_time() - c0
            wall += time.perf_counter() - t0
            sim += rec["sim_time_s"]
            passed += rec["passed"]
        out["scenarios"][name] = {"runs": runs, "passed": passed, "sim_s_per_run": sim / runs,
                                  "cpu_s_per_run": cpu / runs, "wall_s_per_run": wall / runs,
                                  "runs_per_min_per_core": 60.0 * runs / cpu if cpu else 0.0}
    return out


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["scenario", "runs", "sim s/run", "cpu s/run", "runs/min/core"]]
    for k, e in res["scenarios"].items():
        rows.append([k, str(e["runs"]), f"{e['sim_s_per_run']:.1f}", f"{e['cpu_s_per_run']:.2f}",
                     f"{e['runs_per_min_per_core']:.1f}"])
    return f"rqd campaign throughput (profile {res['profile']}, CPU time)\n" + table(rows)


if __name__ == "__main__":
    print(render(run(quick=True)))
