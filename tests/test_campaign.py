"""Robustness campaigns: the statistics, local workers, a Dask LocalCluster on loopback, the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from rqd.cli import main
from rqd.sim.campaign import (
    RunSpec,
    flat_deviations,
    margin,
    replay_command,
    run_campaign,
    run_one,
    specs,
    summarise,
    table,
    wilson,
)


def test_wilson_interval() -> None:
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson(200, 200)
    assert hi == 1.0 and lo == pytest.approx(0.9812, abs=1e-4)  # 200/200 shows >= 98.1 %
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(1 - hi) and lo < 0.5 < hi
    with pytest.raises(ValueError):
        wilson(0, 0)


def test_margin_signs() -> None:
    assert margin({"measured": 0.2, "value": 0.5, "op": "<="}) == pytest.approx(0.3)
    assert margin({"measured": 0.7, "value": 0.5, "op": "<="}) < 0
    assert margin({"measured": -0.5, "value": 0.0, "op": ">="}) < 0
    assert margin({"measured": None, "value": 0.0, "op": ">="}) == -math.inf
    assert margin({"measured": 3.0, "value": 0.0, "op": "report"}) == math.inf


def _rec(seed: int, x: float, ok: bool) -> dict[str, Any]:
    return {"scenario": "exp9", "seed": seed, "profile": "default", "passed": ok,
            "failure": "" if ok else "too fast",
            "criteria": [{"metric": "touchdown_rate", "op": "<=", "value": 0.5, "gate": True,
                          "measured": x, "pass": x <= 0.5}],
            "deviations": {"mass_rel": x / 10}, "sim_time_s": 10.0, "wall_time_s": 1.0,
            "replay": replay_command(RunSpec("exp9", seed, "default"))}


def test_summary_percentiles_and_worst_runs() -> None:
    recs = [_rec(i, 0.3 + 0.001 * i, True) for i in range(99)] + [_rec(99, 0.7, False)]
    s = summarise(recs, "default")["scenarios"]["exp9"]
    assert s["runs"] == 100 and s["passed"] == 99
    lo, hi = s["wilson95"]
    assert lo < 0.99 < hi
    c = s["criteria"]["touchdown_rate"]
    assert c["p50"] == pytest.approx(0.3495, abs=1e-3) and c["max"] == 0.7 and c["fails"] == 1
    assert s["worst"][0]["seed"] == 99 and s["worst"][0]["failed"] == ["touchdown_rate"]
    assert s["worst"][1]["seed"] == 98   # then the tightest passing run
    assert s["worst"][0]["replay"] == ("rqd sim --scenario exp9 --fast --profile default "
                                       "--truth-seed 99")
    txt = table(summarise(recs, "default"))
    assert "99/100 passed" in txt and "--truth-seed 99" in txt


def test_flat_deviations() -> None:
    d = flat_deviations({"k_f_rel": (0.1, 0.2, 0.3, 0.4), "gyro_bias": (1.0, 2.0, 3.0),
                         "floor_compliance": True, "mass_rel": 0.05})
    assert d["k_f_rel[2]"] == 0.3 and d["k_f_rel.mean"] == pytest.approx(0.25)
    assert d["gyro_bias[1]"] == 2.0 and "gyro_bias.mean" not in d
    assert d["floor_compliance"] == 1.0 and d["mass_rel"] == 0.05


def test_specs_share_the_truths_across_scenarios() -> None:
    ss = specs(["exp2", "exp3"], 3, "harsh", seed0=10)
    assert [(s.scenario, s.seed) for s in ss] == [("exp2", 10), ("exp2", 11), ("exp2", 12),
                                                  ("exp3", 10), ("exp3", 11), ("exp3", 12)]
    with pytest.raises(ValueError):
        specs(["exp2"], 0, "default")


def test_a_run_replays_bit_for_bit() -> None:
    a = run_one(RunSpec("smoke", 4, "default"))
    b = run_one(RunSpec("smoke", 4, "default"))
    assert a["criteria"] == b["criteria"] and a["passed"] == b["passed"]
    assert a["deviations"]["mass_rel"] == b["deviations"]["mass_rel"] != 0.0
    assert a["replay"].endswith("--profile default --truth-seed 4")


def test_two_local_workers() -> None:
    todo = specs(["smoke"], 2, "default", seed0=1)
    done: list[dict[str, Any]] = []
    recs = run_campaign(todo, workers=2, progress=done.append)
    assert sorted(r["seed"] for r in recs) == [1, 2] and len(done) == 2
    assert recs == done


def test_dask_local_cluster_on_loopback() -> None:
    """A scheduler on tcp://127.0.0.1 (a free port) and one in-process worker: the campaign
    connects by address, as ``--scheduler tcp://host:8786`` does."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp", host="127.0.0.1", scheduler_port=0,
                                  dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        recs = run_campaign(specs(["smoke"], 1, "default", seed0=1), scheduler=addr)
    local = run_one(RunSpec("smoke", 1, "default"))
    assert len(recs) == 1 and recs[0]["criteria"] == local["criteria"]


def test_cli_writes_campaign_json_and_plots(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "c"
    code = main(["campaign", "--scenario", "smoke", "--runs", "3", "--workers", "1",
                 "--out", str(out), "--quiet"])
    rep = json.loads((out / "campaign.json").read_text())
    s = rep["scenarios"]["smoke"]
    assert code == (0 if s["passed"] == 3 else 1)
    assert rep["profile"] == "default" and len(rep["records"]) == 3
    assert {"p1", "p5", "p50", "p95", "p99"} <= set(s["criteria"]["transition_overshoot_deg"])
    assert any(Path(p).name == "cdf_transition_overshoot_deg.png" for p in rep["plots"])
    assert any(Path(p).name.startswith("scatter_smoke_") for p in rep["plots"])
    assert "smoke:" in capsys.readouterr().out
    assert main(["campaign", "--scenario", "smoke", "--profile", "gentle"]) == 2
    assert main(["campaign", "--scenario", "nosuch", "--runs", "1"]) == 2


def test_bench_campaign_section() -> None:
    from rqd.bench import campaign

    res = campaign.run(quick=True, runs=1)
    e = res["scenarios"]["smoke"]
    assert e["runs"] == 1 and e["cpu_s_per_run"] > 0 and e["runs_per_min_per_core"] > 0
    assert "runs/min/core" in campaign.render(res)


def test_replay_command_reproduces_the_run(tmp_path: Path) -> None:
    """The command a campaign prints for a run gives that run again: same truth, same noise,
    same figures."""
    rec = run_one(RunSpec("smoke", 6, "default"))
    argv = [*rec["replay"].split()[1:], "--quiet", "--out", str(tmp_path)]
    assert argv[:2] == ["sim", "--scenario"]
    main(argv)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["truth"]["profile"] == "default" and rep["truth"]["seed"] == 6
    assert rep["seed"] == 6
    got = {c["metric"]: c["measured"] for c in rep["criteria"]}
    want = {c["metric"]: c["measured"] for c in rec["criteria"]}
    assert got == want
    assert main(["sim", "--scenario", "smoke", "--fast", "--profile", "gentle"]) == 2
