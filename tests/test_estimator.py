"""The rolling EKF and the theta filter against a unicycle simulated here with known truth:
mocap (100 Hz, 1 mm / 0.5 deg, delayed), wheel odometry and a biased gyro (200 Hz), noise
from a seeded generator; plus the config model and random-input robustness."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from rqd.config import bundled_config_dir, load_config
from rqd.config.estimator import Estimator as EstimatorConfig
from rqd.config.vehicle import Vehicle
from rqd.controllers.base import wrap_angle
from rqd.controllers.estimator import (
    IPSI,
    MocapSample,
    RollingEstimator,
    ThetaEstimator,
    Update,
    heading,
    parse_mocap,
    theta_and_rate,
    vertical_rate,
)

H_TRUTH = 0.001  # truth integration step [s]
BIAS = 0.02  # true gyro bias [rad/s]


@cache
def vehicle() -> Vehicle:
    return load_config(bundled_config_dir() / "sim.toml").vehicle


def qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def upright(yaw: float, theta: float = math.pi / 2) -> tuple[float, float, float, float]:
    """Body rolled by theta about its x, then turned by yaw about the world vertical."""
    qz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    qx = (math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0)
    return qmul(qz, qx)


@dataclass
class Truth:
    """A unicycle sampled every H_TRUTH: x, y, yaw, v, r."""

    t: np.ndarray
    s: np.ndarray  # (n, 5)

    def at(self, t: float) -> np.ndarray:
        i = min(max(round(t / H_TRUTH), 0), len(self.t) - 1)
        out: np.ndarray = self.s[i]
        return out


def truth(seconds: float, v0: float = 0.0) -> Truth:
    """Speed up to 0.18 m/s with a slow surge, the 0.25 m circle's yaw rate with a weave."""
    n = round(seconds / H_TRUTH) + 1
    t = np.arange(n) * H_TRUTH
    v = np.minimum(v0 + 0.1 * t, 0.18) + 0.03 * np.sin(0.7 * t) * (t > 2)
    r = 0.72 * np.minimum(t / 2, 1.0) + 0.3 * np.sin(1.3 * t)
    yaw = np.concatenate([[0.3], 0.3 + np.cumsum(r[:-1]) * H_TRUTH])
    x = np.concatenate([[0.5], 0.5 + np.cumsum(v[:-1] * np.cos(yaw[:-1] + r[:-1] * H_TRUTH / 2))
                        * H_TRUTH])
    y = np.concatenate([[-0.2], -0.2 + np.cumsum(v[:-1] * np.sin(yaw[:-1] + r[:-1] * H_TRUTH / 2))
                        * H_TRUTH])
    return Truth(t, np.stack([x, y, yaw, v, r], axis=1))


@dataclass
class Sim:
    """Events (arrival time, kind, payload) in arrival order, with the truth."""

    truth: Truth
    events: list[tuple[float, str, Any]] = field(default_factory=list)


def simulate(seconds: float, *, latency: float = 0.02, jitter: float = 0.0, seed: int = 1,
             dropout: tuple[float, float] | None = None, outlier_at: float | None = None,
             sender_offset: float = 0.0) -> Sim:
    """Mocap at 100 Hz (1 mm, 0.5 deg, ``latency`` + exponential jitter), wheel and gyro at
    200 Hz (2 ms latency, gyro biased by BIAS). A mocap dropout [t0, t1) sends nothing; an
    outlier adds 0.2 m to x of the sample captured then. Sender stamps carry
    ``sender_offset``."""
    rng = np.random.default_rng(seed)
    tr = truth(seconds)
    ev: list[tuple[float, str, Any]] = []
    r_w = vehicle().geometry.wheel_radius
    for k in range(int(seconds * 100)):
        tc = k * 0.01
        if dropout is not None and dropout[0] <= tc < dropout[1]:
            continue
        x, y, yaw, _, _ = tr.at(tc)
        px, py = x + rng.normal(0, 0.001), y + rng.normal(0, 0.001)
        if outlier_at is not None and abs(tc - outlier_at) < 0.005:
            px += 0.2
        q = upright(yaw + rng.normal(0, 0.0087))
        lat = latency + (rng.exponential(jitter) if jitter > 0 else 0.0)
        ev.append((tc + lat, "mocap", MocapSample(tc + sender_offset, (px, py, 0.18), q)))
    for k in range(int(seconds * 200)):
        tc = k * 0.005
        _, _, _, v, r = tr.at(tc)
        ev.append((tc + 0.002, "wheel", (tc, v / r_w + rng.normal(0, 0.005))))
        ev.append((tc + 0.002, "gyro", (tc, r + BIAS + rng.normal(0, 0.005))))
    ev.sort(key=lambda e: e[0])
    return Sim(tr, ev)


@dataclass
class Run:
    t: np.ndarray
    err: np.ndarray  # (n, 5): x, y, yaw, v, r errors of the estimate at the arrival time
    pos_std: np.ndarray
    bias: np.ndarray
    est: RollingEstimator
    mocap: list[tuple[float, Update]]


def run(sim: Sim, cfg: EstimatorConfig | None = None, init: tuple[float, ...] | None = None,
        every: int = 4) -> Run:
    """Feed the events in arrival order; sample the estimate at the event's arrival time."""
    est = RollingEstimator(cfg or EstimatorConfig(), vehicle())
    if init is not None:
        est.reset(0.0, *init[:6], std=init[6:] or None)
    ts, errs, stds, bias = [], [], [], []
    ups: list[tuple[float, Update]] = []
    for n, (ta, kind, pay) in enumerate(sim.events):
        if kind == "mocap":
            ups.append((pay.t, est.mocap(ta, pay)))
        elif kind == "wheel":
            est.odometry(pay[0], pay[1])
        else:
            est.gyro(pay[0], pay[1])
        if n % every == 0 and est.initialised:
            s = est.state(ta)
            assert s is not None
            tru = sim.truth.at(ta)
            e = np.array([s.x, s.y, s.yaw, s.v, s.yaw_rate]) - tru
            e[2] = wrap_angle(float(e[2]))
            ts.append(ta)
            errs.append(e)
            stds.append(math.hypot(s.std[0], s.std[1]))
            bias.append(s.gyro_bias)
    return Run(np.array(ts), np.array(errs), np.array(stds), np.array(bias), est, ups)


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a * a)))


@cache
def nominal() -> tuple[Sim, Run]:
    sim = simulate(10.0, latency=0.02, jitter=0.002)
    return sim, run(sim)


# --------------------------------------------------------------------------- accuracy


def test_converges_from_a_wrong_initial_state() -> None:
    sim = simulate(8.0, latency=0.02)
    # 0.3 m, 0.8 rad, 0.3 m/s and 0.05 rad/s of bias off, with sigmas that admit it
    r = run(sim, init=(0.8, -0.5, 1.1, 0.3, 0.0, -0.03, 0.5, 0.5, 1.0, 0.5, 1.0, 0.05))
    late = r.t > 3.0
    pos = np.hypot(r.err[late, 0], r.err[late, 1])
    assert np.max(pos) < 0.003, np.max(pos)
    assert np.max(np.abs(r.err[late, 2])) < math.radians(0.5)
    assert r.est.stats["mocap"].rejected <= 3  # a p = 0.999 gate over 800 samples


def test_position_yaw_and_speed_tracked_below_the_mocap_noise() -> None:
    _, r = nominal()
    late = r.t > 2.0
    pos = rms(np.hypot(r.err[late, 0], r.err[late, 1]))
    # mocap noise is 1 mm per axis (1.41 mm radial); the fused estimate is well below it
    assert pos < 0.0006, pos
    assert rms(r.err[late, 2]) < math.radians(0.2), math.degrees(rms(r.err[late, 2]))
    assert rms(r.err[late, 3]) < 0.003, rms(r.err[late, 3])
    assert rms(r.err[late, 4]) < 0.03, rms(r.err[late, 4])


def test_gyro_bias_estimated() -> None:
    _, r = nominal()
    late = r.t > 6.0
    assert np.max(np.abs(r.bias[late] - BIAS)) < 0.004, r.bias[late][-1]
    assert abs(float(np.mean(r.bias[late])) - BIAS) < 0.002


def test_filter_is_consistent() -> None:
    _, r = nominal()
    h = r.est.health(float(r.t[-1]))
    assert h.verdict == "ok", h.reasons
    # mocap NIS per dof near 1: the pose noise and the delay handling are right; odometry and
    # gyro NIS are well below 1 because the process noise is sized for the real vehicle's
    # transients, not this smooth test trajectory (conservative, not overconfident)
    assert 0.6 < h.nis_mean["mocap"] < 1.6, h.nis_mean
    assert h.nis_mean["gyro"] < 1.6 and h.nis_mean["odometry"] < 1.6, h.nis_mean


# --------------------------------------------------------------------------- faults


def test_mocap_dropout_coasts_on_odometry_and_gyro_then_recovers() -> None:
    sim = simulate(10.0, latency=0.02, dropout=(5.0, 6.0))
    r = run(sim, every=2)
    before = (r.t > 4.0) & (r.t < 5.0)
    during = (r.t > 5.05) & (r.t < 6.0)
    after = r.t > 6.5
    pos = np.hypot(r.err[:, 0], r.err[:, 1])
    # covariance grows honestly: the reported sigma at the end of the gap is several times
    # the one with mocap, and it covers the actual error
    end = np.flatnonzero(r.t < 6.0)[-1]
    mid = np.flatnonzero(r.t < 5.5)[-1]
    assert np.median(r.pos_std[before]) * 1.3 < r.pos_std[mid] < r.pos_std[end] / 1.2
    assert r.pos_std[end] > 2 * np.median(r.pos_std[before])
    assert pos[end] < 3 * r.pos_std[end]
    assert np.max(pos[during]) < 0.005, np.max(pos[during])
    assert np.max(pos[after]) < 0.003
    assert np.median(r.pos_std[after]) < 1.5 * np.median(r.pos_std[before])
    first = next(u for t, u in r.mocap if t >= 6.0)
    assert first.accepted, first  # the first sample after the gap is taken


@pytest.mark.parametrize("accel", [8.0, 30.0, 60.0])
def test_a_fast_pivot_is_followed_not_locked_out(accel: float) -> None:
    """Turning on the spot, the yaw rate ramps at ``accel`` rad/s^2 to 3 rad/s and back (the
    rolling vehicle reversing on a line does 20-30): the FC's gyro at 50 Hz jumps past its
    gate at each sample. Gating it froze the filter's yaw rate, the heading ran off, the mocap
    was gated next and the pose went stale in 0.15 s (a soak run's failsafe); the gyro is
    fused with a grown yaw-rate variance instead, and the mocap keeps being accepted."""
    rng = np.random.default_rng(3)
    ramp = 3.0 / accel

    def rate(t: float) -> float:
        if t < 1.0:
            return 0.0
        u = t - 1.0
        return -min(accel * u, 3.0, max(0.0, 3.0 - accel * (u - 0.5 - ramp)))

    ts = np.arange(0.0, 3.0, H_TRUTH)
    yaw = np.concatenate([[0.4], 0.4 + np.cumsum([rate(t) for t in ts[:-1]]) * H_TRUTH])
    ev: list[tuple[float, str, Any]] = []
    for k in range(300):
        tc = k * 0.01
        q = upright(float(yaw[round(tc / H_TRUTH)]) + rng.normal(0, 0.0087))
        ev.append((tc + 0.02, "mocap", MocapSample(tc, (0.2 + rng.normal(0, 0.001),
                                                        rng.normal(0, 0.001), 0.18), q)))
    for k in range(150):
        tc = k * 0.02
        ev.append((tc + 0.004, "gyro", (tc, rate(tc) + BIAS + rng.normal(0, 0.005))))
        ev.append((tc + 0.004, "wheel", (tc, rng.normal(0, 0.005))))
    ev.sort(key=lambda e: e[0])
    est = RollingEstimator(EstimatorConfig(), vehicle())
    worst_yaw = worst_std = 0.0
    for ta, kind, pay in ev:
        if kind == "mocap":
            u = est.mocap(ta, pay)
            assert u.accepted or u.reason in ("initialised", "gated"), (ta, u)
        elif kind == "gyro":
            est.gyro(*pay)
        else:
            est.odometry(*pay)
        s = est.state(ta)
        if s is not None and ta > 0.5:
            worst_yaw = max(worst_yaw, abs(wrap_angle(s.yaw - float(
                yaw[min(round(ta / H_TRUTH), len(yaw) - 1)]))))
            worst_std = max(worst_std, float(math.sqrt(s.cov[IPSI, IPSI])))
    assert est.health(3.0).ok
    assert worst_std < 0.01 and worst_yaw < 0.05
    assert est.stats["gyro"].rejected == 0
    assert (est.manoeuvres >= 1) == (accel >= 30.0)  # 8 rad/s^2 is inside the model
    # what the 3-dof gate at p = 0.999 refuses of 300 good samples, no more (locked out, it
    # refused every one after the pivot began)
    assert est.stats["mocap"].rejected <= 3


def test_outlier_rejected_counted_and_ignored() -> None:
    sim = simulate(6.0, latency=0.02, outlier_at=4.0)
    est = RollingEstimator(EstimatorConfig(), vehicle())
    moved = None
    for ta, kind, pay in sim.events:
        if kind == "mocap":
            if abs(pay.t - 4.0) < 0.005:
                before = est.state(ta)
                n_rej = est.stats["mocap"].rejected
                u = est.mocap(ta, pay)
                assert est.stats["mocap"].rejected == n_rej + 1
                after = est.state(ta)
                assert not u.accepted and u.reason == "gated", u
                assert before is not None and after is not None
                moved = math.hypot(after.x - before.x, after.y - before.y)
            else:
                est.mocap(ta, pay)
        elif kind == "wheel":
            est.odometry(*pay)
        else:
            est.gyro(*pay)
    assert moved == 0.0
    assert est.health(6.0).verdict == "ok"


@pytest.mark.parametrize("latency", [0.01, 0.03, 0.05])
def test_delay_compensation_beats_fusing_at_arrival(latency: float) -> None:
    sim = simulate(4.0, latency=latency, seed=3)
    comp = run(sim, every=8)
    naive = run(sim, EstimatorConfig(delay_compensation=False), every=8)
    late = comp.t > 2.0
    e_c = rms(np.hypot(comp.err[late, 0], comp.err[late, 1]))
    e_n = rms(np.hypot(naive.err[late, 0], naive.err[late, 1]))
    # at ~0.2 m/s a latency L costs about v L of lag uncompensated
    assert e_c < 0.0007, e_c
    assert e_n > 3 * e_c, (e_c, e_n)
    assert e_n > 0.05 * latency, e_n


def test_latency_estimate_converges() -> None:
    sim, r = nominal()  # 20 ms + exponential jitter of mean 2 ms
    h = r.est.health(float(r.t[-1]))
    assert abs(h.latency_min - 0.02) < 0.0005, h.latency_min
    assert abs(h.latency - 0.022) < 0.001, h.latency
    assert h.clock_offset == 0.0
    # jitter reorders some samples; inside the history they are still fused
    assert h.counts["mocap"].late == 0 and h.counts["mocap"].accepted == len(
        [e for e in sim.events if e[1] == "mocap"])


def test_unsynced_sender_clock_offset_estimated() -> None:
    sim = simulate(6.0, latency=0.02, sender_offset=-12345.6)
    cfg = EstimatorConfig(mocap_clock="unsynced", mocap_latency_nominal=0.02)
    r = run(sim, cfg)
    h = r.est.health(6.0)
    assert abs(h.clock_offset - 12345.6) < 1e-6, h.clock_offset
    late = r.t > 2.0
    assert rms(np.hypot(r.err[late, 0], r.err[late, 1])) < 0.0007
    # the sender's clock jumps back 5 s: refused as too old reject_streak times, then re-learnt
    arrive = 6.0
    outcomes = []
    later = truth(7.0)
    for _ in range(cfg.reject_streak + 5):
        arrive += 0.01
        x, y, yaw, _, _ = later.at(arrive - 0.02)
        m = MocapSample(arrive - 0.02 - 12345.6 - 5.0, (x, y, 0.18), upright(yaw))
        outcomes.append(r.est.mocap(arrive, m).reason)
    assert outcomes[: cfg.reject_streak] == ["too old: latency 5.02 s > 0.2 s"] * cfg.reject_streak
    assert outcomes[cfg.reject_streak:] == ["ok"] * 5, outcomes
    assert abs(r.est.health(arrive).clock_offset - 12350.6) < 1e-6
    # the same stamps taken as synced are refused as far too old
    est = RollingEstimator(EstimatorConfig(), vehicle())
    ta, _, pay = next(e for e in sim.events if e[1] == "mocap")
    u = est.mocap(ta, pay)
    assert not u.accepted and u.reason.startswith("too old")


def test_stale_and_diverged_verdicts() -> None:
    cfg = EstimatorConfig()
    est = RollingEstimator(cfg, vehicle())
    h = est.health(0.0)
    assert h.verdict == "stale" and "not initialised" in h.reasons[0]
    sim = simulate(4.0, latency=0.02)
    for ta, kind, pay in sim.events:
        if kind == "mocap":
            est.mocap(ta, pay)
        elif kind == "wheel":
            est.odometry(*pay)
        else:
            est.gyro(*pay)
    assert est.health(4.0).verdict == "ok"
    # nothing more arrives: the odometry and gyro go stale first, then the covariance
    h = est.health(4.6)
    assert h.verdict == "stale" and any("odometry age" in s for s in h.reasons), h.reasons
    h = est.health(7.0)
    assert any("mocap age" in s for s in h.reasons)
    assert any("position std" in s for s in h.reasons), h.reasons
    # the vehicle is carried 0.5 m away: mocap gated again and again -> diverged, re-seated
    t = 4.0
    tr = sim.truth.at(4.0)
    verdicts = []
    n_rej = est.stats["mocap"].rejected
    for _ in range(cfg.reject_streak):
        t += 0.01
        est.odometry(t - 0.001, 0.0)
        est.gyro(t - 0.001, BIAS)
        u = est.mocap(t + 0.02, MocapSample(t, (tr[0] + 0.5, tr[1], 0.18), upright(tr[2])))
        verdicts.append(est.health(t + 0.02).verdict)
    assert u.reason == "reinitialised"
    assert "diverged" in verdicts[cfg.reject_streak // 2: cfg.reject_streak]
    assert est.stats["mocap"].rejected == n_rej + cfg.reject_streak  # the last one re-seats
    h = est.health(t + 0.03)
    assert h.verdict == "diverged" and any("re-initialised" in s for s in h.reasons)
    s = est.state(t)
    assert s is not None and abs(s.x - (tr[0] + 0.5)) < 0.005
    assert est.health(t + cfg.reset_hold + 0.05).verdict != "diverged"


def test_nis_divergence_flagged() -> None:
    # a filter told its mocap is 10x better than it is sees NIS far above 1
    sim = simulate(3.0, latency=0.02)
    cfg = EstimatorConfig(mocap_position_std=0.0001, mocap_yaw_std=0.001, gate_mocap=1e6)
    r = run(sim, cfg)
    h = r.est.health(3.0)
    assert h.verdict == "diverged" and any("NIS" in s for s in h.reasons), h.reasons


def test_bad_input_refused_with_reasons() -> None:
    est = RollingEstimator(EstimatorConfig(), vehicle())
    assert est.odometry(0.0, 1.0).reason == "not initialised"
    assert est.mocap_at(0.0, math.nan, 0.0, 0.0).reason.startswith("invalid")
    assert est.mocap_at(0.0, 1e9, 0.0, 0.0).reason.startswith("invalid")
    assert est.mocap_at(0.0, 0.0, 0.0, 0.0).reason == "initialised"
    assert est.odometry(math.inf, 1.0).reason.startswith("invalid: time")
    assert est.odometry(0.01, 1e6).reason.startswith("invalid: wheel speed")
    assert est.gyro(0.01, math.nan).reason.startswith("invalid: gyro")
    assert est.gyro(0.01, 0.0).accepted
    assert est.gyro(0.01, 0.0).reason == "duplicate"
    u = est.gyro(0.005, 0.0)  # out of order but inside the history: fused, the rest replayed
    assert u.accepted and u.replayed == 1, u
    assert est.odometry(-5.0, 0.0).reason.startswith("too old")
    s = MocapSample(0.5, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert est.mocap(0.4, s).reason.startswith("clock: stamp")
    assert est.stats["odometry"].invalid == 2 and est.stats["gyro"].duplicates == 1


def test_parse_mocap() -> None:
    m = parse_mocap({"t": 1.5, "position": [1, 2, 3], "orientation": [1.005, 0, 0, 0]})
    assert m == MocapSample(1.5, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))
    for bad, what in [([], "JSON object"), ({"position": [0, 0, 0]}, "missing field t"),
                      ({"t": 0, "position": [0, 0], "orientation": [1, 0, 0, 0]}, "position"),
                      ({"t": "x", "position": [0, 0, 0], "orientation": [1, 0, 0, 0]}, "t must"),
                      ({"t": 0, "position": [0, 0, 0], "orientation": [0, 0, 0, 0]}, "unit"),
                      ({"t": 0, "position": [0, 0, float("nan")], "orientation": [1, 0, 0, 0]},
                       "finite"),
                      ({"t": 0, "position": [0, 0, 0], "orientation": [1, 0, 0, 0], "x": 1},
                       "unknown field")]:
        with pytest.raises(ValueError, match=what):
            parse_mocap(bad)


# --------------------------------------------------------------------------- geometry


def test_heading_vertical_rate_and_theta_geometry() -> None:
    for yaw in (-2.5, 0.0, 1.0, 3.0):
        assert heading(upright(yaw)) == pytest.approx(yaw, abs=1e-12)
        assert heading(upright(yaw, 0.0)) == pytest.approx(yaw, abs=1e-12)
        # upright, the world vertical is body y
        assert vertical_rate(upright(yaw), (0.1, 0.7, -0.2)) == pytest.approx(0.7)
        th, _ = theta_and_rate(upright(yaw, 1.2), (0.0, 0.0, 0.0))
        assert th == pytest.approx(1.2)
    # theta rate against a finite difference of theta under a general rotation
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = tuple(rng.normal(size=4))
        n = math.sqrt(sum(c * c for c in q))
        q = tuple(c / n for c in q)
        w = tuple(rng.normal(size=3))
        dt = 1e-6
        ang = math.sqrt(sum(c * c for c in w)) * dt
        dq = (math.cos(ang / 2), *(c / math.sqrt(sum(d * d for d in w)) * math.sin(ang / 2)
                                   for c in w))
        th0, rate = theta_and_rate(q, w)
        th1, _ = theta_and_rate(qmul(q, dq), w)
        assert rate == pytest.approx(wrap_angle(th1 - th0) / dt, rel=1e-4, abs=1e-4)


def test_theta_filter_tracks_a_stand_up() -> None:
    rng = np.random.default_rng(5)
    f = ThetaEstimator(EstimatorConfig().theta)
    errs, rerrs = [], []
    dt = 0.005
    for k in range(400):  # 2 s: 0 -> pi/2 on a smooth profile
        t = k * dt
        s = min(t / 1.5, 1.0)
        th = math.pi / 2 * (3 * s * s - 2 * s ** 3)
        thd = math.pi / 2 * (6 * s - 6 * s * s) / 1.5 if t < 1.5 else 0.0
        q = upright(0.4, th + rng.normal(0, 0.005))
        u = f.update(t, q, (thd + rng.normal(0, 0.01), 0.0, 0.0))
        assert u.accepted
        e = f.state(t + 0.003)  # read at the tick, 3 ms after the sample
        assert e is not None and not e.stale
        s2 = min((t + 0.003) / 1.5, 1.0)
        errs.append(e.theta - math.pi / 2 * (3 * s2 * s2 - 2 * s2 ** 3))
        rerrs.append(e.theta_rate - (math.pi / 2 * (6 * s2 - 6 * s2 * s2) / 1.5
                                     if t + 0.003 < 1.5 else 0.0))
    assert rms(np.array(errs[20:])) < 0.004
    assert rms(np.array(rerrs[20:])) < 0.03
    # an attitude glitch is gated; silence makes it stale
    assert f.update(2.0, upright(0.4, 0.3), (0.0, 0.0, 0.0)).reason == "gated"
    st_ = f.state(2.5)
    assert st_ is not None and st_.stale and abs(st_.theta - math.pi / 2) < 0.01
    assert f.update(2.6, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).reason.startswith("invalid")


# --------------------------------------------------------------------------- config


def test_config_model() -> None:
    c = EstimatorConfig()
    assert c.gate_mocap > 0 and c.theta.gate > 0
    with pytest.raises(ValidationError):
        EstimatorConfig(accel_psd=-1.0)
    with pytest.raises(ValidationError):
        EstimatorConfig(bogus=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="latency_max"):
        EstimatorConfig(latency_max=1.0, history=0.5)
    with pytest.raises(ValidationError, match="nominal"):
        EstimatorConfig(mocap_latency_nominal=0.3)
    with pytest.raises(ValidationError):
        EstimatorConfig(theta={"angle_std": 0.0})
    with pytest.raises(ValidationError):
        c.__setattr__("gate_mocap", 1.0)


# --------------------------------------------------------------------------- robustness

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
anyf = st.floats(width=64)
op = st.one_of(
    st.tuples(st.just("mocap"), finite, finite, finite, finite, finite),
    st.tuples(st.just("pose"), finite, finite, finite, finite),
    st.tuples(st.just("odometry"), finite, anyf),
    st.tuples(st.just("gyro"), finite, anyf),
    st.tuples(st.just("predict"), finite),
    st.tuples(st.just("small"), st.floats(0, 2), st.floats(-2, 2), st.floats(-2, 2),
              st.floats(-4, 4)),
)


def _check(est: RollingEstimator, t: float) -> None:
    s = est.state(t)
    if s is None:
        return
    assert np.all(np.isfinite(s.mpc())) and math.isfinite(s.gyro_bias)
    p = s.cov
    assert np.all(np.isfinite(p))
    assert np.allclose(p, p.T, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(p)))))
    assert float(np.min(np.linalg.eigvalsh(p))) >= -1e-9 * max(1.0, float(np.max(np.diag(p))))
    est.health(t)


@settings(max_examples=150, deadline=None)
@given(st.lists(op, max_size=40))
def test_random_inputs_never_break_it(ops: list[tuple[Any, ...]]) -> None:
    est = RollingEstimator(EstimatorConfig(), vehicle())
    th = ThetaEstimator(EstimatorConfig().theta)
    t_small = 0.0
    for o in ops:
        kind = o[0]
        if kind == "mocap":
            _, ta, ts, x, y, yaw = o
            est.mocap(ta, MocapSample(ts, (x, y, 0.0), upright(yaw % 7.0)))
            t = ta
        elif kind == "pose":
            _, t, x, y, yaw = o
            est.mocap_at(t, x, y, yaw)
        elif kind == "odometry":
            _, t, w = o
            est.odometry(t, w)
        elif kind == "gyro":
            _, t, w = o
            est.gyro(t, w)
            th.update(t, upright(0.1, w % 3.0 if math.isfinite(w) else 0.0), (w, 0.0, w))
        elif kind == "predict":
            t = o[1]
            est.predict(t)
        else:  # a plausible sequence, so the filter gets initialised and exercised
            _, dt, x, y, w = o
            t_small += dt
            est.mocap_at(t_small, x, y, w)
            est.odometry(t_small + 0.001, w)
            est.gyro(t_small + 0.001, w)
            t = t_small
        _check(est, t)
        ts_ = th.state(t)
        if ts_ is not None:
            assert math.isfinite(ts_.theta) and math.isfinite(ts_.theta_rate)
