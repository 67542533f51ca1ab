"""State estimation for rolling and transitions. Pure: no I/O, time is an argument, numpy only.

Rolling EKF (:class:`RollingEstimator`)
---------------------------------------
State s = [x, y, psi, v, r, b] in world ENU: position x, y [m]; heading psi [rad] (direction of
body x on the floor, counter-clockwise from east, wrapped to [-pi, pi)); rolling speed v [m/s]
along psi (signed); yaw rate r [rad/s]; gyro bias b [rad/s] of the vertical-rate reading.

Process (unicycle, continuous): x' = v cos psi, y' = v sin psi, psi' = r, v' = w_a, r' = w_al,
b' = w_b, with white w_a, w_al, w_b of PSDs ``accel_psd`` [m^2/s^3], ``yaw_accel_psd``
[rad^2/s^3], ``bias_psd`` [rad^2/s^3]. The mean is integrated exactly for constant v, r over a
step (chord of the arc); Q is the integral of Phi G Qc G^T Phi^T to third order in dt (exact for
the (psi, r) and (v, along-track) chains). Steps longer than ``max_step`` are sub-stepped.

Measurements:
  (a) mocap pose z = [x, y, psi] (delayed; heading from the quaternion), R = diag(sp^2, sp^2,
      spsi^2); the heading innovation is wrapped;
  (b) wheel odometry z = v = w_w R_w (:func:`rqd.controllers.wheel.ground_speed`), R = sv^2;
  (c) gyro z = r + b, the world-vertical component of the body rates (:func:`vertical_rate`;
      upright this is the body-y gyro, so b is that gyro's bias), R = sg^2.
Updates use the Joseph form and are gated by the chi-square value of the normalised innovation
squared (NIS); a gated sample leaves the state untouched and is counted. Except the gyro:
past its gate it is a manoeuvre (a yaw acceleration beyond what ``yaw_accel_psd`` allows, as
when the vehicle pivots round at 20-30 rad/s^2 to reverse on a line), not an outlier, so the
yaw-rate variance grows until the innovation sits on the gate and the sample is fused
(``manoeuvres`` counts them). Gating it instead froze the rate, the heading ran away and the
mocap was gated next: the filter locked itself out within 0.15 s. While a source is
missing nothing but the process noise acts, so the covariance grows as the model says. Inputs
that are non-finite or beyond the configured limits are refused with a reason, never raised.
The covariance is kept symmetric and bounded (a row/column whose variance exceeds the square
of its input limit is scaled down, which keeps it PSD).

Delay compensation: buffer and replay. Every fused event (its time, its measurement, the
state and covariance after it) is kept for ``history`` seconds. A mocap pose captured at t_c
rolls the filter back to the last event at or before t_c, is fused there (gated against the
state at its own time) and the events after t_c are fused again, so later odometry and gyro
are re-linearised about the corrected state. Chosen over state augmentation because it is
exact for this EKF at any latency, copes with jittered, variable and out-of-order stamps (any
source, anywhere inside the history), and keeps the filter at 6 states: augmentation (cloning
the pose at each capture instant) needs the capture instants known when they happen, which
sender-clock stamps that arrive 10-50 ms later do not give, and grows every 400 Hz update by 3
states per mocap sample in flight. Replay costs time linear in the events inside the latency
window, only when a mocap sample arrives. Measured with ``python -m rqd.bench.estimator`` on
this shared 2-core machine (200 Hz wheel + 200 Hz gyro, 100 Hz mocap), medians: predict
16 us, odometry update 31 us (with its predict), gyro update 20 us; mocap update with replay
165 us at 20 ms latency (6 events replayed; 1.7 % of one core at 100 Hz) and 390-450 us at
50 ms (18 events). Accuracy (tests/test_estimator.py: 1 mm / 0.5 deg mocap at 100 Hz,
20 ms latency, a biased gyro): position RMS 0.21 mm, yaw 0.06 deg, speed 1.3 mm/s; fused at
arrival instead, the error is about v times the latency (2 / 6 / 10 mm at 10 / 30 / 50 ms
against 0.17 mm compensated).

Clock: mocap stamps are on the sender's clock. ``mocap_clock = "synced"``: stamps are capture
times on the daemon's clock; the latency is estimated from arrival - stamp (running minimum
over ``clock_window`` and a smoothed mean) and samples outside [latency_min, latency_max] are
refused. ``"unsynced"``: the offset is the windowed minimum of arrival - stamp minus
``mocap_latency_nominal`` (the fastest sample is assumed to have taken the nominal latency);
``reject_streak`` samples in a row that look older than ``latency_max`` mean the sender's clock
jumped, and the offset is learnt again.

Health (:meth:`RollingEstimator.health`): per source age, counts, mean NIS per dof over a
window; covariance trace and 1-sigmas; a verdict ``ok`` / ``stale`` / ``diverged`` with
reasons. Stale: not initialised, a source older than its timeout, or the position / yaw
1-sigma above its limit. Diverged: the mean mocap NIS above ``nis_diverged``, half of
``reject_streak`` gated mocap samples in a row, or a recent re-initialisation: a run of
``reject_streak`` gated samples means the filter lost the vehicle, so it re-seats the pose on
mocap and reports diverged for ``reset_hold`` seconds. It re-seats only at the end of a
:class:`ConsistentRun` (``restart_samples`` in a row from one consistent source within
``restart_window``): never on a lone outlier, and not while a second consistent source
disagrees. :class:`MocapGate` is the same test for the poses forwarded to the flight
controller, in every mode: only poses consistent with the last one forwarded go on.

Transitions (:class:`ThetaEstimator`): a 2-state Kalman filter [theta, theta rate] (white
angular acceleration) fed by theta = atan2(y_b . up, z_b . up) from the FC's attitude and its
exact rate from the body rates (:func:`theta_and_rate`), gated, extrapolated to the tick time.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rqd.config.estimator import Estimator as EstimatorConfig
from rqd.config.estimator import Theta as ThetaConfig
from rqd.config.vehicle import Vehicle
from rqd.controllers import wheel as gear
from rqd.controllers.base import wrap_angle

F64 = NDArray[np.float64]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Source = Literal["mocap", "odometry", "gyro"]
SOURCES: tuple[Source, ...] = ("mocap", "odometry", "gyro")

N = 6
IX, IY, IPSI, IV, IR, IB = range(N)
_MOCAP, _ODOM, _GYRO, _PREDICT = 0, 1, 2, 3
_KIND: dict[int, Source] = {_MOCAP: "mocap", _ODOM: "odometry", _GYRO: "gyro"}
_T_LIMIT = 1e12
"""|t| above this [s] is not a clock reading."""
_MAX_SUBSTEPS = 64
_QUAT_TOL = 0.01
"""A mocap quaternion's norm may be off 1 by this much (then it is normalised)."""
_LATENCY_ALPHA = 0.02
"""Smoothing of the mean-latency estimate (about 50 samples)."""
_EYE = np.eye(N)
_H_ODOM = np.zeros(N)
_H_ODOM[IV] = 1.0
_H_GYRO = np.zeros(N)
_H_GYRO[IR] = 1.0
_H_GYRO[IB] = 1.0


# --------------------------------------------------------------------------- geometry helpers

def heading(q: Sequence[float]) -> float:
    """Direction of body x on the floor [rad] for quaternion q = [w, x, y, z] (body FLU ->
    world ENU), counter-clockwise from east."""
    w, x, y, z = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def vertical_rate(q: Sequence[float], rates: Sequence[float]) -> float:
    """World-vertical component [rad/s] of body rates (p, q, r) [rad/s] at attitude q."""
    w, x, y, z = (float(c) for c in q)
    p, qq, r = (float(c) for c in rates)
    # third row of the rotation matrix body -> world
    return (2.0 * (x * z - w * y) * p + 2.0 * (y * z + w * x) * qq
            + (1.0 - 2.0 * (x * x + y * y)) * r)


def theta_and_rate(q: Sequence[float], rates: Sequence[float]) -> tuple[float, float]:
    """Pivot angle theta = atan2(y_b . up, z_b . up) [rad] and its time derivative [rad/s].

    With u = world up in body axes, u' = u x omega, so theta' = p - u_x (u_y q + u_z r) /
    (u_y^2 + u_z^2); it is p when body x is horizontal. Near body x vertical (theta undefined)
    the rate falls back to p.
    """
    w, x, y, z = (float(c) for c in q)
    p, qq, r = (float(c) for c in rates)
    ux = 2.0 * (x * z - w * y)
    uy = 2.0 * (y * z + w * x)
    uz = 1.0 - 2.0 * (x * x + y * y)
    theta = math.atan2(uy, uz)
    d = uy * uy + uz * uz
    rate = p - ux * (uy * qq + uz * r) / d if d > 1e-6 else p
    return theta, rate


# --------------------------------------------------------------------------- inputs / outputs

@dataclass(frozen=True, slots=True)
class MocapSample:
    """A motion-capture pose: ``t`` [s] on the sender's clock, position ENU [m], orientation
    quaternion [w, x, y, z] (body FLU -> world ENU, unit)."""

    t: float
    position: Vec3
    orientation: Quat


def parse_mocap(obj: Any) -> MocapSample:
    """The ``rqd/<vid>/mocap`` JSON object ``{t, position: [x, y, z], orientation: [w, x, y,
    z]}`` as a sample; ValueError naming what is wrong. The quaternion is normalised."""
    if not isinstance(obj, dict):
        raise ValueError(f"mocap: expected a JSON object, got {type(obj).__name__}")
    extra = set(obj) - {"t", "position", "orientation"}
    if extra:
        raise ValueError(f"mocap: unknown field(s) {', '.join(sorted(map(str, extra)))}")

    def num(v: Any, what: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"mocap: {what} must be a number, got {v!r}")
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"mocap: {what} must be finite, got {v!r}")
        return f

    def vec(key: str, n: int) -> list[float]:
        v = obj.get(key)
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ValueError(f"mocap: {key} must be a list of {n} numbers, got {v!r}")
        return [num(c, f"{key}[{i}]") for i, c in enumerate(v)]

    if "t" not in obj:
        raise ValueError("mocap: missing field t")
    t = num(obj["t"], "t")
    p = vec("position", 3)
    q = vec("orientation", 4)
    n = math.sqrt(sum(c * c for c in q))
    if not abs(n - 1.0) <= _QUAT_TOL:
        raise ValueError(f"mocap: orientation must be a unit quaternion, norm is {n:.6g}")
    return MocapSample(t, (p[0], p[1], p[2]), (q[0] / n, q[1] / n, q[2] / n, q[3] / n))


@dataclass(frozen=True, slots=True)
class Update:
    """Outcome of feeding one measurement.

    accepted: fused. reason: "ok", "initialised", "reinitialised", "gated" (an outlier,
    counted), "invalid: ...", "too old", "clock: ...", "duplicate" (a sample of this source
    with this time was already fused), "not initialised"; the theta filter also says "out of
    order". nis: normalised innovation squared (nan if not computed). replayed:
    later events fused again (delay compensation). t: the measurement's time on the daemon's
    clock [s] (for mocap, the capture time after clock correction).
    """

    accepted: bool
    reason: str
    nis: float = math.nan
    replayed: int = 0
    t: float = math.nan


@dataclass(frozen=True, slots=True)
class RollingState:
    """The rolling state at ``t`` [s]: x, y [m], yaw (heading) [rad], v [m/s], yaw_rate r
    [rad/s], gyro_bias [rad/s], cov the 6x6 covariance in the order [x, y, yaw, v, r, b]."""

    t: float
    x: float
    y: float
    yaw: float
    v: float
    yaw_rate: float
    gyro_bias: float
    cov: F64

    @property
    def std(self) -> F64:
        """1-sigmas of [x, y, yaw, v, r, b]."""
        out: F64 = np.sqrt(np.maximum(np.diag(self.cov), 0.0))
        return out

    def mpc(self) -> F64:
        """The rolling MPC's state [p_x, p_y, v, yaw]."""
        return np.array([self.x, self.y, self.v, self.yaw])


@dataclass
class SourceStats:
    """Counters of one source."""

    accepted: int = 0
    rejected: int = 0
    """gated outliers"""
    invalid: int = 0
    late: int = 0
    """older than the replay history, or a stamp ahead of the daemon clock"""
    duplicates: int = 0


@dataclass(frozen=True)
class Health:
    """Estimator health at ``t`` [s] for the core (diverged or stale: treat like a lost link).

    verdict: "ok", "stale" or "diverged" (diverged wins); reasons: why not ok. ages [s] since
    the last accepted sample per source (inf: never). nis_mean: mean NIS per dof over the
    window of accepted updates per source (1 for a consistent filter; nan: none yet).
    latency [s]: smoothed mocap arrival - capture time; latency_min [s] its windowed minimum;
    clock_offset [s]: added to sender stamps (0 when synced).
    """

    t: float
    initialised: bool
    verdict: Literal["ok", "stale", "diverged"]
    reasons: tuple[str, ...]
    ages: dict[str, float]
    nis_mean: dict[str, float]
    counts: dict[str, SourceStats]
    cov_trace: float
    position_std: float
    yaw_std: float
    latency: float
    latency_min: float
    clock_offset: float
    resets: int

    @property
    def ok(self) -> bool:
        """Usable by the controllers."""
        return self.verdict == "ok"

    def as_json(self) -> dict[str, Any]:
        """For the state message (non-finite numbers as None)."""
        def n(v: float) -> float | None:
            return v if math.isfinite(v) else None
        return {"verdict": self.verdict, "reasons": list(self.reasons),
                "initialised": self.initialised,
                "ages": {k: n(v) for k, v in self.ages.items()},
                "nis_mean": {k: n(v) for k, v in self.nis_mean.items()},
                "counts": {k: vars(c).copy() for k, c in self.counts.items()},
                "cov_trace": n(self.cov_trace), "position_std": n(self.position_std),
                "yaw_std": n(self.yaw_std), "latency": n(self.latency),
                "latency_min": n(self.latency_min), "clock_offset": n(self.clock_offset),
                "resets": self.resets}


# --------------------------------------------------------------------------- the filter steps

def _step(x: F64, p: F64, dt: float, qa: float, qr: float, qb: float) -> tuple[F64, F64]:
    """One prediction step of dt [s] (dt > 0): the unicycle's mean and covariance."""
    psi, v, r = float(x[IPSI]), float(x[IV]), float(x[IR])
    h = 0.5 * r * dt
    if abs(h) < 1e-4:
        s = 1.0 - h * h / 6.0
        ds = -h / 3.0
    else:
        s = math.sin(h) / h
        ds = (h * math.cos(h) - math.sin(h)) / (h * h)
    c, sn = math.cos(psi + h), math.sin(psi + h)
    dx, dy = v * dt * s * c, v * dt * s * sn
    xn = x.copy()
    xn[IX] += dx
    xn[IY] += dy
    xn[IPSI] = wrap_angle(psi + r * dt)
    f = _EYE.copy()
    f[IX, IPSI] = -dy
    f[IY, IPSI] = dx
    f[IX, IV] = dt * s * c
    f[IY, IV] = dt * s * sn
    f[IX, IR] = 0.5 * v * dt * dt * (ds * c - s * sn)
    f[IY, IR] = 0.5 * v * dt * dt * (ds * sn + s * c)
    f[IPSI, IR] = dt
    d2, d3 = 0.5 * dt * dt, dt * dt * dt / 3.0
    pn: F64 = f @ p @ f.T
    # + Q, written into place
    pn[IV, IV] += qa * dt
    pn[IR, IR] += qr * dt
    pn[IB, IB] += qb * dt
    a = qa * c * d2
    pn[IX, IV] += a
    pn[IV, IX] += a
    a = qa * sn * d2
    pn[IY, IV] += a
    pn[IV, IY] += a
    a = qr * d2
    pn[IPSI, IR] += a
    pn[IR, IPSI] += a
    pn[IX, IX] += qa * c * c * d3
    pn[IY, IY] += qa * sn * sn * d3
    a = qa * c * sn * d3
    pn[IX, IY] += a
    pn[IY, IX] += a
    pn[IPSI, IPSI] += qr * d3
    return xn, pn


def _update_pose(x: F64, p: F64, z: Sequence[float], rdiag: F64, rmat: F64,
                 gate: float) -> tuple[bool, float, F64, F64]:
    """Fuse z = [x, y, psi] (R = rmat = diag(rdiag)); (accepted, NIS, state, covariance)."""
    nu = np.array([z[0] - x[IX], z[1] - x[IY], wrap_angle(z[2] - float(x[IPSI]))])
    s = p[:3, :3] + rmat
    si = np.linalg.inv(s)
    nis = float(nu @ si @ nu)
    if not nis <= gate:
        return False, nis, x, p
    k = p[:, :3] @ si
    xn = x + k @ nu
    xn[IPSI] = wrap_angle(float(xn[IPSI]))
    a = _EYE.copy()
    a[:, :3] -= k
    pn: F64 = a @ p @ a.T + (k * rdiag) @ k.T
    return True, nis, xn, pn


def _update_scalar(x: F64, p: F64, hv: F64, z: float, r: float,
                   gate: float) -> tuple[bool, float, F64, F64]:
    """Fuse scalar z = hv . x; (accepted, NIS, state, covariance)."""
    ph = p @ hv
    s = float(hv @ ph) + r
    nu = z - float(hv @ x)
    nis = nu * nu / s
    if not nis <= gate:
        return False, nis, x, p
    k = ph / s
    xn = x + k * nu
    xn[IPSI] = wrap_angle(float(xn[IPSI]))
    kc = k[:, None]
    a = _EYE - kc * hv
    pn: F64 = a @ p @ a.T + (r * kc) * k
    return True, nis, xn, pn


@dataclass
class _Event:
    t: float
    kind: int
    z: tuple[float, ...]
    x: F64
    p: F64


class _WindowMin:
    """Minimum of (time, value) pairs over the last ``window`` seconds of time."""

    def __init__(self, window: float) -> None:
        self.window = window
        self._q: deque[tuple[float, float]] = deque()

    def add(self, t: float, v: float) -> float:
        q = self._q
        while q and q[-1][1] >= v:
            q.pop()
        q.append((t, v))
        while q[0][0] < t - self.window:
            q.popleft()
        return q[0][1]

    @property
    def value(self) -> float:
        return self._q[0][1] if self._q else math.nan


# --------------------------------------------------------------------------- rolling EKF

class ConsistentRun:
    """Where to restart after a divergence: ``n`` samples within ``window`` [s], each within
    ``speed`` [m/s] x dt + ``margin`` [m] of the one before it in its run (one source), and
    no other run of ``n // 2`` or more in the window (two consistent sources on one key, as a
    mislabelled rigid body makes: ambiguous, no restart). A lone outlier never restarts."""

    MAX_RUNS = 8

    def __init__(self, n: int, window: float, speed: float, margin: float) -> None:
        self.n, self.window, self.speed, self.margin = n, window, speed, margin
        self._runs: list[list[tuple[float, float, float, float]]] = []

    def clear(self) -> None:
        """Forget the candidate runs (a sample was accepted the normal way)."""
        self._runs = []

    def offer(self, t: float, x: float, y: float, z: float = 0.0) -> bool:
        """A sample at t [s] (x, y, z [m]); True when it completes a restart run."""
        old = t - self.window
        runs = [[s for s in r if s[0] >= old] for r in self._runs]
        runs = [r for r in runs if r]
        best: list[tuple[float, float, float, float]] | None = None
        best_d = math.inf
        for r in runs:
            lt, lx, ly, lz = r[-1]
            d = math.sqrt((x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2)
            if d <= self.speed * max(t - lt, 0.0) + self.margin and d < best_d:
                best, best_d = r, d
        if best is None:
            best = []
            runs.append(best)
            if len(runs) > self.MAX_RUNS:
                runs.sort(key=len)
                runs.pop(0)
        best.append((t, x, y, z))
        self._runs = runs
        if len(best) >= self.n:
            rivals = [r for r in runs if r is not best and len(r) >= max(2, self.n // 2)]
            if not rivals:
                self._runs = []
                return True
        return False


class MocapGate:
    """Which mocap samples are the vehicle's (the poses forwarded to the flight controller):
    within ``speed`` x dt + ``margin`` of the last one through; when none has passed for
    ``timeout`` [s] (or at the start), only the end of a :class:`ConsistentRun` passes."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.speed, self.margin = cfg.forward_gate_speed, cfg.forward_gate_margin
        self.timeout = cfg.forward_gate_timeout
        self.run = ConsistentRun(cfg.restart_samples, cfg.restart_window, self.speed,
                                 self.margin)
        self._last: tuple[float, float, float, float] | None = None
        self.refused = 0
        self.restarts = 0

    def offer(self, s: MocapSample) -> bool:
        """True: ``s`` is the vehicle's (forward it); False: refused (counted)."""
        t = s.t
        x, y, z = (float(c) for c in s.position)
        if not all(math.isfinite(v) for v in (t, x, y, z)):
            self.refused += 1
            return False
        last = self._last
        if last is not None and 0.0 <= t - last[0] <= self.timeout:
            d = math.sqrt((x - last[1]) ** 2 + (y - last[2]) ** 2 + (z - last[3]) ** 2)
            if d <= self.speed * (t - last[0]) + self.margin:
                self._last = (t, x, y, z)
                self.run.clear()
                return True
        elif self.run.offer(t, x, y, z):
            self._last = (t, x, y, z)
            self.restarts += 1
            return True
        else:
            self.refused += 1
            return False
        # refused while tracking: candidate runs start only once tracking is lost
        self.refused += 1
        return False


class RollingEstimator:
    """The rolling-state EKF (see the module docstring). Feed measurements in any order of
    arrival with their times on the daemon's clock; read :meth:`state` at the tick time."""

    def __init__(self, cfg: EstimatorConfig, vehicle: Vehicle) -> None:
        self.cfg = cfg
        self.vehicle = vehicle
        self._r_pose = np.array([cfg.mocap_position_std ** 2, cfg.mocap_position_std ** 2,
                                 cfg.mocap_yaw_std ** 2])
        self._r_pose_m = np.diag(self._r_pose)
        self._var_max = np.array([cfg.position_limit ** 2, cfg.position_limit ** 2,
                                  math.pi ** 2, cfg.speed_limit ** 2, cfg.rate_limit ** 2,
                                  cfg.rate_limit ** 2])
        self._lim = np.array([cfg.position_limit, cfg.position_limit, math.inf,
                              cfg.speed_limit, cfg.rate_limit, cfg.rate_limit])
        self._lim_l: list[float] = self._lim.tolist()
        self._var_max_l: list[float] = self._var_max.tolist()
        self._hist: list[_Event] = []
        self._times: list[float] = []
        self._last_t: dict[Source, float] = {}
        self._accepted_t: dict[Source, float] = {}
        self.stats: dict[Source, SourceStats] = {s: SourceStats() for s in SOURCES}
        self._nis: dict[Source, deque[float]] = {s: deque(maxlen=cfg.nis_window)
                                                 for s in SOURCES}
        self._streak = 0
        self._run = ConsistentRun(cfg.restart_samples, cfg.restart_window,
                                  cfg.forward_gate_speed, cfg.forward_gate_margin)
        self._reset_t = -math.inf
        self.resets = 0
        self.manoeuvres = 0
        """Gyro samples beyond the gate fused with a grown yaw-rate variance (hard yaw
        accelerations: the yaw_accel_psd model's limit)."""
        self._replaying = False
        self._dmin = _WindowMin(cfg.clock_window)
        self._dmean = math.nan
        self._offset = 0.0
        self._late_streak = 0

    # ------------------------------------------------------------------ set-up

    @property
    def initialised(self) -> bool:
        """True once a pose is known (first mocap or :meth:`reset`)."""
        return bool(self._hist)

    def reset(self, t: float, x: float, y: float, yaw: float, v: float = 0.0,
              yaw_rate: float = 0.0, gyro_bias: float = 0.0,
              std: Sequence[float] | None = None) -> None:
        """Start over at time t [s] from this state; ``std`` the 1-sigmas of [x, y, yaw, v, r,
        b] (default: mocap noise for the pose, the configured initial sigmas for the rest)."""
        c = self.cfg
        sd = (np.asarray(std, dtype=float) if std is not None else
              np.array([c.mocap_position_std, c.mocap_position_std, c.mocap_yaw_std,
                        c.init_speed_std, c.init_yaw_rate_std, c.init_bias_std]))
        s = np.array([x, y, wrap_angle(yaw), v, yaw_rate, gyro_bias], dtype=float)
        if sd.shape != (N,) or not (np.all(np.isfinite(sd)) and np.all(np.isfinite(s))):
            raise ValueError("reset: state and std must be 6 finite numbers")
        self._hist = [_Event(t, _PREDICT, (), self._clamp(s),
                             self._bound(np.diag(sd * sd), symmetrise=True))]
        self._times = [t]
        self._streak = 0
        self._last_t.clear()

    # ------------------------------------------------------------------ measurements

    def mocap(self, arrival: float, sample: MocapSample) -> Update:
        """A mocap sample that arrived at ``arrival`` [s, daemon clock]."""
        c = self.cfg
        st = self.stats["mocap"]
        why = self._bad_time(arrival) or self._bad_time(sample.t)
        if why:
            st.invalid += 1
            return Update(False, why)
        d = arrival - sample.t
        dmin = self._dmin.add(arrival, d)
        self._offset = 0.0 if c.mocap_clock == "synced" else dmin - c.mocap_latency_nominal
        t_cap = sample.t + self._offset
        lat = arrival - t_cap
        if lat < c.latency_min:
            st.late += 1
            return Update(False, f"clock: stamp {-lat:.3g} s ahead of the daemon clock "
                                 "(sender clock not synced?)", t=t_cap)
        if lat > c.latency_max:
            st.late += 1
            self._late_streak += 1
            if c.mocap_clock == "unsynced" and self._late_streak >= c.reject_streak:
                self._dmin = _WindowMin(c.clock_window)  # the sender's clock jumped: re-learn
                self._late_streak = 0
            return Update(False, f"too old: latency {lat:.3g} s > {c.latency_max:.3g} s",
                          t=t_cap)
        self._late_streak = 0
        self._dmean = lat if not math.isfinite(self._dmean) else (
            self._dmean + _LATENCY_ALPHA * (lat - self._dmean))
        if not c.delay_compensation:
            t_cap = arrival
        try:
            yaw = heading(sample.orientation)
            px, py = float(sample.position[0]), float(sample.position[1])
        except (TypeError, ValueError, IndexError, OverflowError):
            yaw = px = py = math.nan
        if not (math.isfinite(yaw) and math.isfinite(px) and math.isfinite(py)):
            st.invalid += 1
            return Update(False, "invalid: non-finite pose", t=t_cap)
        if max(abs(px), abs(py)) > c.position_limit:
            st.invalid += 1
            return Update(False, f"invalid: position beyond {c.position_limit:g} m", t=t_cap)
        return self.mocap_at(t_cap, px, py, yaw)

    def mocap_at(self, t: float, x: float, y: float, yaw: float) -> Update:
        """A mocap pose (x, y [m], heading yaw [rad]) captured at t [s, daemon clock]."""
        c = self.cfg
        st = self.stats["mocap"]
        why = self._bad_time(t)
        if not why and not all(math.isfinite(v) for v in (x, y, yaw)):
            why = "invalid: non-finite pose"
        if not why and max(abs(x), abs(y)) > c.position_limit:
            why = f"invalid: position beyond {c.position_limit:g} m"
        if why:
            st.invalid += 1
            return Update(False, why, t=t)
        if not self._hist:
            self.reset(t, x, y, yaw)
            self._last_t["mocap"] = t
            self._note("mocap", t, True, math.nan, 3)
            return Update(True, "initialised", t=t)
        res = self._fuse(_MOCAP, t, (x, y, wrap_angle(yaw)))
        if res.reason == "gated":
            self._streak += 1
            # lost: re-seat on mocap, but only at the end of a run of consistent samples from
            # one source (never on a lone outlier, never while two sources disagree)
            if self._run.offer(t, x, y) and self._streak >= c.reject_streak:
                self.reinitialise(t, x, y, yaw)
                return Update(True, "reinitialised", res.nis, t=t)
        elif res.accepted:
            self._streak = 0
            self._run.clear()
        return res

    def odometry(self, t: float, wheel_omega: float) -> Update:
        """Wheel spin rate w_w [rad/s] (at the wheel, positive rolling forward) at t [s]; a
        servo shaft speed goes through :func:`rqd.controllers.wheel.wheel_speed` first."""
        v = gear.ground_speed(self.vehicle, wheel_omega) if math.isfinite(wheel_omega) \
            else math.nan
        why = self._bad_time(t)
        if not why and not (math.isfinite(v) and abs(v) <= self.cfg.speed_limit):
            why = f"invalid: wheel speed {wheel_omega!r} rad/s"
        if why:
            self.stats["odometry"].invalid += 1
            return Update(False, why, t=t)
        return self._fuse(_ODOM, t, (v,))

    def gyro(self, t: float, rate: float) -> Update:
        """Vertical gyro rate [rad/s] (:func:`vertical_rate` of the FC's body rates) at t."""
        why = self._bad_time(t)
        if not why and not (math.isfinite(rate) and abs(rate) <= self.cfg.rate_limit):
            why = f"invalid: gyro rate {rate!r} rad/s"
        if why:
            self.stats["gyro"].invalid += 1
            return Update(False, why, t=t)
        return self._fuse(_GYRO, t, (rate,))

    def predict(self, t: float) -> None:
        """Commit the prediction to t [s] (optional: :meth:`state` predicts without it)."""
        if not self._hist or self._bad_time(t) or t <= self._times[-1]:
            return
        e = self._hist[-1]
        x, p = self._predict(e.x, e.p, t - e.t)
        self._append(_Event(t, _PREDICT, (), x, p))

    def reinitialise(self, t: float, x: float, y: float, yaw: float) -> None:
        """Re-seat the pose on a mocap pose at t (the filter lost it): keep v, r, b and their
        covariance, forget the history, report diverged for ``reset_hold`` seconds."""
        if not self._hist:
            self.reset(t, x, y, yaw)
        else:
            last = self.state(t)
            assert last is not None
            p = last.cov.copy()
            p[:3, :] = 0.0
            p[:, :3] = 0.0
            p[:3, :3] = np.diag(self._r_pose)
            s = np.array([x, y, wrap_angle(yaw), last.v, last.yaw_rate, last.gyro_bias])
            self._hist = [_Event(t, _PREDICT, (), self._clamp(s), p)]
            self._times = [t]
        self._streak = 0
        self._reset_t = t
        self.resets += 1
        self._nis["mocap"].clear()
        self._accepted_t["mocap"] = max(self._accepted_t.get("mocap", -math.inf), t)

    # ------------------------------------------------------------------ outputs

    def state(self, t: float | None = None) -> RollingState | None:
        """The estimate predicted to t [s] (default: the newest event), None before the first
        pose. Does not change the filter."""
        if not self._hist:
            return None
        if t is None or self._bad_time(t):
            e = self._hist[-1]
            x, p, te = e.x, e.p, e.t
        else:
            i = bisect.bisect_right(self._times, t)
            e = self._hist[max(i - 1, 0)]
            x, p = self._predict(e.x, e.p, t - e.t)
            te = t
        return RollingState(te, float(x[IX]), float(x[IY]), float(x[IPSI]), float(x[IV]),
                            float(x[IR]), float(x[IB]), p.copy())

    def health(self, now: float) -> Health:
        """Ages, counters, NIS, covariance and the verdict at ``now`` [s]."""
        c = self.cfg
        stale: list[str] = []
        div: list[str] = []
        ages: dict[str, float] = {
            s: now - self._accepted_t[s] if s in self._accepted_t else math.inf
            for s in SOURCES}
        nis: dict[str, float] = {s: (sum(d) / len(d) if d else math.nan)
                                 for s, d in self._nis.items()}
        st = self.state(now)
        if st is None:
            stale.append("not initialised (no mocap yet)")
            trace = pstd = ystd = math.inf
        else:
            trace = float(np.trace(st.cov))
            pstd = math.sqrt(max(float(st.cov[IX, IX] + st.cov[IY, IY]), 0.0))
            ystd = math.sqrt(max(float(st.cov[IPSI, IPSI]), 0.0))
            if not (np.all(np.isfinite(st.cov)) and np.all(np.isfinite(st.mpc()))):
                div.append("non-finite state")
            if pstd > c.max_position_std:
                stale.append(f"position std {pstd:.3g} m > {c.max_position_std:g} m")
            if ystd > c.max_yaw_std:
                stale.append(f"yaw std {ystd:.3g} rad > {c.max_yaw_std:g} rad")
        lims: tuple[tuple[str, float], ...] = (
            ("mocap", c.mocap_timeout), ("odometry", c.odometry_timeout),
            ("gyro", c.gyro_timeout))
        for s, lim in lims:
            if not ages[s] <= lim:
                stale.append(f"{s} age {ages[s]:.3g} s > {lim:g} s")
        dm = self._nis["mocap"]
        if len(dm) >= max(2, c.nis_window // 2) and nis["mocap"] > c.nis_diverged:
            div.append(f"mocap NIS mean {nis['mocap']:.3g} > {c.nis_diverged:g}")
        if self._streak >= max(1, c.reject_streak // 2):
            div.append(f"mocap gated {self._streak} times in a row")
        if now - self._reset_t < c.reset_hold:
            div.append(f"re-initialised on mocap {now - self._reset_t:.3g} s ago")
        verdict: Literal["ok", "stale", "diverged"] = (
            "diverged" if div else "stale" if stale else "ok")
        dmin = self._dmin.value
        return Health(now, self.initialised, verdict, tuple(div + stale), ages, nis,
                      {s: SourceStats(**vars(v)) for s, v in self.stats.items()},
                      trace, pstd, ystd, self._dmean,
                      dmin - self._offset if math.isfinite(dmin) else math.nan,
                      self._offset, self.resets)

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _bad_time(t: float) -> str:
        if not (isinstance(t, (int, float)) and math.isfinite(t) and abs(t) <= _T_LIMIT):
            return f"invalid: time {t!r}"
        return ""

    def _predict(self, x: F64, p: F64, dt: float) -> tuple[F64, F64]:
        c = self.cfg
        if not dt > 0.0:
            return x, p
        dt = min(dt, c.max_coast)
        n = min(_MAX_SUBSTEPS, max(1, math.ceil(dt / c.max_step - 1e-9)))
        h = dt / n
        for _ in range(n):
            x, p = _step(x, p, h, c.accel_psd, c.yaw_accel_psd, c.bias_psd)
        return self._clamp(x), self._bound(p)

    def _clamp(self, x: F64) -> F64:
        """The state inside the input limits (a no-op in normal operation)."""
        lim = self._lim_l
        if all(abs(v) <= m for v, m in zip(x.tolist(), lim, strict=True)):
            return x
        return np.clip(x, -self._lim, self._lim)

    def _bound(self, p: F64, symmetrise: bool = False) -> F64:
        """p with no variance above its limit (rows/columns scaled down: stays PSD)."""
        if symmetrise:
            p = 0.5 * (p + p.T)
        if any(v > m for v, m in zip(p.diagonal().tolist(), self._var_max_l, strict=True)):
            d = np.diag(p)
            sc = np.sqrt(np.minimum(1.0, self._var_max / np.maximum(d, 1e-300)))
            p = p * np.outer(sc, sc)
        return p

    def _apply(self, kind: int, x: F64, p: F64, z: tuple[float, ...]
               ) -> tuple[bool, float, F64, F64]:
        c = self.cfg
        if kind == _MOCAP:
            ok, nis, xn, pn = _update_pose(x, p, z, self._r_pose, self._r_pose_m,
                                           c.gate_mocap)
        elif kind == _ODOM:
            ok, nis, xn, pn = _update_scalar(x, p, _H_ODOM, z[0], c.odometry_std ** 2,
                                             c.gate_odometry)
        elif kind == _GYRO:
            ok, nis, xn, pn = _update_scalar(x, p, _H_GYRO, z[0], c.gyro_std ** 2,
                                             c.gate_gyro)
            if not ok and math.isfinite(nis):
                # a manoeuvre, not an outlier: the gyro is the filter's yaw-rate sensor, and a
                # jump beyond the gate means the vehicle yaw-accelerated harder than
                # yaw_accel_psd says. Gating it would freeze the rate, the heading would run
                # off and the mocap would be gated next (the filter locks out in a fast pivot).
                # So the rate's variance grows until the innovation sits on the gate, and the
                # sample is fused (adaptive process noise, as tracking filters do).
                s_now = float(_H_GYRO @ p @ _H_GYRO) + c.gyro_std ** 2
                p = p.copy()
                p[IR, IR] += s_now * (nis / c.gate_gyro - 1.0)
                ok, nis, xn, pn = _update_scalar(x, p, _H_GYRO, z[0], c.gyro_std ** 2,
                                                 c.gate_gyro * (1.0 + 1e-6))
                if not self._replaying:
                    self.manoeuvres += 1
        else:
            return True, math.nan, x, p
        if ok:
            xn, pn = self._clamp(xn), self._bound(pn, symmetrise=True)
            if not math.isfinite(float(xn.sum()) + float(pn.sum())):
                return False, math.nan, x, p
        return ok, nis, xn, pn

    def _fuse(self, kind: int, t: float, z: tuple[float, ...]) -> Update:
        src = _KIND[kind]
        st = self.stats[src]
        if not self._hist:
            return Update(False, "not initialised", t=t)
        last = self._last_t.get(src, -math.inf)
        i = bisect.bisect_right(self._times, t)
        j = i - 1
        dup = t == last
        while not dup and j >= 0 and self._times[j] == t:
            dup = self._hist[j].kind == kind
            j -= 1
        if dup:
            st.duplicates += 1
            return Update(False, "duplicate", t=t)
        if i == 0:
            st.late += 1
            return Update(False, f"too old: {self._times[0] - t:.3g} s before the history",
                          t=t)
        base = self._hist[i - 1]
        x, p = self._predict(base.x, base.p, t - base.t)
        ok, nis, x, p = self._apply(kind, x, p, z)
        self._last_t[src] = max(last, t)
        dof = 3 if kind == _MOCAP else 1
        if not ok:
            if math.isfinite(nis):
                st.rejected += 1
                return Update(False, "gated", nis, t=t)
            st.invalid += 1
            return Update(False, "invalid: numerical failure", t=t)
        self._note(src, t, True, nis, dof)
        ev = _Event(t, kind, z, x, p)
        replayed = len(self._hist) - i
        if replayed == 0:
            self._append(ev)
            return Update(True, "ok", nis, 0, t)
        self._hist.insert(i, ev)
        self._times.insert(i, t)
        self._replaying = True
        try:
            for j in range(i + 1, len(self._hist)):
                prev, e = self._hist[j - 1], self._hist[j]
                xj, pj = self._predict(prev.x, prev.p, e.t - prev.t)
                _, _, e.x, e.p = self._apply(e.kind, xj, pj, e.z)
        finally:
            self._replaying = False
        self._prune()
        return Update(True, "ok", nis, replayed, t)

    def _note(self, src: Source, t: float, ok: bool, nis: float, dof: int) -> None:
        if ok:
            self.stats[src].accepted += 1
            self._accepted_t[src] = max(self._accepted_t.get(src, -math.inf), t)
            if math.isfinite(nis):
                self._nis[src].append(nis / dof)

    def _append(self, ev: _Event) -> None:
        self._hist.append(ev)
        self._times.append(ev.t)
        self._prune()

    def _prune(self) -> None:
        cut = self._times[-1] - self.cfg.history
        k = bisect.bisect_left(self._times, cut) - 1  # keep one event at or before the cut
        if k > 0:
            del self._hist[:k]
            del self._times[:k]


# --------------------------------------------------------------------------- theta filter

@dataclass(frozen=True, slots=True)
class ThetaState:
    """Pivot angle theta [rad] and its rate [rad/s] at ``t`` [s] with 1-sigmas; ``age`` [s]
    since the last accepted attitude, ``stale`` when older than the timeout."""

    t: float
    theta: float
    theta_rate: float
    theta_std: float
    rate_std: float
    age: float
    stale: bool


def _attitude_norm(t: float, quaternion: Sequence[float],
                   rates: Sequence[float]) -> float | None:
    """The quaternion's norm when the attitude is usable (four finite components of norm
    0.5..2, three finite rates below 1e3 rad/s, a finite time t [s] within range), else None."""
    try:
        if not (len(quaternion) == 4 and len(rates) == 3 and math.isfinite(t)
                and abs(t) <= _T_LIMIT
                and all(math.isfinite(float(v)) for v in (*quaternion, *rates))):
            return None
        qn = math.sqrt(sum(float(v) ** 2 for v in quaternion))
        if not (0.5 < qn < 2.0 and all(abs(float(v)) < 1e3 for v in rates)):
            return None
    except (TypeError, ValueError, OverflowError):
        return None
    return qn


class ThetaEstimator:
    """[theta, theta rate] for the transition controller from the FC's attitude and gyro.
    A sample after a gap longer than the timeout, or ``reject_streak`` gated ones in a row,
    restart the filter from the measurement."""

    def __init__(self, cfg: ThetaConfig) -> None:
        self.cfg = cfg
        self._t = math.nan
        self._x = (0.0, 0.0)
        self._p = (0.0, 0.0, 0.0)  # p00, p01, p11
        self._streak = 0
        self.accepted = 0
        self.rejected = 0
        self.invalid = 0

    @property
    def initialised(self) -> bool:
        """True after the first attitude."""
        return math.isfinite(self._t)

    def _pred(self, dt: float) -> tuple[tuple[float, float], tuple[float, float, float]]:
        th, w = self._x
        p00, p01, p11 = self._p
        if not dt > 0.0:
            return self._x, self._p
        q = self.cfg.accel_psd
        th = th + w * dt
        p00 = p00 + 2 * dt * p01 + dt * dt * p11 + q * dt ** 3 / 3
        p01 = p01 + dt * p11 + q * dt * dt / 2
        p11 = p11 + q * dt
        return (wrap_angle(th), w), (p00, p01, p11)

    def update(self, t: float, quaternion: Sequence[float], rates: Sequence[float]) -> Update:
        """An FC attitude (quaternion [w, x, y, z], body rates [rad/s]) stamped t [s]."""
        c = self.cfg
        qn = _attitude_norm(t, quaternion, rates)
        if qn is None:
            self.invalid += 1
            return Update(False, "invalid: attitude", t=t)
        if self.initialised and t <= self._t:
            return Update(False, "duplicate" if t == self._t else "out of order", t=t)
        th_m, w_m = theta_and_rate([float(v) / qn for v in quaternion], rates)
        if not self.initialised or t - self._t > c.timeout:  # first, or after a gap: restart
            first = not self.initialised
            self._restart(t, th_m, w_m)
            self.accepted += 1
            return Update(True, "initialised" if first else "reinitialised", t=t)
        return self._fuse(t, th_m, w_m)

    def _restart(self, t: float, th_m: float, w_m: float) -> None:
        """Restart the filter from the measured angle th_m [rad] and rate w_m [rad/s] at t [s]."""
        c = self.cfg
        self._t, self._x, self._p = t, (th_m, w_m), (c.angle_std ** 2, 0.0, c.rate_std ** 2)
        self._streak = 0

    def _fuse(self, t: float, th_m: float, w_m: float) -> Update:
        """Predict to t [s] and correct with the measured angle th_m [rad] and rate w_m
        [rad/s], behind the innovation gate (reject_streak gated in a row: restart)."""
        c = self.cfg
        ra, rw = c.angle_std ** 2, c.rate_std ** 2
        (th, w), (p00, p01, p11) = self._pred(t - self._t)
        n0, n1 = wrap_angle(th_m - th), w_m - w
        s00, s01, s11 = p00 + ra, p01, p11 + rw
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        nis = n0 * n0 * i00 + 2 * n0 * n1 * i01 + n1 * n1 * i11
        if not nis <= c.gate:
            self.rejected += 1
            self._streak += 1
            if self._streak >= c.reject_streak:
                self._restart(t, th_m, w_m)
                return Update(True, "reinitialised", nis, t=t)
            return Update(False, "gated", nis, t=t)
        self._streak = 0
        # K = P S^-1 (2x2), x += K nu, P = P - K S K^T  (= P - P S^-1 P)
        k00 = p00 * i00 + p01 * i01
        k01 = p00 * i01 + p01 * i11
        k10 = p01 * i00 + p11 * i01
        k11 = p01 * i01 + p11 * i11
        th = wrap_angle(th + k00 * n0 + k01 * n1)
        w = w + k10 * n0 + k11 * n1
        # Joseph-equivalent for the identity H: P+ = R S^-1 P (symmetric PSD), written out
        a00, a01, a11 = ra * i00, ra * i01, rw * i11
        a10 = rw * i01
        q00 = a00 * p00 + a01 * p01
        q01 = a00 * p01 + a01 * p11
        q11 = a10 * p01 + a11 * p11
        self._t, self._x, self._p = t, (th, w), (q00, q01, q11)
        self.accepted += 1
        return Update(True, "ok", nis, t=t)

    def state(self, t: float) -> ThetaState | None:
        """The estimate extrapolated to t [s] (None before the first attitude)."""
        if not self.initialised:
            return None
        (th, w), (p00, _p01, p11) = self._pred(min(t - self._t, self.cfg.timeout)
                                               if math.isfinite(t) else 0.0)
        age = t - self._t if math.isfinite(t) else math.inf
        return ThetaState(t if math.isfinite(t) else self._t, th, w, math.sqrt(max(p00, 0.0)),
                          math.sqrt(max(p11, 0.0)), age, not age <= self.cfg.timeout)


__all__ = ["Health", "MocapSample", "RollingEstimator", "RollingState", "SourceStats",
           "ThetaEstimator", "ThetaState", "Update", "heading", "parse_mocap",
           "theta_and_rate", "vertical_rate"]
