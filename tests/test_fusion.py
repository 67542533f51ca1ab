"""The rolling EKF in the loop (rqd.pipeline.pose_source): on the plant with the sim's sensor model (mocap
1 mm / 0.5 deg at 100 Hz, 20 ms latency, unsynced clock; wheel and gyro noise), the MPC
closed on the estimate, not on the truth."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
from support.fault_harness import FaultSim, with_config

from rqd.config import Config
from rqd.controllers.estimator import MocapSample, heading
from rqd.controllers.frames import enu_to_ned
from rqd.drivers.fake.mocap import mocap_payload, vision_message
from rqd.pipeline.pose_source import Fusion


class Recorder:
    """At every control tick: (t, estimate x, y, heading, plant x, y, heading, position std,
    ekf in charge)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []
        self._seen: Any = None

    def __call__(self, sim: FaultSim) -> None:
        r = sim.tick.last
        if r is None or r is self._seen or r.estimate is None:
            return
        self._seen = r
        p = sim.plant.position()
        q = tuple(float(c) for c in sim.plant.attitude())
        h = r.fused.health
        self.rows.append((r.t, r.estimate.x, r.estimate.y, r.estimate.heading, float(p[0]),
                          float(p[1]), heading(q),
                          h.position_std if h is not None else math.nan,
                          1.0 if r.fused.ekf_in_charge else 0.0))

    def errors(self, t0: float, t1: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([r for r in self.rows if t0 <= r[0] < t1 and r[8] > 0])
        assert len(a), "the EKF was never in charge"
        pos = np.hypot(a[:, 1] - a[:, 4], a[:, 2] - a[:, 5])
        yaw = np.abs(np.angle(np.exp(1j * (a[:, 3] - a[:, 6]))))
        return pos, yaw


def rolling_sim(cfg: Config) -> tuple[FaultSim, Recorder]:
    sim = FaultSim(cfg)
    rec = Recorder()
    sim.hooks.append(rec)
    sim.to_rolling()
    sim.roll_circle(radius=0.25, speed=0.18)
    return sim, rec


def test_the_sim_config_rolls_on_mocap_with_20_ms_latency(sim_config: Config) -> None:
    assert sim_config.estimator.pose_source == "mocap"
    assert sim_config.fakes.sensors.mocap_latency == pytest.approx(0.02)


@pytest.mark.sim
def test_rolling_state_error_on_the_circle_is_millimetres(sim_config: Config) -> None:
    sim, rec = rolling_sim(sim_config)
    t0 = sim.t + 1.0
    sim.run(12.0)
    pos, yaw = rec.errors(t0)
    rms_pos = float(np.sqrt(np.mean(pos ** 2)))
    rms_yaw = float(np.sqrt(np.mean(yaw ** 2)))
    assert rms_pos <= 0.005, rms_pos
    assert math.degrees(rms_yaw) <= 1.0, math.degrees(rms_yaw)
    # the MPC closed on the estimate still tracks the circle within the controllers' 1 cm
    rms, worst = sim.tracking_error(t0)
    assert rms <= 0.01 and worst <= 0.03, (rms, worst)
    assert not sim.failsafe_events("pose_stale", t0)


@pytest.mark.sim
def test_a_one_second_mocap_dropout_coasts_on_odometry_and_the_gyro(sim_config: Config) -> None:
    sim, rec = rolling_sim(sim_config)
    sim.run(2.0)
    assert sim.mocap is not None
    t0 = sim.t
    std0 = rec.rows[-1][7]
    sim.mocap.faults.drop_from, sim.mocap.faults.drop_until = t0, t0 + 1.0
    sim.run(1.0)
    std1 = rec.rows[-1][7]
    pos, _ = rec.errors(t0, t0 + 1.0)
    assert std1 > 2.0 * std0, (std0, std1)  # the covariance grows while mocap is missing
    assert float(pos.max()) < 0.01, float(pos.max())  # and the estimate keeps going
    assert all(r[8] > 0 for r in rec.rows if t0 <= r[0] < t0 + 1.0)
    assert not sim.failsafe_events("pose_stale", t0)
    sim.run(1.0)
    assert rec.rows[-1][7] < 1.5 * std0  # back on mocap


@pytest.mark.sim
def test_a_long_mocap_dropout_stops_the_vehicle_like_a_lost_link(sim_config: Config) -> None:
    sim, _ = rolling_sim(sim_config)
    sim.run(1.0)
    assert sim.mocap is not None
    t0 = sim.t
    sim.mocap.faults.drop_from, sim.mocap.faults.drop_until = t0, t0 + 30.0
    s = sim.wait(lambda s: "pose_stale" in s["failsafes"],
                 sim_config.estimator.mocap_timeout + 1.0)
    assert s["mode"] == "failsafe" and s["wheel"]["command"] == "hold"
    assert s["health"]["estimator"]["state"] == "stale"
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == "pose_stale"]
    assert "estimator stale" in ev[0]["message"] and "mocap age" in ev[0]["message"]
    sim.mocap.faults.drop_until = sim.t  # mocap back: the failsafe clears
    sim.wait(lambda s: "pose_stale" not in s["failsafes"], 3.0)


@pytest.mark.sim
def test_a_half_metre_mocap_outlier_is_rejected(sim_config: Config) -> None:
    sim, rec = rolling_sim(sim_config)
    sim.run(2.0)
    assert sim.mocap is not None
    gated0 = sim.tick.fusion.ekf.stats["mocap"].rejected
    t0 = sim.t
    sim.mocap.faults.outlier_at, sim.mocap.faults.outlier = t0, 0.5
    sim.run(1.0)
    assert sim.tick.fusion.ekf.stats["mocap"].rejected == gated0 + 1
    pos, _ = rec.errors(t0)
    assert float(pos.max()) < 0.005, float(pos.max())
    assert not sim.failsafe_events("pose_stale", t0)


def _held_after(sim: FaultSim, t0: float, within: float) -> tuple[float, dict[str, Any]]:
    """Run until pose_stale has put the vehicle in failsafe.hold (at most ``within`` s after
    ``t0``); (when it fired [s], its triggering event)."""
    sim.wait(lambda s: s["mode"] == "failsafe" and s["wheel"]["command"] == "hold",
             within - (sim.t - t0))
    ev = [e for e in sim.events_since(t0) if e.get("failsafe") == "pose_stale"
          and e.get("what") == "triggered"]
    assert ev, [e.get("message") for e in sim.events_since(t0)]
    return float(ev[0]["t"]), ev[0]


def _true_xy(sim: FaultSim) -> np.ndarray:
    return np.array([float(c) for c in sim.plant.position()[:2]])


@pytest.mark.sim
def test_a_frozen_mocap_pose_is_not_followed(sim_config: Config) -> None:
    """The tracker sticks on its last pose (fresh stamps, the same pose) while the vehicle
    rolls on: the wheel odometry and the gyro disagree with it, the EKF gates it, and half of
    ``reject_streak`` gated samples in a row make the estimator diverged: pose_stale stops the
    vehicle and holds it. Once the tracker moves again a stop leaves the hold."""
    sim, _ = rolling_sim(sim_config)
    sim.run(2.0)
    assert sim.mocap is not None
    t0 = sim.t
    f = sim.mocap.faults
    f.frozen_from, f.frozen_until = t0, t0 + 30.0
    gated0 = sim.tick.fusion.ekf.stats["mocap"].rejected
    t_fs, ev = _held_after(sim, t0, 1.0)
    assert "estimator diverged" in ev["message"] and "gated" in ev["message"], ev
    assert t_fs - t0 < 0.5  # 25 samples at 100 Hz, plus the first few inside the gate
    assert sim.tick.fusion.ekf.stats["mocap"].rejected >= gated0 + 20
    held = _true_xy(sim)
    sim.run(2.0)  # still frozen: the vehicle stays where it stopped
    assert float(np.hypot(*(_true_xy(sim) - held))) < 0.02
    assert sim.state is not None and sim.state["mode"] == "failsafe"
    f.frozen_until = sim.t
    sim.run(1.0)
    r = sim.command("stop")
    assert r["ok"], r
    sim.wait(lambda s: s["mode"] == "rolling" and not s["failsafes"], 3.0)


@pytest.mark.sim
def test_mocap_arriving_a_second_late_is_refused_then_stops_the_vehicle(
        sim_config: Config) -> None:
    """A network that buffers: the samples carry their capture stamps but arrive 1 s late.
    For 1 s nothing arrives (the EKF coasts on odometry and the gyro); then every sample is
    refused as too old (latency past ``latency_max``). With an unsynced sender clock,
    ``reject_streak`` of those look like a clock jump and the offset is learnt again, after
    which the 1 s old poses disagree with where the vehicle is and are gated: the estimator
    is diverged and pose_stale holds the vehicle, about 1.8 s after the fault began. It never
    steers on a pose from the past."""
    sim, rec = rolling_sim(sim_config)
    sim.run(2.0)
    assert sim.mocap is not None
    t0 = sim.t
    st = sim.tick.fusion.ekf.stats["mocap"]
    late0 = st.late
    f = sim.mocap.faults
    f.late_from, f.late_until, f.late_by = t0, t0 + 30.0, 1.0
    t_fs, ev = _held_after(sim, t0, 3.0)
    assert st.late - late0 >= sim_config.estimator.reject_streak  # refused as too old first
    assert "estimator diverged" in ev["message"], ev
    assert 1.0 < t_fs - t0 < 2.5
    # until the hold the estimate stayed on the vehicle (the old poses were never fused)
    pos, _ = rec.errors(t0, t_fs - 0.02)
    assert float(pos.max()) < 0.01, float(pos.max())
    held = _true_xy(sim)
    sim.run(1.5)
    assert float(np.hypot(*(_true_xy(sim) - held))) < 0.02


@pytest.mark.sim
def test_without_forwarded_mocap_the_fc_on_external_nav_has_no_position(
        sim_config: Config) -> None:
    """The sim's FC takes its position from external navigation only: with rqd's mocap path
    off there is no pose, and nothing that needs one can start."""
    cfg = with_config(sim_config, estimator={"pose_source": "fc"})
    sim = FaultSim(cfg)
    sim.run(3.0)
    assert sim.state is not None and sim.state["position"] is None
    assert not sim.fake_fc.position_ok(sim.t)
    r = sim.command("takeoff", {"altitude": 0.5})
    assert not r["ok"]


@pytest.mark.sim
def test_with_the_fc_as_pose_source_the_ekf_stays_out(sim_config: Config) -> None:
    cfg = with_config(sim_config, estimator={"pose_source": "fc"},
                      fakes__fc_params={"VISO_TYPE": 0, "EK3_SRC1_POSXY": 3,
                                        "EK3_SRC1_POSZ": 1})
    sim, rec = rolling_sim(cfg)
    sim.run(1.0)
    assert sim.mocap is None and rec.rows and not any(r[8] for r in rec.rows)
    assert sim.state is not None and "estimator" not in sim.state["health"]


def test_forwarding_is_rate_limited_and_carries_the_newest_pose(sim_config: Config) -> None:
    f = Fusion(sim_config)
    rate = sim_config.estimator.forward_rate
    sent = []
    for i in range(200):  # 10 s of 100 Hz mocap, a 20 Hz tick (flying)
        batch = [MocapSample(t, (t, 0.0, 0.18), (1.0, 0.0, 0.0, 0.0))
                 for t in (0.05 * i + 0.01 * k for k in range(5))]
        f.mocap([(s.t + 0.02, s) for s in batch])
        out = f.forward()
        assert all(s in batch for s in out)
        sent.extend(out)
    assert len(sent) == pytest.approx(10 * rate, rel=0.05)
    gaps = [b.t - a.t for a, b in itertools.pairwise(sent)]
    assert min(gaps) >= 1 / rate - 0.0101 and max(gaps) <= 1 / rate + 0.0101  # 10 ms samples
    assert f.forward() == ()  # nothing new: nothing sent


def test_vision_message_is_the_mocap_pose_in_ned() -> None:
    q = (math.cos(0.3), 0.0, 0.0, math.sin(0.3))  # yaw 0.6 rad ENU
    s = MocapSample(1.0, (1.0, 2.0, 0.5), q)
    m = vision_message(s, 123)
    assert (m.x, m.y, m.z) == pytest.approx(enu_to_ned((1.0, 2.0, 0.5)))
    assert m.yaw == pytest.approx(math.pi / 2 - 0.6)
    assert m.roll == pytest.approx(0.0, abs=1e-9) and m.pitch == pytest.approx(0.0, abs=1e-9)
    assert mocap_payload(s) == {"t": 1.0, "position": [1.0, 2.0, 0.5],
                                "orientation": list(q)}


def test_theta_is_filtered_and_carried_to_the_tick_time(sim_config: Config) -> None:
    """The transition controller's theta: the pivot filter over the FC's attitude and gyro,
    extrapolated from the attitude's stamp to the tick; raw before the first attitude."""
    from rqd.controllers.frames import quat_about_x
    from rqd.pipeline.derived import estimate
    from rqd.pipeline.ports import AttitudeSample, PoseSample, Snapshot

    f = Fusion(sim_config)
    r = sim_config.vehicle.geometry.wheel_radius
    rate = 0.5  # rad/s about body x: theta grows at this rate
    est = None
    for i in range(50):
        t = i * 0.02
        th = 0.3 + rate * t
        snap = Snapshot(t=t + 0.015,
                        pose=PoseSample(t, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0)),
                        attitude=AttitudeSample(t, quat_about_x(th), (rate, 0.0, 0.0)))
        base = estimate(snap, r)
        assert base is not None
        est = f.step(t + 0.015, snap, base, rolling=False).estimate
        assert est is not None
        if i > 5:  # 15 ms after the stamp: the filter is there, the raw value is not
            assert est.theta == pytest.approx(th + rate * 0.015, abs=2e-3)
            assert abs(base.theta - th) < 1e-9
            assert est.theta_rate == pytest.approx(rate, abs=0.02)
            assert est.theta_fresh
    # no attitude for longer than the filter's timeout: the raw (old) value, marked stale
    assert est is not None
    late = t + 0.015 + sim_config.estimator.theta.timeout + 0.05
    old = estimate(Snapshot(t=late, pose=snap.pose, attitude=snap.attitude), r)
    assert old is not None
    est = f.step(late, snap, old, rolling=False).estimate
    assert est is not None and not est.theta_fresh and est.theta == old.theta


@pytest.mark.sim
def test_rolling_a_line_there_and_back_keeps_the_pose(sim_config: Config) -> None:
    """The soak's script: 0.4 m forward, back, forward again. Each reversal pivots the vehicle
    round at 20-30 rad/s^2 of yaw acceleration; the EKF follows it (a soak run once lost the
    pose there, its gyro gated: tests/test_estimator.py's fast pivot)."""
    sim = FaultSim(sim_config)
    s = sim.to_rolling()
    t0 = sim.t
    worst = 0.0
    for dx in (0.4, -0.4, 0.4, -0.4):
        x, y = s["position"][:2]
        r = sim.command("roll", {"path": {"kind": "line", "from": [x, y], "to": [x + dx, y],
                                          "speed": 0.18}})
        assert r["ok"], r
        t1 = sim.t

        def held(s: dict[str, Any], t1: float = t1) -> bool:
            nonlocal worst
            e = (s.get("health") or {}).get("estimator") or {}
            worst = max(worst, float(e.get("yaw_std") or 0.0))
            return s["substate"] == "holding" and sim.t - t1 > 0.5

        s = sim.wait(held, 15)
        assert abs(s["position"][0] - (x + dx)) < 0.05
    assert not sim.failsafe_events("pose_stale", t0)
    assert worst < 0.01
    assert sim.tick.fusion.ekf.manoeuvres >= 1
