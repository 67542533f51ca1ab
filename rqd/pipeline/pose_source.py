"""Where the tick's pose comes from: the flight controller's, or the rolling EKF's over motion
capture, wheel odometry and the gyro (:class:`rqd.controllers.estimator.RollingEstimator`).
Pure apart from the filters it keeps; time comes in as an argument.

With ``estimator.pose_source = "mocap"``, while the vehicle rolls (mode rolling, and
``|theta - pi/2| < upright_band``), every tick feeds the filter what is new since the last one
(mocap samples with their arrival times, the wheel speed, the world-vertical gyro rate) and
takes x, y, heading, speed and yaw rate from it at the tick time. Off the wheel, and while
pivoting in a transition (the wheel centre then moves sideways at up to H theta-dot), the
unicycle model does not hold, so the filter rests; when rolling starts it starts afresh from
the last few mocap samples (kept for that), with no gap in the pose. While it is in charge,
its health is the pose's: stale or diverged, the core sees no pose, with the filter's reasons,
and its pose failsafe acts as for a lost link. Lying flat and flying, the pose is the flight
controller's, whose own EKF is fed the same mocap (forwarded by the daemon as
VISION_POSITION_ESTIMATE): only the samples the estimator validated, never an outlier
(:class:`~rqd.controllers.estimator.MocapGate` in every mode, and while rolling the EKF's
acceptance too); the filter restarts from validated samples only.

Whatever the pose source, theta and its rate (the transition controller's state) come from the
pivot-angle filter (:class:`~rqd.controllers.estimator.ThetaEstimator`) over the flight
controller's attitude and gyro, extrapolated from the attitude's stamp to the tick time; the
raw values while it has none (before the first attitude, or after one older than
``estimator.theta.timeout``), marked not fresh: the transition controller then holds.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

from rqd.config import Config
from rqd.controllers.estimator import (
    Health,
    MocapGate,
    MocapSample,
    RollingEstimator,
    ThetaEstimator,
    vertical_rate,
)
from rqd.pipeline.derived import Estimate
from rqd.pipeline.ports import Snapshot

MocapArrival = tuple[float, MocapSample]
"""A mocap sample with its arrival time on the daemon's clock [s]."""
RESEAT_SAMPLES = 8
"""Mocap samples kept to start the filter afresh on standing up (80 ms at 100 Hz)."""


@dataclass(frozen=True)
class Fused:
    """The tick's estimate and, when the EKF is in charge of the pose, its verdict."""

    estimate: Estimate | None
    ekf_in_charge: bool = False
    """True while the pose is the EKF's (mocap source, upright)."""
    pose_ok: bool = True
    """False: the EKF is in charge and not healthy: the core must see no pose."""
    problem: str = ""
    """Why the pose is not usable (the EKF's reasons)."""
    health: Health | None = None


class Fusion:
    """The pose source of one vehicle (see the module docstring)."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.enabled = cfg.estimator.pose_source == "mocap"
        self.ekf = RollingEstimator(cfg.estimator, cfg.vehicle)
        self.theta = ThetaEstimator(cfg.estimator.theta)
        self._theta_t = -math.inf
        self._recent: deque[MocapArrival] = deque(maxlen=RESEAT_SAMPLES)
        self._in_band = False
        self.reseats = 0
        """Times the filter started afresh on standing up."""
        self._wheel_t = -math.inf
        self._att_t = -math.inf
        self._forward_due = -math.inf
        self._unsent: list[MocapSample] = []
        self.gate = MocapGate(cfg.estimator)
        """What may reach the flight controller: only poses consistent with the vehicle's."""
        self.refused: dict[str, int] = {}
        """Mocap samples the filter refused, by the first word of the reason."""
        self.last_refusal = ""

    def mocap(self, samples: Sequence[MocapArrival]) -> None:
        """Feed mocap samples (in arrival order)."""
        if not self.enabled:
            return
        for arrival, s in samples:
            valid = self.gate.offer(s)
            if valid:
                self._recent.append((arrival, s))  # the filter restarts on these only
            if self._in_band:  # the EKF in charge: it must accept the pose too
                valid = self._feed(arrival, s) and valid
            if valid:
                self._unsent.append(s)

    def _feed(self, arrival: float, s: MocapSample) -> bool:
        u = self.ekf.mocap(arrival, s)
        if not u.accepted and u.reason not in ("gated", "reinitialised"):
            key = u.reason.split(":", 1)[0]
            self.refused[key] = self.refused.get(key, 0) + 1
            self.last_refusal = u.reason
        return u.accepted

    def _theta(self, now: float, snap: Snapshot, base: Estimate | None) -> Estimate | None:
        att = snap.attitude
        if att is not None and att.t > self._theta_t:
            self._theta_t = att.t
            self.theta.update(att.t, att.quaternion, att.rates)
        ts = self.theta.state(now)
        if base is None:
            return None
        if ts is None or ts.stale:
            return replace(base, theta_fresh=False)
        return replace(base, theta=ts.theta, theta_rate=ts.theta_rate)

    def forward(self) -> tuple[MocapSample, ...]:
        """The mocap poses to send the flight controller's EKF now: of those that arrived since
        the last call, the first at or after each ``1 / estimator.forward_rate`` step of capture
        time (so the rate holds on average even when the tick is slower than it, e.g. 20 Hz
        flying; never a burst after a gap)."""
        rate = self.cfg.estimator.forward_rate
        unsent, self._unsent = self._unsent, []
        if rate <= 0 or not unsent:
            return ()
        period = 1.0 / rate
        out = []
        for s in unsent:
            due = self._forward_due
            if s.t >= due - 1e-9 or s.t < due - 2.0:  # due, or the sender's clock jumped back
                out.append(s)
                self._forward_due = s.t + period if s.t - due > period or s.t < due - 2.0 \
                    else due + period
        return tuple(out)

    def step(self, now: float, snap: Snapshot, base: Estimate | None, rolling: bool) -> Fused:
        """Feed what is new in ``snap`` and return the tick's estimate at ``now`` [s];
        ``rolling``: the vehicle is in mode rolling (the core's state before this tick)."""
        base = self._theta(now, snap, base)
        if not self.enabled:
            return Fused(base)
        upright = rolling and base is not None and \
            abs(base.theta - math.pi / 2) < self.cfg.estimator.upright_band
        if upright and not self._in_band:  # rolling starts: afresh from the recent mocap
            self.ekf = RollingEstimator(self.cfg.estimator, self.cfg.vehicle)
            self.reseats += 1
            for arrival, s in self._recent:
                self._feed(arrival, s)
            # and the latest wheel and gyro readings even if the last tick saw them: a fresh
            # filter without them is stale, and the pose would drop out for a tick
            self._att_t = self._wheel_t = -math.inf
        self._in_band = upright
        ekf = self.ekf
        att = snap.attitude
        if not upright:
            if att is not None:
                self._att_t = att.t
            if snap.wheel is not None:
                self._wheel_t = snap.wheel.t
            return Fused(base)
        if att is not None and att.t > self._att_t:
            self._att_t = att.t
            ekf.gyro(att.t, vertical_rate(att.quaternion, att.rates))
        w = snap.wheel
        if w is not None and w.t > self._wheel_t:
            self._wheel_t = w.t
            ekf.odometry(w.t, w.omega)
        health = ekf.health(now)
        assert base is not None
        st = ekf.state(now)
        if not health.ok or st is None:
            return Fused(base, True, False,
                         "estimator " + health.verdict + ": " + "; ".join(health.reasons),
                         health)
        est = replace(base, t=now, x=st.x, y=st.y, heading=st.yaw, speed=st.v,
                      yaw_rate=st.yaw_rate)
        return Fused(est, True, True, "", health)
