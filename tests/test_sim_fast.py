"""The whole stack in virtual time: the hybrid mission flies end to end, and scenarios load
with clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import pytest

from rqd.cli import main
from rqd.config import Config, ConfigError
from rqd.runtime.recorder import read_log
from rqd.sim.fast import run_fast
from rqd.sim.scenario import ScriptRunner, list_scenarios, load_scenario


@pytest.mark.sim
@pytest.mark.slow
def test_hybrid_mission_passes(sim_config: Config, tmp_path: Path) -> None:
    sc = load_scenario("hybrid")
    r = run_fast(sim_config, sc, tmp_path)
    assert r.passed, (r.failure, r.criteria)
    f = r.figures
    assert f["steps_completed_fraction"] == 1.0
    assert f["transitions"] == 3
    assert f["transition_overshoot_deg"] <= 3.0
    assert f["touchdown_rate"] is not None and f["touchdown_rate"] <= 0.5
    assert f["pivot_violations"] == 0 and f["tip_overs"] == 0 and f["failsafes"] == 0
    assert f["roll_rms_error_cm"] < 1.0
    assert 0.9 < f["max_altitude_m"] < 1.15
    # rolling costs a small fraction of flying (the paper: about 1/40)
    assert f["rolling_power_w"] * 10 < f["flight_power_w"]
    modes = {m.data["mode"] for m in read_log(tmp_path / "log.mcap") if m.topic == "/state"}
    assert {"landed", "transitioning", "rolling", "taking_off", "flying", "landing",
            "disarmed"} <= modes


def test_scenarios_listed_and_valid() -> None:
    names = list_scenarios()
    assert "hybrid" in names
    for n in names:
        assert load_scenario(n).steps


def test_bad_scenario_names_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no scenario 'nope'"):
        load_scenario("nope")
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\n[[steps]]\nverb = "arm"\nwait = { timeout = -1 }\n')
    with pytest.raises(ConfigError) as e:
        load_scenario(str(p))
    assert any("steps.0.wait.timeout" in str(x) for x in e.value.problems)
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="line 1"):
        load_scenario(str(p))


def test_runner_refusal_fails_the_step() -> None:
    sc = load_scenario("hybrid")
    r = ScriptRunner(sc)
    step = r.poll(0.0, {"mode": "disarmed"})
    assert step is not None and step.verb == "arm"
    r.on_reply(0.1, {"ok": False, "error": {"code": "refused", "message": "not flat"}})
    assert r.failed and "not flat" in r.failed and r.finished


def test_runner_wait_timeout() -> None:
    sc = load_scenario("hybrid")
    r = ScriptRunner(sc)
    r.poll(0.0, None)
    r.on_reply(0.0, {"ok": True})
    assert r.poll(1.0, {"mode": "disarmed", "substate": ""}) is None and not r.failed
    assert r.poll(11.0, {"mode": "disarmed", "substate": ""}) is None
    assert "waited 10 s for mode=landed" in r.failed


def test_cli_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--list"]) == 0
    assert "hybrid" in capsys.readouterr().out


@pytest.mark.sim
def test_state_message_has_the_contract_fields(sim_config: Config) -> None:
    """interfaces.md: every state field, rotors with thrust and dshot while rqd commands them."""
    sc = load_scenario("smoke")
    seen: list[dict[str, object]] = []
    run_fast(sim_config, sc, progress=lambda t, s: seen.append(s))
    keys = {"t", "mode", "substate", "position", "velocity", "attitude", "wheel", "rotors",
            "battery", "energy", "health", "loop"}
    assert all(keys <= set(s) for s in seen)
    rolling = [s for s in seen if s["mode"] == "transitioning"]
    assert rolling and all(set(r) >= {"thrust", "dshot"} for r in rolling[-1]["rotors"])  # type: ignore[union-attr]
    assert any(r["dshot"] for s in rolling for r in s["rotors"])  # type: ignore[union-attr,index]
    last = seen[-1]
    assert set(last["wheel"]) >= {"omega", "torque"}  # type: ignore[arg-type]
    assert set(last["battery"]) >= {"voltage", "current", "consumed_mah", "remaining"}  # type: ignore[arg-type]
    assert set(last["energy"]) >= {"joules", "metres", "j_per_m", "watts"}  # type: ignore[arg-type]
    assert set(last["loop"]) >= {"period_s", "late_p99_s", "missed"}  # type: ignore[arg-type]
    assert all(set(h) >= {"ok", "age_s"} for h in last["health"].values())  # type: ignore[union-attr]


@pytest.mark.sim
def test_virtual_time_lifts_the_solvers_wall_clock_limit(sim_config: Config) -> None:
    """A loaded host must not cut an MPC solve short in virtual time (the same seeds give
    the same run anywhere): the fast sim and the fault harness run with the limit lifted;
    the daemon's config keeps its real-time guard."""
    from support.fault_harness import FaultSim

    from rqd.sim.fast import FastVehicle
    from rqd.sim.scenario import load_scenario
    from rqd.sim.virtual import VIRTUAL_SOLVE_LIMIT

    assert sim_config.controllers.mpc.time_limit < VIRTUAL_SOLVE_LIMIT
    v = FastVehicle(sim_config, load_scenario("smoke"))
    assert v.cfg.controllers.mpc.time_limit == VIRTUAL_SOLVE_LIMIT
    assert v.shell.tick.cfg.controllers.mpc.time_limit == VIRTUAL_SOLVE_LIMIT
    assert FaultSim(sim_config).tick.cfg.controllers.mpc.time_limit == VIRTUAL_SOLVE_LIMIT
    assert v.cfg.controllers.mpc.max_iter == sim_config.controllers.mpc.max_iter
