"""Scenario reports: ``report.json``, the terminal summary table, the paper's Table 1 beside
ours (experiment 6) and the one table of ``rqd sim --scenario all``."""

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


def energy_table(result: Any, voltage: float | None = None) -> list[dict[str, Any]]:
    """The paper's Table 1 rows (a scenario's ``paper.table1``) with ours appended: time
    [min], distance [m], charge at the paper's pack voltage [mAh], W/kg, J/(m kg)."""
    paper = getattr(result, "paper", None) or {}
    rows = [dict(r, source="paper") for r in paper.get("table1", [])]
    if not rows:
        return []
    v = voltage or float(paper.get("voltage", 14.8))
    f = result.figures
    # both rows are calibrated against the paper's (rotor idle power, the manual profile):
    # consistency with that calibration, not predictions (exp6's criteria notes say which)
    for run, key in (("ours: rolling (calibrated)", "rolling"),
                     ("ours: flying (calibrated)", "flight")):
        w, secs = f.get(f"{key}_power_w"), f.get(f"{key}_seconds")
        if not isinstance(w, int | float) or not secs:
            continue
        rows.append({"run": run, "source": "rqd", "time_min": secs / 60,
                     "distance_m": f.get(f"{key}_distance_m"),
                     "charge_mah": w * secs / v / 3.6,
                     "w_per_kg": f.get(f"{key}_w_per_kg"),
                     "j_per_m_kg": f.get(f"{key}_j_per_m_kg")})
    return rows


def energy_table_text(rows: list[dict[str, Any]]) -> str:
    """Table 1 as text."""
    out = [["run", "time [min]", "distance [m]", "charge [mAh]", "W/kg", "J/(m kg)"]]
    for r in rows:
        out.append([str(r["run"]), _fmt(r.get("time_min")), _fmt(r.get("distance_m")),
                    _fmt(r.get("charge_mah")), _fmt(r.get("w_per_kg")),
                    _fmt(r.get("j_per_m_kg"))])
    return "Table 1 (per kg of vehicle), the paper's rows and ours:\n" + table(out)


def report_dict(result: Any, mode: str, config_path: str, seed: int,
                experiment: str = "", description: str = "") -> dict[str, Any]:
    """Everything a run measured, with the paper's figures beside ours."""
    return {
        "rqd": __version__,
        "scenario": result.scenario,
        "experiment": experiment,
        "description": description,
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
        "energy_table": energy_table(result),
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


def _verdict(c: dict[str, Any]) -> str:
    if c["op"] == "report":
        return "info" if c["pass"] else "FAIL"
    if not c.get("gate", True):
        return "info" + (" (met)" if c.get("met") else "")
    return "PASS" if c["pass"] else "FAIL"


def _aim(c: dict[str, Any]) -> str:
    if c.get("aim") is None:
        return ""
    return f"{c['op']} {_fmt(c['aim'])}: {'met' if c.get('aim_met') else 'not met'}"


def _criteria_rows(rep: dict[str, Any], prefix: list[str] | None = None) -> list[list[str]]:
    rows = []
    for c in rep["criteria"]:
        target = "reported" if c["op"] == "report" else f"{c['op']} {_fmt(c['value'])}"
        rows.append([*(prefix or []), c["label"], _fmt(c.get("paper")), target,
                     _fmt(c.get("measured")), _aim(c), _verdict(c)])
        prefix = ["", ""] if prefix else prefix
    return rows


def summary_table(rep: dict[str, Any]) -> str:
    """The criteria as a table: what, paper, target, ours, aim, pass (info: not judged)."""
    rows = [["criterion", "paper", "target", "ours", "aim", "pass"], *_criteria_rows(rep)]
    head = (f"scenario {rep['scenario']} ({rep['mode']}): "
            f"{'PASSED' if rep['passed'] else 'FAILED'}"
            f"  sim {rep['sim_time_s']:.1f} s in {rep['wall_time_s']:.1f} s"
            f" ({rep['speedup']:.1f}x real time)")
    lines = [head]
    if rep.get("failure"):
        lines.append(f"  why: {rep['failure']}")
    if len(rows) > 1:
        lines.append(table(rows))
    notes = [f"  {c['label']}: {c['note']}" for c in rep["criteria"] if c.get("note")]
    if notes:
        lines.append("notes:")
        lines.extend(notes)
    if rep.get("energy_table"):
        lines.append(energy_table_text(rep["energy_table"]))
    return "\n".join(lines)


def all_table(reps: list[dict[str, Any]]) -> str:
    """One table for several runs: every criterion of every scenario, then the verdicts."""
    rows = [["scenario", "exp", "criterion", "paper", "target", "ours", "aim", "pass"]]
    for r in reps:
        crit = _criteria_rows(r, [r["scenario"], str(r.get("experiment") or "-")])
        if not crit:
            crit = [[r["scenario"], str(r.get("experiment") or "-"), "(no criteria)", "", "",
                     "", "", "PASS" if r["passed"] else "FAIL"]]
        rows += crit
    n_ok = sum(1 for r in reps if r["passed"])
    lines = [table(rows), ""]
    for r in reps:
        why = f"  ({r['failure']})" if r.get("failure") else ""
        lines.append(f"{r['scenario']:<8} {'PASSED' if r['passed'] else 'FAILED'}  "
                     f"sim {r['sim_time_s']:7.1f} s in {r['wall_time_s']:6.1f} s{why}")
    lines.append(f"{n_ok}/{len(reps)} scenarios passed")
    return "\n".join(lines)
