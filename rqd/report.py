"""Scenario reports: ``report.json`` and the terminal summary table."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from rqd import __version__
from rqd.bench.stats import table


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x:.4g}"
    return str(x)


def report_dict(result: Any, mode: str, config_path: str, seed: int) -> dict[str, Any]:
    """Everything a run measured, with the paper's figures beside ours."""
    return {
        "rqd": __version__,
        "scenario": result.scenario,
        "mode": mode,
        "passed": result.passed,
        "failure": result.failure,
        "config": config_path,
        "seed": seed,
        "sim_time_s": result.sim_time,
        "wall_time_s": result.wall_time,
        "speedup": result.speedup,
        "criteria": result.criteria,
        "figures": result.figures,
        "steps": result.steps,
        "events": result.events,
    }


def write_report(out: Path, rep: dict[str, Any]) -> Path:
    """Write ``report.json`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    p = out / "report.json"
    p.write_text(json.dumps(rep, indent=1, default=_json_default))
    return p


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    return str(o)


def summary_table(rep: dict[str, Any]) -> str:
    """The criteria as a table: what, paper, target, ours, pass."""
    rows = [["criterion", "paper", "target", "ours", "pass"]]
    for c in rep["criteria"]:
        rows.append([c["label"], _fmt(c.get("paper")), f"{c['op']} {_fmt(c['value'])}",
                     _fmt(c.get("measured")), "PASS" if c["pass"] else "FAIL"])
    head = (f"scenario {rep['scenario']} ({rep['mode']}): "
            f"{'PASSED' if rep['passed'] else 'FAILED'}"
            f"  sim {rep['sim_time_s']:.1f} s in {rep['wall_time_s']:.1f} s"
            f" ({rep['speedup']:.1f}x real time)")
    lines = [head]
    if rep.get("failure"):
        lines.append(f"  why: {rep['failure']}")
    if len(rows) > 1:
        lines.append(table(rows))
    return "\n".join(lines)
