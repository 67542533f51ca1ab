"""The paper's seven experiments end to end on fake hardware, in virtual time (as CI runs
them, exp6 in its short version), with the figures each must reach, the plots, the reports
and the `all` table; the scripted Stabilize pilot and the tunnel corridor on their own; and
one real-time run of experiment 1 with the pilot as a MAVLink ground station over UDP."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.bench.plant import hover_power
from rqd.cli import main
from rqd.cli.sim import scenario_config
from rqd.config import Config, ConfigError
from rqd.controllers.paths import parse_path
from rqd.core.requests import RequestError, parse_request
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.world import tunnel
from rqd.runtime.recorder import read_log
from rqd.sim.fast import SimResult, run_fast
from rqd.sim.pilot import Pilot, PilotObs, PilotSpec, Sine, envelope, tracking_errors
from rqd.sim.plots import write_plots
from rqd.sim.realtime import run_realtime
from rqd.sim.report import all_table, report_dict, summary_table
from rqd.sim.scenario import Scenario, list_scenarios, load_scenario

EXPERIMENTS = ("exp1", "exp2", "exp3", "exp4", "exp5_1", "exp5_2", "exp6", "exp7")
PNG = b"\x89PNG\r\n\x1a\n"


def _run(name: str, out: Path | None = None, **sets: float) -> SimResult:
    sc = load_scenario(name, sets or None)
    cfg, _ = scenario_config(None, sc.config_overrides)
    return run_fast(cfg, sc, out)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SimResult]:
    """Every experiment once, fast (exp6 short), logs in a temporary folder."""
    base = tmp_path_factory.mktemp("runs")
    return {n: _run(n, base / n) for n in EXPERIMENTS}


def test_every_experiment_is_listed_with_criteria() -> None:
    names = list_scenarios()
    for n in EXPERIMENTS:
        assert n in names
        sc = load_scenario(n)
        assert sc.experiment and sc.criteria and sc.description


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_passes_fast(runs: dict[str, SimResult], name: str) -> None:
    r = runs[name]
    assert r.passed, (r.failure, [c for c in r.criteria if not c["pass"]])
    f = r.figures
    assert f["steps_completed_fraction"] == 1.0 and f["failsafes"] == 0
    assert f["collisions"] == 0
    if name == "exp1":
        assert f["pilot_phase"] == "done" and 29.5 <= f["pilot_seconds"] <= 30.5
        assert f["pilot_max_command_rad"] <= 0.3 + 1e-9
        assert f["pilot_max_command_rad"] > 0.2  # the pilot really flew the waveform
        assert f["pilot_roll_max_error_rad"] <= 0.0555
        assert f["pilot_pitch_max_error_rad"] <= 0.0440
        # the error is mostly the response's delay, not its shape
        assert f["pilot_roll_max_error_lag_removed_rad"] < 0.5 * f["pilot_roll_max_error_rad"]
        assert f["max_altitude_m"] > 1.0 and f["manual_flight_power_w"] > 100
        assert len(r.trace["pilot_t"]) > 1000  # 50 Hz for 30 s
    if name in ("exp2", "exp3", "exp7"):
        assert f["transition_overshoot_deg"] <= 3.0
        assert f["pivot_violations"] == 0 and f["tip_overs"] == 0
    if name in ("exp3", "exp7"):
        assert f["touchdown_rate"] is not None and f["touchdown_rate"] <= 0.5
    if name == "exp4":
        assert f["corridor_passed"] == 1.0
        assert f["min_wall_clearance_cm"] > 0.5
        assert max(r.trace["x"]) > 1.2 + 0.18  # out of the far end
    if name in ("exp5_1", "exp5_2"):
        want = 0.25 if name == "exp5_1" else 0.5
        assert f["circle_radius_m"] == pytest.approx(want, abs=1e-3)
        assert f["circle_radial_rms_cm"] <= 1.0 and f["circle_radial_max_cm"] <= 3.0
        assert f["circle_laps"] >= (4.0 if name == "exp5_1" else 2.0)
        assert f["rolling_yaw_jerk_rms"] is not None and f["rolling_yaw_jerk_rms"] >= 0
    if name == "exp6":
        assert f["rolling_seconds"] >= 60
        assert abs(f["rolling_w_per_kg"] / 15.7 - 1) <= 0.10
        assert abs(f["rolling_j_per_m_kg"] / 87.0 - 1) <= 0.10
        assert f["flight_w_per_kg"] > 10 * f["rolling_w_per_kg"]
        assert f["time_ratio_excess"] == pytest.approx(
            f["flight_power_w"] / f["rolling_power_w"] - 1)
        # G3: the scripted pilot flew 45 s hard in Stabilize (full-stick dashes with
        # turn-backs, climbing and diving, at up to 64 deg of lean) -- far over hover, and
        # within 20 % of the paper's W/kg and J/(m kg)
        assert f["pilot_phase"] == "done" and f["pilot_seconds"] >= 44.5
        assert 1.0 < f["pilot_max_command_rad"] <= 1.12 + 1e-9
        assert f["flight_distance_m"] > 60 and f["max_altitude_m"] > 1.6
        hover = hover_power(scenario_config(None, {})[0].vehicle)
        assert f["manual_flight_power_w"] > 1.8 * hover
        assert 526.2 <= f["flight_w_per_kg"] <= 789.4
        assert 263.1 <= f["flight_j_per_m_kg"] <= 394.7
    if name == "exp7":
        assert f["overflight_clearance_m"] >= 0.3 and f["transitions"] == 3


@pytest.mark.sim
@pytest.mark.slow
def test_exp2_trace_goes_fly_then_roll(runs: dict[str, SimResult]) -> None:
    tops: list[str] = []
    for m in runs["exp2"].modes:
        if not tops or tops[-1] != m.split("/")[0]:
            tops.append(m.split("/")[0])
    assert tops.index("flying") < tops.index("transitioning") < tops.index("rolling")


@pytest.mark.sim
@pytest.mark.slow
def test_plots_are_real_pngs(runs: dict[str, SimResult], tmp_path: Path) -> None:
    made = {p.name for n in ("exp1", "exp4", "exp6") for p in
            write_plots(tmp_path / n, runs[n])}
    assert {"attitude.png", "trajectory.png", "transitions.png", "energy.png"} <= made
    for n in ("exp1", "exp4", "exp6"):
        for p in (tmp_path / n).glob("*.png"):
            data = p.read_bytes()
            assert data.startswith(PNG) and len(data) > 10_000, p
    assert not (tmp_path / "exp4" / "attitude.png").exists()  # no pilot, no Fig. 10 a/b


@pytest.mark.sim
@pytest.mark.slow
def test_reports_and_all_table(runs: dict[str, SimResult]) -> None:
    reps = [report_dict(runs[n], "fast", "sim.toml", 0, load_scenario(n).experiment)
            for n in EXPERIMENTS]
    text = all_table(reps)
    assert f"{len(EXPERIMENTS)}/{len(EXPERIMENTS)} scenarios passed" in text
    for n in EXPERIMENTS:
        assert n in text
    assert "FAIL" not in text  # every row judged, exp6's flying rows too
    e6 = next(r for r in reps if r["scenario"] == "exp6")
    runs_ = [row["run"] for row in e6["energy_table"]]
    assert "HyTAQ (0.45 kg, 11.1 V)" in runs_ and "ours: rolling (calibrated)" in runs_
    s = summary_table(e6)
    assert "Table 1" in s and "657.8" in s and "ours: flying" in s
    json.dumps(e6, default=str)  # JSON-able


@pytest.mark.sim
@pytest.mark.slow
def test_cli_writes_report_plots_and_log(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "exp2"
    assert main(["sim", "--fast", "--scenario", "exp2", "--quiet", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "scenario exp2 (fast): PASSED" in text and "transition overshoot" in text
    rep = json.loads((out / "report.json").read_text())
    assert rep["passed"] and rep["experiment"] == "2"
    assert {Path(p).name for p in rep["plots"]} >= {"trajectory.png", "transitions.png"}
    assert {m.topic for m in read_log(out / "log.mcap")} >= {"/state", "/request"}


def test_cli_set_and_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--list"]) == 0
    listing = capsys.readouterr().out
    assert "exp5_2" in listing and "exp. 5.2" in listing
    assert main(["sim", "--fast", "--scenario", "exp6", "--set", "nope=1"]) == 2
    assert "no variable 'nope'" in capsys.readouterr().err
    assert main(["sim", "--fast", "--scenario", "exp6", "--set", "duration"]) == 2
    assert "NAME=NUMBER" in capsys.readouterr().err


def test_exp6_duration_is_a_variable() -> None:
    short = load_scenario("exp6")
    long = load_scenario("exp6", {"duration": 2880.0})
    roll = next(s for s in long.steps if s.verb == "roll")
    assert roll.wait.seconds == 2880.0 and long.time_limit == 2880.0 + 45.0 + 180
    assert short.vars["duration"] == 60.0 and short.vars["flight_seconds"] == 45.0
    g1 = load_scenario("exp6", {"duration": 2880.0, "flight_seconds": 15.0})
    pilot = next(s for s in g1.steps if s.verb == "pilot")
    assert pilot.pilot is not None and pilot.pilot.duration == 15.0


def test_scenario_expressions_name_the_problem(tmp_path: Path) -> None:
    p = tmp_path / "v.toml"
    p.write_text('name = "v"\ntime_limit = "${d * 2}"\n[vars]\nd = 5\n'
                 '[[steps]]\nverb = "arm"\nwait = { seconds = "${d + 1}" }\n')
    sc = load_scenario(str(p))
    assert sc.time_limit == 10.0 and sc.steps[0].wait.seconds == 6.0
    p.write_text('name = "v"\n[[steps]]\nverb = "arm"\nwait = { seconds = "${x + 1}" }\n'
                 "[vars]\nd = 1\n")
    with pytest.raises(ConfigError, match=r"steps\.0\.wait\.seconds: unknown variable 'x'"):
        load_scenario(str(p))
    p.write_text('name = "v"\n[[steps]]\nverb = "arm"\nwait = { seconds = "${__import__}" }\n')
    with pytest.raises(ConfigError, match="unknown variable"):
        load_scenario(str(p))
    p.write_text('name = "v"\n[[steps]]\nverb = "pilot"\n')
    with pytest.raises(ConfigError, match="pilot"):
        load_scenario(str(p))


def test_exp4_world_is_the_tunnel_moved() -> None:
    sc = load_scenario("exp4")
    ref = tunnel(start=0.7)
    assert len(sc.world.boxes) == 2
    for got, want in zip(sorted(sc.world.boxes, key=lambda b: -b.center[1]),
                         sorted(ref.boxes, key=lambda b: -b.center[1]), strict=True):
        assert got.size == pytest.approx(want.size)
        assert got.center[0] == pytest.approx(want.center[0])
        assert got.center[1] == pytest.approx(want.center[1] - 0.14)
    gap = sc.world.boxes[0].center[1] - sc.world.boxes[1].center[1] - 0.05
    assert gap == pytest.approx(0.18)


@pytest.mark.sim
@pytest.mark.slow
def test_exp4_without_the_corridor_hits_the_wall() -> None:
    sc = load_scenario("exp4")
    d = sc.model_dump(mode="json", by_alias=True)
    roll = next(s for s in d["steps"] if s["verb"] == "roll")
    roll["args"]["path"].pop("corridor")
    bare = Scenario.model_validate(d)
    cfg, _ = scenario_config(None, bare.config_overrides)
    r = run_fast(cfg, bare, None)
    assert r.figures["collisions"] >= 1 and not r.passed


def test_roll_request_carries_a_corridor() -> None:
    path: dict[str, Any] = {"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.18,
                            "corridor": {"start": [0.7, 0], "end": [1.2, 0], "width": 0.18}}
    req = parse_request("roll", {"path": path})
    assert req.path.corridor is not None and req.path.corridor.width == 0.18  # type: ignore[union-attr]
    assert parse_path({**path, "corridor": None}).corridor is None
    bad = {**path, "corridor": {"start": [1, 0], "end": [1, 0], "width": 0.2}}
    with pytest.raises(RequestError, match="corridor"):
        parse_request("roll", {"path": bad})
    with pytest.raises(RequestError, match="width"):
        parse_request("roll", {"path": {**path, "corridor": {"start": [0, 0], "end": [1, 0],
                                                              "width": -1}}})


def test_too_narrow_corridor_is_refused_by_the_controller(sim_config: Config) -> None:
    from rqd.pipeline.dispatch import Dispatcher
    d = Dispatcher(sim_config)
    narrow = parse_path({"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.18,
                         "corridor": {"start": [0.7, 0], "end": [1.2, 0], "width": 0.1}})
    with pytest.raises(ValueError, match="too narrow"):
        d._corridor(narrow)
    ok = parse_path({"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.18,
                     "corridor": {"start": [0.7, 0], "end": [1.2, 0], "width": 0.18}})
    spec = d._corridor(ok)
    assert spec is not None and spec.width == 0.18


# --- the pilot on its own -------------------------------------------------------------------

SPEC = PilotSpec(duration=4.0, roll=(Sine(amplitude=0.2, period=2.0),),
                 pitch=(Sine(amplitude=0.1, period=3.0, phase=1.0),), ramp=0.5)


def test_pilot_spec_refuses_commands_over_the_limit() -> None:
    with pytest.raises(ValueError, match=r"roll: amplitudes add up to 0\.4"):
        PilotSpec(roll=(Sine(amplitude=0.2, period=2), Sine(amplitude=0.2, period=3)))


@given(st.floats(-10, 100))
def test_envelope_is_bounded_and_zero_outside(t: float) -> None:
    e = envelope(t, 30.0, 2.0)
    assert 0.0 <= e <= 1.0
    if t <= 0 or t >= 30:
        assert e == 0.0


@given(st.floats(0, 4), st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 5))
def test_pilot_commands_stay_within_the_limit(t: float, n: float, e: float,
                                              v: float) -> None:
    p = Pilot(SPEC, math.radians(30))
    obs = PilotObs(0, (0.0, 0.0, 0.3), (0.0, 0.0, -1.0), (0.0, 0.0, 0.0))
    p.step(0.0, obs)  # engage: remembers home and height
    roll, pitch, thr = p.command(t, PilotObs(0, (0.0, 0.0, 0.3), (n, e, -1.0), (v, v, v)))
    assert abs(roll) <= 0.3 and abs(pitch) <= 0.3 and 0.0 <= thr <= 1.0
    x, y, z, r = p._manual(roll, pitch, thr)
    assert -1000 <= x <= 1000 and -1000 <= y <= 1000 and 0 <= z <= 1000 and r == 0


def test_pilot_sequence_and_stick_mapping() -> None:
    am = math.radians(30)
    p = Pilot(SPEC, am)
    att = (0.0, 0.0, 0.0)
    out = p.step(0.0, PilotObs(4, att, (0.0, 0.0, -1.0)))
    assert p.phase == "engage" and out.manual is not None and out.set_mode is None
    assert out.manual[2] == 500  # hover throttle before the switch
    out = p.step(0.6, PilotObs(4, att, (0.0, 0.0, -1.0)))
    assert p.phase == "switch" and out.set_mode == 0  # STABILIZE
    p.step(0.7, PilotObs(0, att, (0.0, 0.0, -1.0)))
    assert p.phase == "fly" and p.fly_t0 == 0.7
    t = 0.7 + 1.0  # past the ramp: roll = 0.2 sin(pi), pitch = 0.1 sin(2 pi/3 + 1)
    out = p.step(t, PilotObs(0, att, (0.0, 0.0, -1.0)))
    want_pitch = 0.1 * math.sin(2 * math.pi / 3 + 1.0)
    assert out.manual is not None
    assert out.manual[0] == round(-want_pitch / am * 1000)  # x: forward stick = nose down
    assert p.samples[-1].pitch_cmd == pytest.approx(want_pitch)
    out = p.step(0.7 + 4.0, PilotObs(0, att, (0.0, 0.0, -1.0)))
    assert p.phase == "handback" and out.set_mode == 4  # GUIDED
    p.step(0.7 + 4.1, PilotObs(4, att, (0.0, 0.0, -1.0)))
    assert p.phase == "done" and p.finished
    errs = tracking_errors(p.samples)
    assert errs["pilot_roll_max_error_rad"] is not None


def test_pilot_gives_up_when_the_mode_never_changes() -> None:
    p = Pilot(SPEC, math.radians(30))
    for k in range(200):
        p.step(k * 0.05, PilotObs(4, (0.0, 0.0, 0.0), (0.0, 0.0, -1.0)))
    assert p.phase == "failed" and "did not switch" in p.failure


def test_fake_fc_takes_manual_control_only_from_its_gcs(sim_config: Config) -> None:
    plant = Plant(sim_config.vehicle, rate=sim_config.fakes.plant_rate)
    fc = FakeFC(sim_config, plant, now=0.0)
    gcs = int(fc.params["MAV_GCS_SYSID"])
    msg = mav.MAVLink_manual_control_message(1, 100, 200, 600, 0, 0)
    fc.handle(msg, 0.1, src=(gcs - 1, 190))
    assert fc.manual_time is None
    fc.handle(msg, 0.2, src=(gcs, 190))
    assert fc.manual_time == 0.2 and fc.manual[:3] == (100.0, 200.0, 600.0)


# --- real time ------------------------------------------------------------------------------

@pytest.mark.realtime
@pytest.mark.slow
def test_exp1_realtime_pilot_over_udp(tmp_path: Path) -> None:
    """The pilot as a pymavlink ground station (system id 255) on the fake FC's UDP port, the
    daemon over MAVSDK/socketcand/Zenoh: a 5 s hand-flight within the paper's bars."""
    sc = load_scenario("exp1", {"pilot_seconds": 5.0})
    cfg, _ = scenario_config(None, sc.config_overrides)
    r = run_realtime(cfg, sc, tmp_path, free_ports=True)
    assert r.passed, (r.failure, r.criteria)
    f = r.figures
    assert f["pilot_phase"] == "done" and f["pilot_seconds"] >= 4.5
    assert len(r.trace["pilot_t"]) > 150  # >= 10 Hz, here about 50 Hz
    assert f["pilot_roll_max_error_rad"] <= 0.0555
    assert f["pilot_pitch_max_error_rad"] <= 0.0440
    assert f["daemon_exit"] == 0 and f["fakes_exit"] == 0


def test_exp1_pilot_is_the_fcs_ground_station() -> None:
    sc = load_scenario("exp1")
    cfg, _ = scenario_config(None, sc.config_overrides)
    assert cfg.fakes.fc_params["MAV_GCS_SYSID"] == 255
    assert cfg.links.fc.system_id != 255  # rqd keeps its own id


COURSE = PilotSpec(duration=20.0, limit=0.8, ramp=1.0, course=((6.0, 0.0), (0.0, 0.0)),
                   heights=(1.0, 2.0), speed=4.0, reach=0.5, stick_rate=4.0)


def test_course_spec_needs_one_height_per_marker() -> None:
    with pytest.raises(ValueError, match="heights: 1 values for 2 course markers"):
        PilotSpec(course=((1.0, 0.0), (0.0, 0.0)), heights=(1.0,))
    with pytest.raises(ValueError, match="limit"):
        PilotSpec(limit=1.5)


def _flying(spec: PilotSpec, angle_max: float) -> Pilot:
    p = Pilot(spec, angle_max)
    att = (0.0, 0.0, 0.0)
    p.step(0.0, PilotObs(4, att, (0.0, 0.0, -1.5)))
    p.step(0.6, PilotObs(4, att, (0.0, 0.0, -1.5)))
    p.step(0.7, PilotObs(0, att, (0.0, 0.0, -1.5)))
    assert p.phase == "fly"
    return p


def test_course_pilot_dashes_brakes_and_climbs() -> None:
    p = _flying(COURSE, math.radians(46))
    # at rest at home, the first marker 6 m north: full lean forward (nose down), after
    # the stick has had time to travel (4 rad/s)
    obs = PilotObs(0, (0.0, 0.0, 0.0), (0.0, 0.0, -1.5), (0.0, 0.0, 0.0))
    for k in range(60):
        roll, pitch, thr = p.command(2.0 + k * 0.02, obs)
    assert pitch == pytest.approx(-0.8) and abs(roll) < 1e-9
    assert thr < 0.5  # the first marker is at 1.0 m: dive
    # rushing north at 6 m/s, 0.7 m short of the marker: brake hard (nose up)
    near = PilotObs(0, (0.0, 0.0, 0.0), (5.3, 0.0, -1.0), (6.0, 0.0, 0.0))
    for k in range(60):
        roll, pitch, thr = p.command(4.0 + k * 0.02, near)
    assert pitch == pytest.approx(0.8)
    # at the marker: on to the next one (home, 2.0 m up): throttle punch
    there = PilotObs(0, (0.0, 0.0, 0.0), (5.8, 0.0, -1.0), (0.0, 0.0, 0.0))
    p.command(6.0, there)
    assert p.legs == 1
    assert p.command(6.02, there)[2] > 0.5
    # the stick never moves faster than the thumb
    q = _flying(COURSE, math.radians(46))
    a = q.command(2.0, obs)[1]
    b = q.command(2.02, obs)[1]
    assert abs(b - a) <= 4.0 * 0.02 + 1e-9


@given(st.floats(0.1, 19.9), st.floats(-30, 30), st.floats(-30, 30), st.floats(-8, 8),
       st.floats(-3.1, 3.1))
def test_course_commands_stay_within_limit_and_angle_max(t: float, n: float, e: float,
                                                         v: float, yaw: float) -> None:
    for am in (math.radians(30), math.radians(46)):
        p = _flying(COURSE, am)
        roll, pitch, thr = p.command(t, PilotObs(0, (0.0, 0.0, yaw), (n, e, -1.5), (v, -v, v)))
        lim = min(0.8, am)
        assert abs(roll) <= lim + 1e-9 and abs(pitch) <= lim + 1e-9 and 0.0 <= thr <= 1.0
        x, y, z, _ = p._manual(roll, pitch, thr)
        assert -1000 <= x <= 1000 and -1000 <= y <= 1000 and 0 <= z <= 1000
