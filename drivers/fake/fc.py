"""The fake flight controller's behaviour: an ArduCopter-like autopilot on top of the plant.

Pure and clocked, no I/O: ``tick(now)`` runs at the plant's rate (sense, failsafes, the
loops ArduCopter closes, mixing to rotor speed commands on the PlantPort, telemetry streams
that fell due) and ``handle(msg, now)`` takes one MAVLink message (a pymavlink message
object) and returns the replies. Both return pymavlink message objects; the transport
(:mod:`rqd.drivers.fake.fc_link`) packs them as system 1, component 1, or hands them over
in-process. What MAVSDK needs of it: ../shared/spec/mavsdk.md.

The loops run at SCHED_LOOP_RATE (400 Hz as ArduCopter, capped at the plant rate) and hold
their outputs between runs; streams and the log are checked every plant tick. Gains are
parameters with ArduPilot's names (:data:`PARAMS`), tuned for this plant: the angle and
position gains mean what ArduPilot's mean, the rate gains act on angular acceleration (not
ArduPilot's normalised output). Set any of them with ``fakes.fc_params`` or PARAM_SET.

Modes (ArduCopter custom mode numbers): STABILIZE 0 (pilot angles + throttle from
MANUAL_CONTROL), ALT_HOLD 2, GUIDED 4 (take-off, SET_POSITION_TARGET_LOCAL_NED position /
velocity / acceleration), LOITER 5 and POSHOLD 16 (hold, no pilot input), RTL 6 (climb to
RTL_ALT, return, land), LAND 9, BRAKE 17. Loops: rate PID -> body torque, attitude P on the
quaternion error split into thrust-vector tilt and heading (ArduCopter's; the heading waits
while the tilt is far off) with input shaping (ATC_INPUT_TC, accel-limited with
ATC_ACCEL_*_MAX) and rate feed-forward, kinematic target shaping plus position P / velocity PI
(PSC_*), thrust from m (g - a_z) / cos(tilt) (Stabilize: ArduCopter's angle boost); mixer
priority as ArduCopter's: roll and pitch first (the collective moves to make room: attitude
over thrust), then the collective, then yaw, inside the thrust that DShot's top speed gives;
in the air the rotors idle at MOT_SPIN_MIN even at zero throttle. Failsafes: GCS heartbeat
loss (FS_GCS_*; only heartbeats from MAV_GCS_SYSID count), battery low / critical (BATT_*),
pilot input loss in STABILIZE / ALT_HOLD (lands).

Direct rotor control (MAV_CMD_DO_SET_ACTUATOR, 187), mirroring rqd's Lua script on a real
ArduPilot (drivers/ardupilot/rqd_rotors.lua): params 1..4 in -1..1 (0 stop, +1 full forward,
-1 full reverse, NaN unchanged) for rotors 1..4, param 7 the actuator set (0). Value a ->
PWM by the script's rule (:func:`rqd.drivers.rotors.pwm_from_actuator`: 1500 +- 500 |a|, the
forward side per ``vehicle.dshot.forward_band``), held for ``links.rotors.actuator_timeout``,
after which the output falls back to the flight code's (stopped while landed with throttle
zero, MOT_SPIN_ARM = 0). Results as the script's: DENIED out of -1..1, UNSUPPORTED for another
set, TEMPORARILY_REJECTED for non-zero values while disarmed (ArduPilot sends DShot 0 to
every motor while disarmed).

Motor outputs: rotor i of the paper is output i (SERVOi_FUNCTION = motor i; a real vehicle
maps its outputs to this order). Each output is a PWM value decoded as ArduPilot does
(:func:`rqd.drivers.pwm.dshot_from_pwm`, 3D on the SERVO_BLH_3DMASK outputs) and the plant is
commanded the Eq. 2 speed of that DShot value, so logs carry what a real flight log would.
ESC RPM is mechanical rev/min (ArduPilot divides eRPM by SERVO_BLH_POLES / 2).

Frames: the plant is world ENU / body FLU, MAVLink is NED / FRD; :func:`enu_to_ned`,
:func:`ned_to_enu`, :func:`quat_enu_flu_to_ned_frd` and :func:`flu_to_frd` are the only
conversions, applied once when sensing and once when commanding torque.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.config import Config
from rqd.controllers.dshot import (
    DSHOT_MAX,
    DSHOT_MIN,
    dshot_from_speed,
    from_3d,
    speed_from_dshot,
    speed_max,
    to_3d,
)
from rqd.controllers.frames import (
    enu_to_ned,
    euler_from_quat,
    flu_to_frd,
    frd_to_flu,
    qconj,
    qmul,
    quat_enu_flu_to_ned_frd,
    quat_from_euler,
)
from rqd.controllers.mixer import unmix
from rqd.controllers.rotor import speed_for_thrust
from rqd.controllers.rotor import thrust as rotor_thrust
from rqd.drivers.fake.dataflash import DataFlashWriter
from rqd.drivers.fake.extnav import SOURCE_EXTNAV, ExternalNav
from rqd.drivers.fake.fc_params import _F, STREAM_GROUPS, _param_name
from rqd.drivers.fake.fc_params import PARAMS as PARAMS  # re-exported
from rqd.drivers.fake.fc_params import VEHICLE_PARM as VEHICLE_PARM
from rqd.drivers.fake.fc_params import ParamSpec as ParamSpec
from rqd.drivers.fake.fc_params import vehicle_parm as vehicle_parm
from rqd.drivers.fake.ports import PlantPort
from rqd.drivers.pwm import dshot_from_pwm, pwm_from_dshot
from rqd.drivers.rotors import pwm_from_actuator

Msg = Any  # a pymavlink MAVLink_message
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

SYSID = 1
COMPID = 1
ROTORS = 4
REBOOT_SECONDS = 1.5
LAND_DETECT_SECONDS = 1.0
RC_OVERRIDE_TIME = 3.0  # s without MANUAL_CONTROL -> pilot input lost (ArduPilot's default)
FW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0  # ArduCopter 4.7.0-dev (as ../shared/sitl)
FORCE_MAGIC = 21196.0
EARTH_RADIUS = 6378137.0

R = mav  # MAVLink constants
RES_ACCEPTED: int = mav.MAV_RESULT_ACCEPTED
RES_DENIED: int = mav.MAV_RESULT_DENIED
RES_FAILED: int = mav.MAV_RESULT_FAILED
RES_TEMPORARILY_REJECTED: int = mav.MAV_RESULT_TEMPORARILY_REJECTED
RES_UNSUPPORTED: int = mav.MAV_RESULT_UNSUPPORTED


class Mode(IntEnum):
    """ArduCopter flight modes (custom_mode numbers)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17


SUPPORTED = {Mode.STABILIZE, Mode.ALT_HOLD, Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.LAND,
             Mode.POSHOLD, Mode.BRAKE}
ARMABLE = {Mode.STABILIZE, Mode.ALT_HOLD, Mode.GUIDED, Mode.LOITER, Mode.POSHOLD}
"""Modes ArduCopter arms in (LAND, BRAKE, RTL: "Arm: <MODE> mode not armable")."""
MANUAL = {Mode.STABILIZE, Mode.ALT_HOLD}
POSITION_MODES = {Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.POSHOLD, Mode.BRAKE}
"""Modes that need the EKF's horizontal position."""


class Landed(IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


# message id -> interval [s] when asked with interval 0 (its default; None: not a stream)
STREAMS: dict[int, float | None] = {
    R.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    R.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
    R.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    R.MAVLINK_MSG_ID_ATTITUDE: 1 / 50,
    R.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 1 / 25,
    R.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1 / 25,
    R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1 / 10,
    R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5,
    R.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    R.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4: 1 / 10,
    R.MAVLINK_MSG_ID_HOME_POSITION: None,
    R.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: None,
}
UNASKED = {R.MAVLINK_MSG_ID_HEARTBEAT}
"""Streamed without a request: ArduCopter 4.7's MAVn_* rates are all 0, so everything else
waits for MAV_CMD_SET_MESSAGE_INTERVAL."""
FS_GCS_ACTIONS = {1: "rtl", 2: "rtl", 3: "rtl", 4: "land", 5: "land", 6: "rtl", 7: "land"}
BATT_FS_ACTIONS = {0: "warn", 1: "land", 2: "rtl", 3: "rtl", 4: "land", 5: "disarm", 6: "rtl",
                   7: "land"}
THRUST_TABLE_STEP = 0.001  # N, resolution of the thrust -> DShot table (one DShot step ~5 mN)
ACCEL_FF_FILTER = 0.02  # s, low-pass of the angular-acceleration feed-forward
ACCEL_FF_GAIN = 1.0  # angular-acceleration feed-forward on the target rate's change (the
# fake's own loop; ArduPilot has no such parameter)
LOG_INTERVAL = 1 / 50  # RCOU, ESC, ATT, CTUN in the DataFlash log [s]
LOG_BAT_INTERVAL = 1 / 10
RATE_MAX = 6.0  # rad/s, largest body rate the attitude loop asks for (ATC_RATE_*_MAX = 0)
YAW_FF_MAX = 1.0  # rad/s, most body yaw rate fed forward for a pitch change while rolled
THRUST_ERROR_ANGLE = math.radians(30)  # tilt error past which the heading waits (ArduCopter's)
# ArduCopter's crash check (crash_check.cpp)
CRASH_TRIGGER_SECONDS = 2.0
CRASH_ANGLE_ERROR = math.radians(30.0)
CRASH_LEAN_MIN = math.radians(15.0)
CRASH_SPEED_MAX = 10.0  # m/s
CRASH_ACCEL_MAX = 3.0  # m/s^2, of the 1 Hz-filtered acceleration
CRASH_ACCEL_FILTER_HZ = 1.0


# --- frames -------------------------------------------------------------------------------

# (conversions and quaternion maths: rqd.controllers.frames)


def _quat_from_axes(b1: Vec3, b2: Vec3, b3: Vec3) -> Quat:
    """Unit quaternion of the rotation matrix with columns b1, b2, b3."""
    m00, m11, m22 = b1[0], b2[1], b3[2]
    tr = m00 + m11 + m22
    if tr > 0:
        k = 0.5 / math.sqrt(tr + 1.0)
        q = (0.25 / k, (b2[2] - b3[1]) * k, (b3[0] - b1[2]) * k, (b1[1] - b2[0]) * k)
    elif m00 > m11 and m00 > m22:
        k = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((b2[2] - b3[1]) / k, 0.25 * k, (b2[0] + b1[1]) / k, (b3[0] + b1[2]) / k)
    elif m11 > m22:
        k = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((b3[0] - b1[2]) / k, (b2[0] + b1[1]) / k, 0.25 * k, (b3[1] + b2[2]) / k)
    else:
        k = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((b1[1] - b2[0]) / k, (b3[0] + b1[2]) / k, (b3[1] + b2[2]) / k, 0.25 * k)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _finite(x: float) -> bool:
    return math.isfinite(x)


# --- attitude error and mixing (the flight code's maths, pure) --------------------------------

def _rotate(q: Quat, v: Vec3) -> Vec3:
    """v rotated by the unit quaternion q (body -> world for an attitude)."""
    w, x, y, z = q
    tx, ty, tz = 2 * (y * v[2] - z * v[1]), 2 * (z * v[0] - x * v[2]), 2 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + y * tz - z * ty, v[1] + w * ty + z * tx - x * tz,
            v[2] + w * tz + x * ty - y * tx)


def _thrust_heading_error(q: Quat, qd: Quat) -> Vec3:
    """Body-frame attitude error [rad] from attitude q to target qd (both body FRD -> NED),
    split as ArduCopter's attitude controller splits it: roll and pitch are the rotation that
    tilts the thrust axis (body z) onto the target's, about an axis in the body's x-y plane,
    and yaw is the heading left about the thrust axis once it is there. The yaw part fades
    out while the tilt error is past THRUST_ERROR_ANGLE (gone at twice it), so a large
    heading error never costs the tilt."""
    zc = _rotate(q, (0.0, 0.0, 1.0))
    zt = _rotate(qd, (0.0, 0.0, 1.0))
    cx, cy, cz = zc[1] * zt[2] - zc[2] * zt[1], zc[2] * zt[0] - zc[0] * zt[2], \
        zc[0] * zt[1] - zc[1] * zt[0]
    sn = math.sqrt(cx * cx + cy * cy + cz * cz)
    tilt = math.atan2(sn, zc[0] * zt[0] + zc[1] * zt[1] + zc[2] * zt[2])
    if sn > 1e-12:
        ax, ay, _ = _rotate(qconj(q), (cx / sn, cy / sn, cz / sn))
    else:  # aligned (no tilt error) or exactly opposite (any horizontal axis: roll)
        ax, ay = 1.0, 0.0
    h = math.sin(tilt / 2)
    q_tilt = (math.cos(tilt / 2), ax * h, ay * h, 0.0)
    qh = qmul(qconj(q_tilt), qmul(qconj(q), qd))
    yaw = _wrap(2 * math.atan2(qh[3], qh[0]))
    if tilt > 2 * THRUST_ERROR_ANGLE:
        yaw = 0.0
    elif tilt > THRUST_ERROR_ANGLE:
        yaw *= 2 - tilt / THRUST_ERROR_ANGLE
    return (ax * tilt, ay * tilt, yaw)


def _sqrt_controller(err: float, p: float, accel: float) -> float:
    """Rate [rad/s] for an angle error [rad]: P near the target, and far from it the rate
    that can still be braked to rest at the target with angular acceleration ``accel``
    [rad/s^2] (0: P everywhere), the two joined where their slopes meet."""
    if accel <= 0 or p <= 0:
        return p * err
    knee = accel / (p * p)
    if abs(err) <= knee:
        return p * err
    return math.copysign(math.sqrt(2 * accel * (abs(err) - knee / 2)), err)


def _fit(b: list[float], d: list[float], fmin: float, fmax: float) -> float:
    """Largest k in 0..1 with fmin <= b + k d <= fmax for every rotor (collective fixed)."""
    k = 1.0
    for bi, di in zip(b, d, strict=True):
        if di > 1e-12:
            k = min(k, (fmax - bi) / di)
        elif di < -1e-12:
            k = min(k, (fmin - bi) / di)
    return max(0.0, k)


def _fit_with_shift(b: list[float], d: list[float], c0: tuple[float, ...], fmin: float,
                    fmax: float) -> float:
    """Largest k in 0..1 for which some collective shift s (thrust [N] along c0) puts
    b + k d + s c0 inside fmin..fmax for every rotor: for each pair of rotors, the one pushed
    up must still fit under fmax when the other, pushed down, sits on fmin."""
    k = 1.0
    n = len(b)
    for i in range(n):
        for j in range(n):
            coef = d[j] / c0[j] - d[i] / c0[i]
            if coef > 1e-12:
                k = min(k, ((fmax - b[j]) / c0[j] - (fmin - b[i]) / c0[i]) / coef)
    return max(0.0, k)


def _shift_into(f: list[float], c0: tuple[float, ...], fmin: float, fmax: float) -> list[float]:
    """f moved along the collective c0 by the least thrust that puts every rotor inside
    fmin..fmax (as far as it can when that is impossible: the top wins, so full demand never
    lifts the lowest rotor over its limit)."""
    lo = max((fmin - f[i]) / c0[i] for i in range(len(f)))
    hi = min((fmax - f[i]) / c0[i] for i in range(len(f)))
    sh = min(max(0.0, lo), hi)
    return [f[i] + sh * c0[i] for i in range(len(f))]


@dataclass
class State:
    """What the FC senses, in NED / FRD relative to the EKF origin (where it booted)."""

    pos: Vec3
    vel: Vec3
    q: Quat
    euler: Vec3
    rates: Vec3
    on_ground: bool
    voltage: float
    current: float
    mah: float


class _Shaper:
    """Kinematic target: moves toward a position or velocity goal within speed/accel limits."""

    def __init__(self) -> None:
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.a = [0.0, 0.0, 0.0]

    def reset(self, p: Vec3, v: Vec3) -> None:
        self.p = list(p)
        self.v = list(v)
        self.a = [0.0, 0.0, 0.0]

    def step(self, dt: float, goal_p: Vec3 | None, goal_v: Vec3, vxy: float, vup: float,
             vdn: float, axy: float, az: float, kp: float = 1.0) -> None:
        """Advance dt [s]: toward goal_p (with goal_v as feed-forward), or at goal_v."""
        want = list(goal_v)
        if goal_p is not None:
            ex, ey = goal_p[0] - self.p[0], goal_p[1] - self.p[1]
            d = math.hypot(ex, ey)
            if d > 1e-9:
                s = min(vxy, math.sqrt(2 * axy * d) * 0.9, kp * d)
                want[0] += ex / d * s
                want[1] += ey / d * s
            ez = goal_p[2] - self.p[2]
            lim = vdn if ez > 0 else vup
            want[2] += math.copysign(min(lim, math.sqrt(2 * az * abs(ez)) * 0.9,
                                         kp * abs(ez)), ez)
        sp = math.hypot(want[0], want[1])
        if sp > vxy:
            want[0] *= vxy / sp
            want[1] *= vxy / sp
        want[2] = _clip(want[2], -vup, vdn)
        dvx, dvy = want[0] - self.v[0], want[1] - self.v[1]
        dv = math.hypot(dvx, dvy)
        if dv > axy * dt:
            dvx, dvy = dvx * axy * dt / dv, dvy * axy * dt / dv
        dvz = _clip(want[2] - self.v[2], -az * dt, az * dt)
        self.a = [dvx / dt, dvy / dt, dvz / dt]
        self.v = [self.v[0] + dvx, self.v[1] + dvy, self.v[2] + dvz]
        self.p = [self.p[i] + self.v[i] * dt for i in range(3)]


class FakeFC:
    """ArduCopter-like flight controller over a PlantPort (see the module docstring)."""

    def __init__(self, cfg: Config, plant: PlantPort, *, now: float | None = None,
                 log: DataFlashWriter | None = None) -> None:
        self.cfg = cfg
        self.plant = plant
        self.log = log
        bias = getattr(plant, "gyro_bias", None)  # the simulated plant's IMU truth
        self._gyro_bias: tuple[float, float, float] | None = (
            (float(bias[0]), float(bias[1]), float(bias[2])) if bias and any(bias) else None)
        v = cfg.vehicle
        self._weight = v.weight
        self._mass = v.mass
        self._g = v.gravity
        self._j = (v.inertia.ixx, v.inertia.iyy, v.inertia.izz)
        # a rotor's full thrust as the mixer sees it: what full output (DShot's top speed,
        # Eq. 2) gives, not more than the rotor's rating. ArduPilot's mixer works in output
        # 0..1, so its "full" is the ESC's; a mixer that thought it had thrust the ESC cannot
        # give found every rotor pinned at full and no torque left (the vehicle tumbled)
        self._thrust_max = min(v.rotor.thrust_max,
                               float(rotor_thrust(v.rotor, speed_max(v.dshot))))
        # the mixer's inverse, column by column (unmix is linear): thrusts = sum col_k w_k
        cols = [unmix(v, e) for e in np.eye(4)]
        self._unmix_cols = [tuple(float(x) for x in c) for c in cols]
        self.params: dict[str, float] = {}
        self._tables: dict[bool, tuple[list[int], list[int], list[float]]] = {}
        # forward thrust [N] -> DShot throttle, tabulated once from Eq. 1 and Eq. 2's inverse
        grid = np.arange(0.0, v.rotor.thrust_max + THRUST_TABLE_STEP, THRUST_TABLE_STEP)
        u_grid = dshot_from_speed(v.dshot, speed_for_thrust(v.rotor, grid).omega).value
        self._thrust_table = [int(x) for x in u_grid]
        self._param_names = list(PARAMS)
        for name, spec in PARAMS.items():
            self.params[name] = self._config_default(name) if spec.default is None \
                else float(spec.default)
        for name, value in cfg.fakes.fc_params.items():
            if name not in PARAMS:
                raise ValueError(f"fakes.fc_params.{name}: not a parameter of the fake FC "
                                 f"(known: {', '.join(sorted(PARAMS))})")
            self.params[name] = float(value)
        self.events: list[str] = []
        """STATUSTEXT texts sent so far (for tests and the sim's report)."""
        self._boot(plant.t if now is None else now)
        if log is not None:
            log.write_params(0, [(n, self.params[n], self._default(n))
                                 for n in self._param_names])
            log.write("MODE", 0, int(self.mode), int(self.mode), 0)

    # --- life cycle ----------------------------------------------------------------------
    def _config_default(self, name: str) -> float:
        b = self.cfg.vehicle.battery
        return {"BATT_CAPACITY": b.capacity_mah, "BATT_LOW_VOLT": b.low_voltage,
                "BATT_CRT_VOLT": b.critical_voltage}[name]

    def _boot(self, now: float) -> None:
        self.boot_time = now
        self.mode = Mode.STABILIZE
        self.armed = False
        self.landed = True
        self.landed_state = Landed.ON_GROUND
        p = self.plant.position()
        self.origin_enu: Vec3 = (float(p[0]), float(p[1]), float(p[2]))
        self.home_ned: Vec3 = (0.0, 0.0, 0.0)
        self._last_tick: float | None = None
        self._last_loop: float | None = None
        self._next_loop = -math.inf
        self._next_due: dict[int, float] = {}
        self._earliest_due = -math.inf
        self.intervals: dict[int, float | None] = {
            mid: iv if mid in UNASKED else None for mid, iv in STREAMS.items()}
        for group, mids in STREAM_GROUPS.items():
            rate = self._p(group)
            if rate > 0:
                for mid in mids:
                    self.intervals[mid] = 1.0 / rate
        self._pending: list[Msg] = []
        self.gcs_last_seen: float | None = None
        self.failsafe_gcs = False
        self.failsafe_batt = 0  # 0 none, 1 low, 2 critical
        self._batt_low_since: float | None = None
        self._batt_crt_since: float | None = None
        self.failsafe_radio = False
        self.manual: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.manual_time: float | None = None
        self.actuator = [0.0] * ROTORS  # last DO_SET_ACTUATOR values
        self.actuator_until = [-math.inf] * ROTORS
        self.actuator_pwm = [1500] * ROTORS
        self.pwm = [self._stop_pwm(i) for i in range(ROTORS)]
        self.rotor_cmd = [0.0] * ROTORS
        self._reset_controllers()
        self._land_timer = 0.0
        self._idle_timer = 0.0
        self._takeoff_alt: float | None = None
        self._guided_p: Vec3 | None = None
        self._guided_v: Vec3 = (0.0, 0.0, 0.0)
        self._guided_yaw: float | None = None
        self._guided_yaw_rate = 0.0
        self._guided_time = now
        self._guided_vel_mode = False
        self._rtl_stage = 0
        self._hold_p: Vec3 | None = None
        self._yaw_target = 0.0
        self._att_target = [0.0, 0.0, 0.0]
        self._des_euler: Vec3 = (0.0, 0.0, 0.0)
        self._thrust_error = 0.0
        """Angle between the target and the actual thrust vector [rad]."""
        self._crash_time = 0.0
        self._crash_v: Vec3 | None = None
        self._crash_acc = [0.0, 0.0, 0.0]
        self._thrust_out = 0.0
        self.silent_until = -math.inf
        self._last_log = -math.inf
        self._last_log_bat = -math.inf
        self.esc_count = 0
        self.vision: Msg | None = None
        self.vision_count = 0
        self.extnav = ExternalNav()
        self.origin_set = False
        """SET_GPS_GLOBAL_ORIGIN received since boot."""
        self.failsafe_ekf = False
        if self.uses_extnav():  # the local frame is the vision frame
            self.origin_enu = (0.0, 0.0, 0.0)
        self.plant.set_rotor_commands(np.zeros(ROTORS))

    def reboot(self, now: float) -> None:
        """Fault hook and MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: rotors stop, state resets, the FC
        says nothing for REBOOT_SECONDS."""
        self._statustext(now, "Rebooting", R.MAV_SEVERITY_WARNING)
        self._boot(now)
        self.silent_until = now + REBOOT_SECONDS

    def silent(self, now: float) -> bool:
        """True while rebooting (the transport sends and receives nothing)."""
        return now < self.silent_until

    def _reset_controllers(self) -> None:
        self._rate_i = [0.0, 0.0, 0.0]
        self._rate_prev_err = [0.0, 0.0, 0.0]
        self._rate_prev_t = [0.0, 0.0, 0.0]
        self._accel_ff = [0.0, 0.0, 0.0]
        self._mix_limited = (False, False, False)
        self._att_rate = [0.0, 0.0]  # shaped roll/pitch target rates [rad/s]
        self._vel_i = [0.0, 0.0, 0.0]
        self._shaper = _Shaper()
        self._shaper_ready = False

    def _p(self, name: str) -> float:
        return self.params[name]

    def time_boot_ms(self, now: float) -> int:
        """Milliseconds since boot."""
        return max(0, int((now - self.boot_time) * 1000))

    # --- sensing ---------------------------------------------------------------------------
    def sense(self) -> State:
        """The plant's state in NED / FRD relative to the EKF origin."""
        pl = self.plant
        full = getattr(pl, "full_state", None)  # the simulated Plant: one call, no arrays
        st: tuple[float, ...] | list[float]
        if full is not None:
            st = full()
        else:
            st = [*pl.position().tolist(), *pl.velocity().tolist(), *pl.attitude().tolist(),
                  *pl.body_rates().tolist()]
        p, v, q_enu, w = st[0:3], st[3:6], st[6:10], st[10:13]
        gb = self._gyro_bias
        if gb is not None:  # the gyro reads the body rates plus its bias
            w = (w[0] + gb[0], w[1] + gb[1], w[2] + gb[2])
        o = self.origin_enu
        pos = enu_to_ned((p[0] - o[0], p[1] - o[1], p[2] - o[2]))
        q = quat_enu_flu_to_ned_frd((q_enu[0], q_enu[1], q_enu[2], q_enu[3]))
        return State(pos=pos, vel=enu_to_ned((v[0], v[1], v[2])), q=q, euler=euler_from_quat(q),
                     rates=flu_to_frd((w[0], w[1], w[2])), on_ground=pl.on_ground(),
                     voltage=pl.battery_voltage(), current=pl.battery_current(),
                     mah=pl.consumed_mah())

    # --- the clocked step ------------------------------------------------------------------
    def tick(self, now: float) -> list[Msg]:
        """One step at the plant rate: loops, outputs, failsafes; returns due telemetry."""
        if self.silent(now):
            self._last_tick = now
            self.plant.set_rotor_commands(np.zeros(ROTORS))
            return []
        self._last_tick = now
        if now + 1e-9 < self._next_loop and self.log is None and not self._stream_due(now):
            return []
        s = self.sense()
        if self.uses_extnav():
            self._navigate(now, s)
        if now + 1e-9 >= self._next_loop:
            period = 1.0 / max(1.0, self._p("SCHED_LOOP_RATE"))
            dt = 0.0 if self._last_loop is None else _clip(now - self._last_loop, 0.0, 0.05)
            self._last_loop = now
            self._next_loop = max(self._next_loop + period, now + 0.5 * period)
            self._failsafes(now, s)
            if dt > 0:
                self._land_detector(now, s, dt)
                self._crash_check(now, s, dt)
                thrust, torque = self._flight(now, s, dt)
            else:
                thrust, torque = 0.0, (0.0, 0.0, 0.0)
            self._output(now, thrust, torque)
        out = self._pending
        self._pending = []
        out.extend(self._streams(now, s))
        if self.log is not None:
            self._log(now, s)
        return out

    # --- flight modes ----------------------------------------------------------------------
    def _pilot(self) -> tuple[float, float, float, float]:
        """MANUAL_CONTROL as (roll, pitch) [rad], yaw rate [rad/s], throttle 0..1."""
        x, y, z, r = self.manual
        amax = self._angle_max()
        roll, pitch = _clip(y / 1000, -1, 1) * amax, -_clip(x / 1000, -1, 1) * amax
        # ArduCopter's circular limit: roll and pitch together lean at most ANGLE_MAX
        total = math.hypot(roll, pitch)
        if total > amax:
            roll, pitch = roll * amax / total, pitch * amax / total
        return (roll, pitch, _clip(r / 1000, -1, 1) * math.radians(self._p("PILOT_Y_RATE")),
                _clip(z / 1000, 0, 1))

    def _angle_max(self) -> float:
        """ANGLE_MAX [rad], within ArduCopter's range of 10..80 deg."""
        return math.radians(_clip(self._p("ANGLE_MAX"), 1000.0, 8000.0) / 100)

    def _angle_boost(self, s: State) -> float:
        """Stabilize's angle boost (ArduCopter's): 1 / cos(tilt), the cosine floored at 0.1,
        faded out past about 84 deg of tilt so that an inverted vehicle is not pushed down."""
        cos_tilt = math.cos(s.euler[0]) * math.cos(s.euler[1])
        return _clip(10.0 * cos_tilt, 0.0, 1.0) / _clip(cos_tilt, 0.1, 1.0)

    def _throttle_to_thrust(self, th: float) -> float:
        """Stick 0..1 -> total thrust [N]: mid stick hovers, full stick all rotors at max."""
        hover = self._weight
        top = ROTORS * self._thrust_max
        return th / 0.5 * hover if th <= 0.5 else hover + (th - 0.5) / 0.5 * (top - hover)

    def _flight(self, now: float, s: State, dt: float) -> tuple[float, Vec3]:
        """Thrust [N] and body FRD torque [N m] the flight code asks for."""
        if not self.armed:
            self._reset_controllers()
            return 0.0, (0.0, 0.0, 0.0)
        mode = self.mode
        if mode in MANUAL:
            r_cmd, p_cmd, yr_cmd, th = self._pilot()
            if self.failsafe_radio:
                r_cmd, p_cmd, yr_cmd, th = 0.0, 0.0, 0.0, 0.5
            if self.landed and th < 0.05 and mode == Mode.STABILIZE:
                return self._ground_idle(s)
            if mode == Mode.ALT_HOLD and self.landed and th <= 0.55:
                return self._ground_idle(s)
            self._yaw_target = _wrap(self._yaw_target + yr_cmd * dt)
            tgt = self._shape_attitude(dt, r_cmd, p_cmd)
            if mode == Mode.STABILIZE:
                thrust = self._throttle_to_thrust(th) * self._angle_boost(s)
                return self._attitude(s, dt, tgt, self._yaw_target, yr_cmd, thrust)
            climb = self._stick_climb(th)
            if not self._shaper_ready:
                self._shaper.reset(s.pos, s.vel)
                self._shaper_ready = True
            sh = self._shaper
            sh.step(dt, None, (0.0, 0.0, -climb), 0.0, self._p("PILOT_SPEED_UP") / 100,
                    self._p("PILOT_SPEED_DN") / 100, 1.0, self._p("WPNAV_ACCEL_Z") / 100)
            sh.p[0], sh.p[1], sh.v[0], sh.v[1] = s.pos[0], s.pos[1], s.vel[0], s.vel[1]
            az = self._z_accel(s, dt)
            thrust = self._thrust_for(s, az)
            return self._attitude(s, dt, tgt, self._yaw_target, yr_cmd, thrust)
        # automatic modes: position controller
        if self.landed and not (mode == Mode.GUIDED and self._takeoff_alt is not None):
            return self._ground_idle(s)
        goal_p, goal_v, yaw_t, yaw_rate = self._auto_goal(now, s)
        vxy = self._p("WPNAV_SPEED") / 100
        vup = self._p("WPNAV_SPEED_UP") / 100
        vdn = self._p("WPNAV_SPEED_DN") / 100
        if mode == Mode.LAND or (mode == Mode.RTL and self._rtl_stage == 2):
            vdn = self._p("LAND_SPEED") / 100
        if not self._shaper_ready:
            self._shaper.reset(s.pos, s.vel)
            self._shaper_ready = True
        self._shaper.step(dt, goal_p, goal_v, vxy, vup, vdn, self._p("WPNAV_ACCEL") / 100,
                          self._p("WPNAV_ACCEL_Z") / 100)
        ax, ay = self._xy_accel(s, dt)
        az = self._z_accel(s, dt)
        thrust = self._thrust_for(s, az)
        if yaw_t is None:
            yaw_t = _wrap(self._yaw_target + yaw_rate * dt)
        self._yaw_target = yaw_t
        qd = self._thrust_vector_attitude(s, ax, ay, az, yaw_t)
        self._att_target = [*euler_from_quat(qd)]
        self._att_rate = [0.0, 0.0]
        return self._attitude_q(s, dt, qd, (0.0, 0.0, yaw_rate), thrust)

    def _thrust_vector_attitude(self, s: State, ax: float, ay: float, az: float,
                                yaw_t: float) -> Quat:
        """Attitude whose thrust axis gives the NED acceleration (ax, ay, az) [m/s^2], lean
        limited to ANGLE_MAX, nose toward yaw_t (at most 0.6 rad ahead of the current yaw)."""
        bz = (-ax, -ay, max(self._g - az, 0.1 * self._g))  # body z (down) is along -thrust
        amax = math.radians(self._p("ANGLE_MAX") / 100)
        h = math.hypot(bz[0], bz[1])
        if h > bz[2] * math.tan(amax):
            k = bz[2] * math.tan(amax) / h
            bz = (bz[0] * k, bz[1] * k, bz[2])
        n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
        b3 = (bz[0] / n, bz[1] / n, bz[2] / n)
        psi = s.euler[2] + _clip(_wrap(yaw_t - s.euler[2]), -0.6, 0.6)
        c = (math.cos(psi), math.sin(psi), 0.0)
        b2 = (b3[1] * c[2] - b3[2] * c[1], b3[2] * c[0] - b3[0] * c[2],
              b3[0] * c[1] - b3[1] * c[0])
        m = math.sqrt(b2[0] ** 2 + b2[1] ** 2 + b2[2] ** 2)
        b2 = (b2[0] / m, b2[1] / m, b2[2] / m)
        b1 = (b2[1] * b3[2] - b2[2] * b3[1], b2[2] * b3[0] - b2[0] * b3[2],
              b2[0] * b3[1] - b2[1] * b3[0])
        return _quat_from_axes(b1, b2, b3)

    def _stick_climb(self, th: float) -> float:
        """ALT_HOLD: throttle stick -> climb rate [m/s] (dead band around mid)."""
        if abs(th - 0.5) < 0.05:
            return 0.0
        if th > 0.5:
            return (th - 0.55) / 0.45 * self._p("PILOT_SPEED_UP") / 100
        return -(0.45 - th) / 0.45 * self._p("PILOT_SPEED_DN") / 100

    def _ground_idle(self, s: State) -> tuple[float, Vec3]:
        self._reset_controllers()
        self._att_target = [s.euler[0], s.euler[1], s.euler[2]]
        self._yaw_target = s.euler[2]
        spin = self._p("MOT_SPIN_ARM")
        return ROTORS * spin * spin * self._thrust_max, (0.0, 0.0, 0.0)

    def _auto_goal(self, now: float, s: State) -> tuple[Vec3 | None, Vec3, float | None, float]:
        """Position goal (or None), velocity goal, yaw target (None: integrate rate), yaw rate."""
        mode = self.mode
        zero = (0.0, 0.0, 0.0)
        if mode == Mode.GUIDED:
            if self._takeoff_alt is not None:
                if self._hold_p is None:
                    self._hold_p = (s.pos[0], s.pos[1], self.home_ned[2] - self._takeoff_alt)
                if abs(s.pos[2] - self._hold_p[2]) < 0.1:
                    self._takeoff_alt = None
                    self._guided_p = self._hold_p
                    self._guided_vel_mode = False
                return self._hold_p, zero, self._guided_yaw, 0.0
            if self._guided_vel_mode:
                if now - self._guided_time > self._p("GUID_TIMEOUT"):
                    return None, zero, None, 0.0
                return None, self._guided_v, self._guided_yaw, self._guided_yaw_rate
            if self._guided_p is None:
                self._guided_p = self._hold_here(s)
            return self._guided_p, self._guided_v, self._guided_yaw, self._guided_yaw_rate
        if mode in (Mode.BRAKE, Mode.LOITER, Mode.POSHOLD):
            if self._hold_p is None:
                sh = self._shaper
                self._hold_p = None if mode == Mode.BRAKE else self._hold_here(s)
                if mode == Mode.BRAKE and math.hypot(sh.v[0], sh.v[1]) < 0.05:
                    self._hold_p = self._hold_here(s)
            return self._hold_p, zero, None, 0.0
        down = (0.0, 0.0, self._p("LAND_SPEED") / 100)
        if mode == Mode.LAND:
            if self._hold_p is None:
                self._hold_p = self._hold_here(s)
            return None, down, None, 0.0
        if mode == Mode.RTL:
            alt = -(s.pos[2] - self.home_ned[2])
            rtl_alt = self._p("RTL_ALT") / 100
            h = self.home_ned
            if self._rtl_stage == 0:
                target_alt = max(alt, rtl_alt)
                if alt >= target_alt - 0.1:
                    self._rtl_stage = 1
                return (s.pos[0], s.pos[1], h[2] - target_alt), zero, None, 0.0
            if self._rtl_stage == 1:
                goal = (h[0], h[1], self._shaper.p[2])
                if math.hypot(s.pos[0] - h[0], s.pos[1] - h[1]) < 0.2:
                    self._rtl_stage = 2
                return goal, zero, None, 0.0
            if self._hold_p is None:
                self._hold_p = self._hold_here(s)
            return None, down, None, 0.0
        return self._hold_here(s), zero, None, 0.0

    def _xy_hold(self, s: State) -> bool:
        """LAND / RTL descent: hold the horizontal position where it began."""
        if self._hold_p is not None:
            self._shaper.p[0], self._shaper.p[1] = self._hold_p[0], self._hold_p[1]
            self._shaper.v[0] = self._shaper.v[1] = 0.0
        return True

    def _hold_here(self, s: State) -> Vec3:
        return (s.pos[0], s.pos[1], s.pos[2])

    def _xy_accel(self, s: State, dt: float) -> tuple[float, float]:
        sh = self._shaper
        if self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_stage == 2):
            self._xy_hold(s)
        kp, kv, ki = self._p("PSC_POSXY_P"), self._p("PSC_VELXY_P"), self._p("PSC_VELXY_I")
        out = []
        amax = math.tan(math.radians(self._p("ANGLE_MAX") / 100)) * self._g
        for i in (0, 1):
            vref = sh.v[i] + kp * (sh.p[i] - s.pos[i])
            e = vref - s.vel[i]
            self._vel_i[i] = _clip(self._vel_i[i] + ki * e * dt, -2.0, 2.0)
            out.append(sh.a[i] + kv * e + self._vel_i[i])
        n = math.hypot(out[0], out[1])
        if n > amax:
            out = [out[0] * amax / n, out[1] * amax / n]
        return out[0], out[1]

    def _z_accel(self, s: State, dt: float) -> float:
        sh = self._shaper
        kp, kv, ki = self._p("PSC_POSZ_P"), self._p("PSC_VELZ_P"), self._p("PSC_VELZ_I")
        vref = sh.v[2] + kp * (sh.p[2] - s.pos[2])
        e = vref - s.vel[2]
        self._vel_i[2] = _clip(self._vel_i[2] + ki * e * dt, -0.5 * self._g, 0.5 * self._g)
        return _clip(sh.a[2] + kv * e + self._vel_i[2], -self._g, 0.8 * self._g)

    def _thrust_for(self, s: State, az: float) -> float:
        """Total thrust [N] for a down acceleration az [m/s^2], with angle boost."""
        tilt = max(0.5, math.cos(s.euler[0]) * math.cos(s.euler[1]))
        return max(0.0, self._mass * (self._g - az) / tilt)

    def _shape_attitude(self, dt: float, roll: float, pitch: float) -> list[float]:
        """Input shaping of the roll/pitch targets (ATC_INPUT_TC); their rates in [2:4].
        First order, or with ATC_ACCEL_R_MAX / _P_MAX set as ArduCopter shapes: the target
        rate heads for what closes the gap in ATC_INPUT_TC (braked in time to stop on the
        stick's angle) and changes by no more than that angular acceleration, so a flick of
        the stick asks the rotors for what they can give rather than a step."""
        tc = max(self._p("ATC_INPUT_TC"), 0.01)
        t = self._att_target
        out = []
        for i, (want, acc_p) in enumerate(((roll, "ATC_ACCEL_R_MAX"), (pitch, "ATC_ACCEL_P_MAX"))):
            acc = math.radians(self._p(acc_p) / 100)
            if acc <= 0:
                rate = (want - t[i]) / tc
                t[i] += (want - t[i]) * min(1.0, dt / tc)
                self._att_rate[i] = 0.0
            else:
                goal = _sqrt_controller(want - t[i], 1.0 / tc, acc)
                rate = self._att_rate[i] + _clip(goal - self._att_rate[i], -acc * dt, acc * dt)
                self._att_rate[i] = rate
                t[i] += rate * dt
            out.append(rate)
        return [t[0], t[1], out[0], out[1]]

    def _attitude(self, s: State, dt: float, tgt: list[float], yaw_t: float,
                  yaw_rate_ff: float, thrust: float) -> tuple[float, Vec3]:
        """Euler targets (manual modes): tgt is the shaped roll, pitch [rad] and their rates
        [rad/s] (:meth:`_shape_attitude`); yaw_t [rad] with its rate feed-forward."""
        roll_t, pitch_t, dr, dp = tgt
        # limit the yaw error so a large heading change does not tilt the vehicle
        yaw_used = s.euler[2] + _clip(_wrap(yaw_t - s.euler[2]), -0.6, 0.6)
        qd = quat_from_euler(roll_t, pitch_t, yaw_used)
        r, p = s.euler[0], s.euler[1]
        # Euler rates -> body rates, the body yaw rate a pitch change needs while rolled
        # (-sin(roll) d(pitch)/dt) fed forward only up to YAW_FF_MAX: at large lean it is
        # several rad/s, far past what the rotors' drag can turn the body at, and it only
        # keeps the Euler heading exact; the heading loop corrects the yaw left (a stick
        # swept back through level gives it back)
        ff = (dr - math.sin(p) * yaw_rate_ff,
              math.cos(r) * dp + math.sin(r) * math.cos(p) * yaw_rate_ff,
              _clip(-math.sin(r) * dp, -YAW_FF_MAX, YAW_FF_MAX)
              + math.cos(r) * math.cos(p) * yaw_rate_ff)
        return self._attitude_q(s, dt, qd, ff, thrust)

    def _attitude_q(self, s: State, dt: float, qd: Quat, ff: Vec3,
                    thrust: float) -> tuple[float, Vec3]:
        """Attitude P on the quaternion error, split as ArduCopter splits it into the thrust
        vector's tilt (roll/pitch) and the heading about it (yaw, given up while the tilt is
        far off), + rate PID -> body FRD torque [N m]. ff: body rate feed-forward [rad/s]."""
        self._des_euler = euler_from_quat(qd)
        zd, z = _rotate(qd, (0.0, 0.0, 1.0)), _rotate(s.q, (0.0, 0.0, 1.0))
        self._thrust_error = math.acos(_clip(sum(a * b for a, b in zip(zd, z, strict=True)),
                                             -1.0, 1.0))
        err = _thrust_heading_error(s.q, qd)
        kang = (self._p("ATC_ANG_RLL_P"), self._p("ATC_ANG_PIT_P"), self._p("ATC_ANG_YAW_P"))
        acc = (self._p("ATC_ACCEL_R_MAX"), self._p("ATC_ACCEL_P_MAX"), self._p("ATC_ACCEL_Y_MAX"))
        rmax = (self._p("ATC_RATE_R_MAX"), self._p("ATC_RATE_P_MAX"), self._p("ATC_RATE_Y_MAX"))
        rate_t = []
        for i in range(3):
            lim = math.radians(rmax[i]) if rmax[i] > 0 else RATE_MAX
            fb = _sqrt_controller(err[i], kang[i], math.radians(acc[i] / 100))
            rate_t.append(_clip(ff[i] + fb, -lim, lim))
        kp = (self._p("ATC_RAT_RLL_P"), self._p("ATC_RAT_PIT_P"), self._p("ATC_RAT_YAW_P"))
        ki = (self._p("ATC_RAT_RLL_I"), self._p("ATC_RAT_PIT_I"), self._p("ATC_RAT_YAW_I"))
        kd = (self._p("ATC_RAT_RLL_D"), self._p("ATC_RAT_PIT_D"), 0.0)
        limited = self._mix_limited
        w = s.rates
        tau = []
        for i in range(3):
            e = rate_t[i] - w[i]
            de = (e - self._rate_prev_err[i]) / dt
            self._rate_prev_err[i] = e
            # the integrator does not wind up while the mixer could not give the torque
            di = ki[i] * e * dt
            if not (limited[i] and di * self._rate_i[i] > 0):
                self._rate_i[i] = _clip(self._rate_i[i] + di, -5.0, 5.0)
            # angular-acceleration feed-forward from the target rate's change, low-passed,
            # led by the motor time constant so the torque arrives when it is wanted
            raw = (rate_t[i] - self._rate_prev_t[i]) / dt
            self._rate_prev_t[i] = rate_t[i]
            k = min(1.0, dt / ACCEL_FF_FILTER)
            self._accel_ff[i] += (raw - self._accel_ff[i]) * k
            alpha = kp[i] * e + self._rate_i[i] + kd[i] * de + \
                ACCEL_FF_GAIN * self._accel_ff[i]
            tau.append(self._j[i] * alpha)
        # gyroscopic compensation w x J w
        jw = (self._j[0] * w[0], self._j[1] * w[1], self._j[2] * w[2])
        tau[0] += w[1] * jw[2] - w[2] * jw[1]
        tau[1] += w[2] * jw[0] - w[0] * jw[2]
        tau[2] += w[0] * jw[1] - w[1] * jw[0]
        return thrust, (tau[0], tau[1], tau[2])

    # --- mixing and outputs ------------------------------------------------------------------
    def _allocate(self, thrust: float, torque_frd: Vec3, in_air: bool) -> list[float]:
        """Four thrusts [N] inside the rotors' range, as ArduCopter's mixer prioritises:
        roll and pitch first (in the air the collective moves, down or up, to make room for
        them: attitude over thrust), then the collective asked for, then yaw (which may move
        the collective by at most MOT_YAW_HEADROOM of the range). Sets which axes were cut
        (:attr:`_mix_limited`) for the rate integrators."""
        tx, ty, tz = frd_to_flu(torque_frd)
        c = self._unmix_cols
        fmax = self._thrust_max
        spin_min = self._p("MOT_SPIN_MIN")
        fmin = spin_min * spin_min * fmax if in_air else 0.0
        thrust = _clip(thrust, ROTORS * fmin, ROTORS * fmax)
        c0 = c[0]
        base = [c0[i] * thrust for i in range(ROTORS)]
        rp = [c[1][i] * tx + c[2][i] * ty for i in range(ROTORS)]
        yw = [c[3][i] * tz for i in range(ROTORS)]
        if in_air:
            k_rp = _fit_with_shift(base, rp, c0, fmin, fmax)
        else:  # on the ground the collective stays what was asked
            k_rp = _fit(base, rp, fmin, fmax)
        out = [base[i] + k_rp * rp[i] for i in range(ROTORS)]
        if in_air:
            out = _shift_into(out, c0, fmin, fmax)
        k_y = _fit(out, yw, fmin, fmax)
        if in_air and k_y < 1.0:
            span = max(yw) - min(yw)
            cap = self._p("MOT_YAW_HEADROOM") / 1000 * (fmax - fmin) / span if span > 0 else 1.0
            k_y = max(k_y, min(_fit_with_shift(out, yw, c0, fmin, fmax), cap, 1.0))
        out = [out[i] + k_y * yw[i] for i in range(ROTORS)]
        if in_air:
            out = _shift_into(out, c0, fmin, fmax)
        self._mix_limited = (k_rp < 1.0 - 1e-9, k_rp < 1.0 - 1e-9, k_y < 1.0 - 1e-9)
        return [_clip(x, fmin, fmax) for x in out]

    def _stop_pwm(self, i: int) -> int:
        mask = int(self.params.get("SERVO_BLH_3DMASK", 0)) if hasattr(self, "params") else 0
        return 1500 if mask >> i & 1 else 1000

    def _is3d(self, i: int) -> bool:
        return bool(int(self._p("SERVO_BLH_3DMASK")) >> i & 1)

    def _table(self, is3d: bool) -> tuple[list[int], list[int], list[float]]:
        """Lookup tables built once from the DShot models: normal-mode throttle 0..2047 ->
        PWM forward, -> PWM reversed, and PWM 1000..2000 -> signed rotor speed [rad/s]."""
        key = bool(is3d)
        t = self._tables.get(key)
        if t is None:
            dcfg = self.cfg.vehicle.dshot
            u = np.arange(DSHOT_MAX + 1)
            stop = 1500 if key else 1000
            if key:
                fwd = pwm_from_dshot(to_3d(dcfg, u, False), True)
                rev = pwm_from_dshot(to_3d(dcfg, u, True), True)
            else:
                fwd = rev = pwm_from_dshot(u, False)
            fwd = np.where(u < DSHOT_MIN, stop, fwd)
            rev = np.where(u < DSHOT_MIN, stop, rev)
            pw = np.arange(1000, 2001)
            d = dshot_from_pwm(pw, key)
            if key:
                un, r = from_3d(dcfg, d)
            else:
                un, r = d.astype(float), np.zeros(d.shape, dtype=bool)
            w = np.where(d < DSHOT_MIN, 0.0, speed_from_dshot(dcfg, un))
            w = np.where(r, -w, w)
            t = ([int(x) for x in fwd], [int(x) for x in rev], [float(x) for x in w])
            self._tables[key] = t
        return t

    def _pwm_for_throttle(self, i: int, u: float, reverse: bool) -> int:
        """PWM [us] that makes output i send normal-mode throttle u (0 = stop)."""
        fwd, rev, _ = self._table(self._is3d(i))
        k = int(_clip(round(u), 0, DSHOT_MAX))
        return rev[k] if reverse else fwd[k]

    def _speed_from_pwm(self, i: int, pwm: int) -> float:
        """Signed rotor speed [rad/s] the ESC runs for this PWM (Eq. 2 on the DShot value)."""
        return self._table(self._is3d(i))[2][int(_clip(pwm, 1000, 2000)) - 1000]

    def _output(self, now: float, thrust: float, torque: Vec3) -> None:
        """Flight code's thrusts -> PWM per output, DO_SET_ACTUATOR overrides on top."""
        mask = int(self._p("SERVO_BLH_3DMASK"))
        is3d = [bool(mask >> i & 1) for i in range(ROTORS)]  # as _is3d / _stop_pwm
        stops = [1500 if d else 1000 for d in is3d]
        pwms = stops
        # in the air the rotors never stop, even at zero throttle: they idle at MOT_SPIN_MIN
        # and keep the attitude (as ArduCopter's spool state "throttle unlimited")
        if self.armed and (thrust > 0 or not self.landed):
            f = self._allocate(thrust, torque, not self.landed)
            tab = self._thrust_table
            top = len(tab) - 1
            u = [tab[min(top, max(0, round(x / THRUST_TABLE_STEP)))] for x in f]
            pwms = [self._pwm_for_throttle(i, u[i], False) for i in range(ROTORS)]
            self._thrust_out = sum(f)
        else:
            self._thrust_out = 0.0
        until = self.actuator_until
        if any(now < u for u in until):
            pwms = [self.actuator_pwm[i] if now < until[i] else pwms[i] for i in range(ROTORS)]
            self._rate_i = [0.0, 0.0, 0.0]
            self._vel_i = [0.0, 0.0, 0.0]
        if not self.armed:
            pwms = stops
        self.pwm = pwms
        # _speed_from_pwm for each output
        self.rotor_cmd = [self._table(is3d[i])[2][int(_clip(pwms[i], 1000, 2000)) - 1000]
                          for i in range(ROTORS)]
        self.plant.set_rotor_commands(np.array(self.rotor_cmd))

    @property
    def actuator_active(self) -> bool:
        """True while any DO_SET_ACTUATOR value is holding (at the last tick's time)."""
        t = self._last_tick if self._last_tick is not None else -math.inf
        return any(t < u for u in self.actuator_until)

    # --- land detector -----------------------------------------------------------------------
    def _land_detector(self, now: float, s: State, dt: float) -> None:
        if not self.armed:
            self.landed = True
            self._land_timer = 0.0
        elif self.landed:
            if self._thrust_out > 0.6 * self._weight and not self.actuator_active:
                self.landed = False
                self._land_timer = 0.0
                self._idle_timer = 0.0
            # auto-disarm: landed, throttle down (or an automatic mode); rotor overrides
            # give no exemption (ArduCopter's motors.cpp knows nothing of them)
            delay = self._p("DISARM_DELAY")
            idle = self._takeoff_alt is None and (
                self.mode not in MANUAL or self._pilot()[3] < 0.05)
            self._idle_timer = self._idle_timer + dt if idle else 0.0
            if delay > 0 and self._idle_timer >= delay:
                self._disarm(now, "auto disarm")
        else:
            speed = math.sqrt(sum(x * x for x in s.vel))
            quiet = s.on_ground and speed < 0.3 and self._thrust_out < 0.8 * self._weight
            self._land_timer = self._land_timer + dt if quiet else 0.0
            if self._land_timer >= LAND_DETECT_SECONDS:
                self.landed = True
                self._takeoff_alt = None
                self._hold_p = None
                self._reset_controllers()
                if self.mode in (Mode.LAND, Mode.RTL):
                    self._disarm(now, "Landed")
        if self.landed:
            self.landed_state = Landed.ON_GROUND
        elif self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_stage == 2):
            self.landed_state = Landed.LANDING
        elif self._takeoff_alt is not None:
            self.landed_state = Landed.TAKEOFF
        else:
            self.landed_state = Landed.IN_AIR

    # --- crash check (ArduCopter's crash_check.cpp) ------------------------------------------
    def _crash_check(self, now: float, s: State, dt: float) -> None:
        """Disarm when, armed in the air (not ACRO/FLIP), the vehicle leans past 15 deg, its
        thrust vector is more than 30 deg off the target, it moves slower than 10 m/s and its
        1 Hz-filtered acceleration is under 3 m/s^2, for 2 s together."""
        v = s.vel
        prev, self._crash_v = self._crash_v, v
        if prev is not None:
            k = 1.0 - math.exp(-2 * math.pi * CRASH_ACCEL_FILTER_HZ * dt)
            acc = [(v[i] - prev[i]) / dt for i in range(3)]
            self._crash_acc = [a0 + k * (a - a0) for a0, a in zip(self._crash_acc, acc,
                                                                   strict=True)]
        lean = math.acos(_clip(math.cos(s.euler[0]) * math.cos(s.euler[1]), -1.0, 1.0))
        crashing = (self.armed and not self.landed and int(self._p("FS_CRASH_CHECK")) != 0
                    and self.mode not in (Mode.ACRO, Mode.FLIP)
                    and math.sqrt(sum(a * a for a in self._crash_acc)) < CRASH_ACCEL_MAX
                    and lean > CRASH_LEAN_MIN and self._thrust_error > CRASH_ANGLE_ERROR
                    and math.sqrt(sum(x * x for x in v)) < CRASH_SPEED_MAX)
        self._crash_time = self._crash_time + dt if crashing else 0.0
        if self._crash_time >= CRASH_TRIGGER_SECONDS:
            acc_n = math.sqrt(sum(a * a for a in self._crash_acc))
            self._statustext(now, f"Crash: Disarming: AngErr={math.degrees(self._thrust_error):.0f}"
                                  f">{math.degrees(CRASH_ANGLE_ERROR):.0f}, Accel={acc_n:.1f}"
                                  f"<{CRASH_ACCEL_MAX:.1f}", R.MAV_SEVERITY_EMERGENCY)
            self._disarm(now, "crash")
            self._crash_time = 0.0

    # --- failsafes ---------------------------------------------------------------------------
    def _should_disarm_on_failsafe(self) -> bool:
        if self.mode in MANUAL:
            return self.landed or self._pilot()[3] < 0.05
        return self.landed

    def _failsafe_action(self, now: float, action: str, what: str) -> None:
        """Carry out "rtl", "land", "alt_hold", "disarm" or "warn" (the last does nothing
        more)."""
        if not self.armed or action == "warn":
            return
        if self._should_disarm_on_failsafe() or action == "disarm":
            self._disarm(now, what)
        elif action == "rtl":
            if self._set_mode(now, Mode.RTL, reason=what) != RES_ACCEPTED:
                self._set_mode(now, Mode.LAND, reason=what)  # no position: land here
        elif action == "land":
            self._set_mode(now, Mode.LAND, reason=what)
        elif action == "alt_hold":
            self._set_mode(now, Mode.ALT_HOLD, reason=what)

    def _failsafes(self, now: float, s: State) -> None:
        # EKF: the position is lost (external navigation stopped) in a position mode
        if self.uses_extnav():
            lost = not self.extnav.valid(now)
            act = int(self._p("FS_EKF_ACTION"))
            if lost and self.armed and not self.landed and not self.failsafe_ekf and (
                    self.mode in POSITION_MODES or (act == 3 and self.mode != Mode.LAND)):
                self.failsafe_ekf = True
                self._statustext(now, "EKF Failsafe: position lost", R.MAV_SEVERITY_CRITICAL)
                self._failsafe_action(now, "alt_hold" if act == 2 else "land", "EKF Failsafe")
            elif not lost and self.failsafe_ekf:
                self.failsafe_ekf = False
                self._statustext(now, "EKF Failsafe Cleared", R.MAV_SEVERITY_CRITICAL)
        # GCS heartbeat loss
        en = int(self._p("FS_GCS_ENABLE"))
        if en and self.gcs_last_seen is not None and self.armed:
            lost = now - self.gcs_last_seen > self._p("FS_GCS_TIMEOUT")
            if lost and not self.failsafe_gcs:
                self.failsafe_gcs = True
                self._statustext(now, "GCS Failsafe", R.MAV_SEVERITY_CRITICAL)
                self._failsafe_action(now, FS_GCS_ACTIONS.get(en, "land"), "GCS Failsafe")
        if self.failsafe_gcs and self.gcs_last_seen is not None and \
                now - self.gcs_last_seen <= self._p("FS_GCS_TIMEOUT"):
            self.failsafe_gcs = False
            self._statustext(now, "GCS Failsafe Cleared", R.MAV_SEVERITY_CRITICAL)
        # pilot input (MANUAL_CONTROL) loss while flying by hand
        if self.armed and self.mode in MANUAL and not self.landed and \
                self.manual_time is not None and now - self.manual_time > RC_OVERRIDE_TIME:
            if not self.failsafe_radio:
                self.failsafe_radio = True
                self._statustext(now, "Radio Failsafe", R.MAV_SEVERITY_CRITICAL)
                self._set_mode(now, Mode.LAND, reason="Radio Failsafe")
        elif self.manual_time is not None and now - self.manual_time <= RC_OVERRIDE_TIME:
            self.failsafe_radio = False
        # battery: voltage below the limit for BATT_LOW_TIMER, or remaining capacity
        cap = self._p("BATT_CAPACITY")
        remaining = cap - s.mah
        timer = self._p("BATT_LOW_TIMER")
        crt_v, low_v = self._p("BATT_CRT_VOLT"), self._p("BATT_LOW_VOLT")
        self._batt_crt_since = (self._batt_crt_since if self._batt_crt_since is not None
                                else now) if crt_v > 0 and s.voltage < crt_v else None
        self._batt_low_since = (self._batt_low_since if self._batt_low_since is not None
                                else now) if low_v > 0 and s.voltage < low_v else None
        crt = (self._batt_crt_since is not None and now - self._batt_crt_since >= timer) or \
            (self._p("BATT_CRT_MAH") > 0 and remaining < self._p("BATT_CRT_MAH"))
        low = (self._batt_low_since is not None and now - self._batt_low_since >= timer) or \
            (self._p("BATT_LOW_MAH") > 0 and remaining < self._p("BATT_LOW_MAH"))
        if crt and self.failsafe_batt < 2:
            self.failsafe_batt = 2
            self._statustext(now, f"Battery 1 is critical {s.voltage:.2f}V used "
                                  f"{s.mah:.0f} mAh", R.MAV_SEVERITY_CRITICAL)
            self._failsafe_action(now, BATT_FS_ACTIONS.get(int(self._p("BATT_FS_CRT_ACT")),
                                                           "warn"), "Battery critical")
        elif low and self.failsafe_batt < 1:
            self.failsafe_batt = 1
            self._statustext(now, f"Battery 1 is low {s.voltage:.2f}V used {s.mah:.0f} mAh",
                             R.MAV_SEVERITY_CRITICAL)
            self._failsafe_action(now, BATT_FS_ACTIONS.get(int(self._p("BATT_FS_LOW_ACT")),
                                                           "warn"), "Battery low")

    # --- arming and modes ------------------------------------------------------------------------
    def prearm_failures(self, now: float) -> list[str]:
        """Why arming would be refused now (empty: it would arm)."""
        if int(self._p("ARMING_CHECK")) == 0:
            return []
        out = []
        s = self.sense()
        amax = math.radians(self._p("ANGLE_MAX") / 100)
        # ArduCopter: the angle between body z and vertical, acos(cos(roll) cos(pitch))
        tilt = math.acos(_clip(math.cos(s.euler[0]) * math.cos(s.euler[1]), -1.0, 1.0))
        if tilt > amax:
            out.append("Leaning")
        if self.failsafe_batt:
            out.append("Battery failsafe")
        arm_v = self._p("BATT_ARM_VOLT")
        if arm_v > 0 and s.voltage < arm_v:
            out.append(f"Battery below minimum arming voltage {arm_v:.1f}V")
        if self.failsafe_gcs:
            out.append("GCS failsafe on")
        if self.mode in MANUAL and self.manual_time is not None:
            th = self._pilot()[3]
            if (self.mode == Mode.STABILIZE and th > 0.05) or \
                    (self.mode == Mode.ALT_HOLD and th > 0.55):
                out.append("Throttle too high")
        return out

    def _arm(self, now: float, force: bool) -> int:
        if self.armed:
            return RES_ACCEPTED
        if self.mode not in ARMABLE:  # an arm check, made even when forced (ArduCopter's)
            self._statustext(now, f"Arm: {self.mode.name} mode not armable",
                             R.MAV_SEVERITY_CRITICAL)
            return RES_FAILED
        if not force:
            fails = self.prearm_failures(now)
            if fails:
                for f in fails:  # on an arm command ArduCopter prefixes them "Arm:"
                    self._statustext(now, f"Arm: {f}", R.MAV_SEVERITY_CRITICAL)
                return RES_FAILED
        self.armed = True
        self.landed = True
        s = self.sense()
        self.home_ned = s.pos
        self._yaw_target = s.euler[2]
        self._reset_controllers()
        self._statustext(now, "Arming motors", R.MAV_SEVERITY_INFO)
        self._pending.append(self._home_msg(now))
        return RES_ACCEPTED

    def _disarm(self, now: float, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self.landed = True
        self._takeoff_alt = None
        self._reset_controllers()
        self._statustext(now, f"Disarming motors ({why})", R.MAV_SEVERITY_INFO)

    def _set_mode(self, now: float, mode: int, reason: str = "GCS") -> int:
        try:
            m = Mode(int(mode))
        except ValueError:
            return RES_FAILED
        if m not in SUPPORTED:
            return RES_FAILED
        if m == self.mode:
            return RES_ACCEPTED
        if m in POSITION_MODES and not self.position_ok(now):
            self._statustext(now, f"Mode change to {m.name} failed: requires position",
                             R.MAV_SEVERITY_WARNING)
            return RES_FAILED
        if m == Mode.LAND or m == Mode.RTL:
            self._takeoff_alt = None
        self.mode = m
        self._hold_p = None
        self._rtl_stage = 0
        self._guided_p = None
        self._guided_vel_mode = False
        self._guided_v = (0.0, 0.0, 0.0)
        self._guided_yaw = None
        self._guided_yaw_rate = 0.0
        self._takeoff_alt = None
        self._shaper_ready = False
        if self.log is not None:
            self.log.write("MODE", self._us(now), int(m), int(m), 1 if reason == "GCS" else 0)
        return RES_ACCEPTED

    # --- messages in ----------------------------------------------------------------------------
    def handle(self, msg: Msg, now: float, src: tuple[int, int] | None = None) -> list[Msg]:
        """One incoming message -> replies. ``src`` (system, component) overrides the header
        (in-process callers build messages without one). Malformed content is ignored."""
        if self.silent(now):
            return []
        try:
            sysid, compid = src if src is not None else (msg.get_srcSystem(),
                                                         msg.get_srcComponent())
            handler = self._handlers.get(msg.get_type())
            if handler is None:
                return []
            out = handler(self, msg, now, int(sysid), int(compid))
        except (AttributeError, TypeError, ValueError, OverflowError):
            return []
        pend, self._pending = self._pending, []
        return out + pend

    def _for_me(self, target: int) -> bool:
        return target in (0, SYSID)

    def _on_heartbeat(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if sysid == int(self._p("MAV_GCS_SYSID")):
            self.gcs_last_seen = now
        return []

    def _on_command_long(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if not self._for_me(msg.target_system):
            return []
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        return self._command(now, int(msg.command), params, sysid, compid)

    def _on_command_int(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if not self._for_me(msg.target_system):
            return []
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                  msg.z)
        return self._command(now, int(msg.command), params, sysid, compid)

    def _ack(self, cmd: int, result: int, sysid: int, compid: int) -> Msg:
        return mav.MAVLink_command_ack_message(cmd, result, 0, 0, sysid, compid)

    def _command(self, now: float, cmd: int, p: tuple[float, ...], sysid: int,
                 compid: int) -> list[Msg]:
        extra: list[Msg] = []
        result: int
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - FORCE_MAGIC) < 0.5
            if p[0] >= 0.5:
                result = self._arm(now, force)
            elif not self.armed:
                result = RES_ACCEPTED
            elif self.landed or force:
                self._disarm(now, "GCS" if not force else "GCS kill")
                result = RES_ACCEPTED
            else:
                self._statustext(now, "Disarm refused: not landed", R.MAV_SEVERITY_WARNING)
                result = RES_FAILED
        elif cmd == R.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(now, int(p[1]) if _finite(p[1]) else -1)
        elif cmd == R.MAV_CMD_NAV_TAKEOFF:
            result = self._takeoff(now, p[6])
        elif cmd == R.MAV_CMD_NAV_LAND:
            result = self._set_mode(now, Mode.LAND)
        elif cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self._set_mode(now, Mode.RTL)
        elif cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(now, p[0], p[1])
        elif cmd == R.MAV_CMD_REQUEST_MESSAGE:
            m = self._message_now(now, int(p[0]) if _finite(p[0]) else -1)
            result = RES_ACCEPTED if m is not None else RES_FAILED
            extra = [m] if m is not None else []
        elif cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = RES_ACCEPTED
            extra = [self._autopilot_version()]
        elif cmd == R.MAV_CMD_DO_SET_ACTUATOR:
            result = self._set_actuator(now, p)
        elif cmd == R.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) == 1 and not self.armed:
                ack = self._ack(cmd, RES_ACCEPTED, sysid, compid)
                self.reboot(now)
                self._pending = []
                return [ack]
            result = RES_FAILED if self.armed else RES_UNSUPPORTED
        elif cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            if _finite(p[1]) and p[1] > 0:
                self.params["WPNAV_SPEED"] = p[1] * 100
                result = RES_ACCEPTED
            else:
                result = RES_DENIED
        elif cmd == R.MAV_CMD_DO_SET_SERVO:
            # ArduPilot refuses DO_SET_SERVO on motor outputs
            result = RES_FAILED if 1 <= p[0] <= ROTORS else RES_ACCEPTED
        else:
            result = RES_UNSUPPORTED
        return [self._ack(cmd, result, sysid, compid), *extra]

    def _takeoff(self, now: float, alt: float) -> int:
        if self.mode != Mode.GUIDED or not self.armed:
            return RES_FAILED
        if not self.landed:
            return RES_FAILED  # ArduCopter: a take-off once airborne fails, resent or not
        if not _finite(alt) or alt <= 0:
            return RES_DENIED
        if self._takeoff_alt is not None:
            return RES_ACCEPTED  # resent command: idempotent
        self._takeoff_alt = float(alt)
        self._hold_p = None
        self._shaper_ready = False
        self.landed = False
        self._statustext(now, f"Takeoff to {alt:.1f} m", R.MAV_SEVERITY_INFO)
        return RES_ACCEPTED

    def _set_actuator(self, now: float, p: tuple[float, ...]) -> int:
        vals = p[:ROTORS]
        if any(not math.isnan(v) and not -1.0 <= v <= 1.0 for v in vals):
            return RES_DENIED
        if not _finite(p[6]) or int(p[6]) != 0:
            return RES_UNSUPPORTED  # only actuator set 0 (motors 1..4), as the script
        if not self.armed and any(_finite(v) and v != 0 for v in vals):
            return RES_TEMPORARILY_REJECTED
        until = now + self.cfg.links.rotors.actuator_timeout
        pwm = pwm_from_actuator(self.cfg.vehicle.dshot, [0.0 if not _finite(v) else v
                                                        for v in vals])
        for i, v in enumerate(vals):
            if _finite(v):
                self.actuator[i] = float(v)
                self.actuator_pwm[i] = int(pwm[i])
                self.actuator_until[i] = until
        return RES_ACCEPTED

    def _set_interval(self, now: float, msg_id: float, interval_us: float) -> int:
        if not _finite(msg_id) or int(msg_id) not in STREAMS or not _finite(interval_us):
            return RES_FAILED
        mid = int(msg_id)
        if interval_us < 0:
            self.intervals[mid] = None
        elif interval_us == 0:
            self.intervals[mid] = STREAMS[mid]
        else:
            self.intervals[mid] = max(interval_us * 1e-6, 1e-3)
        self._next_due.pop(mid, None)
        self._earliest_due = -math.inf
        return RES_ACCEPTED

    def _on_set_mode(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if self._for_me(msg.target_system):
            self._set_mode(now, int(msg.custom_mode))
        return []

    def _on_manual_control(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if not self._for_me(msg.target) or sysid != int(self._p("MAV_GCS_SYSID")):
            return []
        vals = (float(msg.x), float(msg.y), float(msg.z), float(msg.r))
        if not all(_finite(v) for v in vals):
            return []
        self.manual = vals
        self.manual_time = now
        return []

    def _on_set_position_target_local_ned(self, msg: Msg, now: float, sysid: int,
                                          compid: int) -> list[Msg]:
        if not self._for_me(msg.target_system) or self.mode != Mode.GUIDED or not self.armed:
            return []
        tm = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in (R.MAV_FRAME_LOCAL_NED, R.MAV_FRAME_LOCAL_OFFSET_NED,
                         R.MAV_FRAME_BODY_NED, R.MAV_FRAME_BODY_OFFSET_NED):
            return []
        pos_ok = not tm & 0x7
        vel_ok = not tm & 0x38
        acc_ok = not tm & 0x1C0
        if not (pos_ok or vel_ok or acc_ok):
            return []
        vals = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz]
        if not all(_finite(float(v)) for v in vals):
            return []
        s = self.sense()
        yaw = s.euler[2]
        c, sn = math.cos(yaw), math.sin(yaw)

        def rot(x: float, y: float) -> tuple[float, float]:
            return (c * x - sn * y, sn * x + c * y)

        if frame in (R.MAV_FRAME_BODY_NED, R.MAV_FRAME_BODY_OFFSET_NED):
            vx, vy = rot(msg.vx, msg.vy)
        else:
            vx, vy = msg.vx, msg.vy
        v = (float(vx), float(vy), float(msg.vz)) if vel_ok else (0.0, 0.0, 0.0)
        if pos_ok:
            px, py, pz = float(msg.x), float(msg.y), float(msg.z)
            if frame == R.MAV_FRAME_LOCAL_OFFSET_NED:
                px, py, pz = px + s.pos[0], py + s.pos[1], pz + s.pos[2]
            elif frame == R.MAV_FRAME_BODY_OFFSET_NED:
                bx, by = rot(px, py)
                px, py, pz = bx + s.pos[0], by + s.pos[1], pz + s.pos[2]
            self._guided_p = (px, py, pz)
            self._guided_v = v
            self._guided_vel_mode = False
        elif vel_ok:
            self._guided_v = v
            self._guided_vel_mode = True
        else:
            # acceleration only: approximate as a velocity ramp from the current velocity
            self._guided_v = (s.vel[0] + float(msg.afx) * 0.5, s.vel[1] + float(msg.afy) * 0.5,
                              s.vel[2] + float(msg.afz) * 0.5)
            self._guided_vel_mode = True
        self._guided_time = now
        self._guided_yaw = None if tm & 0x400 or not _finite(float(msg.yaw)) else \
            _wrap(float(msg.yaw))
        self._guided_yaw_rate = 0.0 if tm & 0x800 or not _finite(float(msg.yaw_rate)) else \
            float(msg.yaw_rate)
        if self._takeoff_alt is not None and not self.landed:
            self._takeoff_alt = None
        return []

    def _on_param_request_list(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if not self._for_me(msg.target_system):
            return []
        return [self._param_msg(n) for n in self._param_names]

    def _on_param_request_read(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if not self._for_me(msg.target_system):
            return []
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(self._param_names):
                return [self._param_msg(self._param_names[msg.param_index])]
            return []
        return [self._param_msg(name)] if name in self.params else []

    def _on_param_set(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if not self._for_me(msg.target_system):
            return []
        name = _param_name(msg.param_id)
        if name not in self.params or not _finite(float(msg.param_value)):
            return []
        value = float(msg.param_value)
        if PARAMS[name].ptype != _F:
            value = float(round(value))
        if name == "MAV_SYSID":
            value = float(SYSID)
        self.params[name] = value
        if self.log is not None:
            self.log.write("PARM", self._us(now), name, value, self._default(name))
        return [self._param_msg(name)]

    def _on_timesync(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if msg.tc1 != 0:
            return []
        return [mav.MAVLink_timesync_message(int(now * 1e9), msg.ts1)]

    def _on_vision(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        self.vision = msg
        self.vision_count += 1
        if int(self._p("VISO_TYPE")) > 0 and msg.get_type() == "VISION_POSITION_ESTIMATE":
            self.extnav.receive(msg, now, self._p("VISO_DELAY_MS") / 1000.0)
        return []

    def _on_origin(self, msg: Msg, now: float, sysid: int, compid: int) -> list[Msg]:
        if self._for_me(msg.target_system):
            self.origin_set = True
        return []

    # --- external navigation (drivers/fake/extnav.py) -------------------------------------
    def uses_extnav(self) -> bool:
        """The EKF's horizontal position comes from external navigation (vision)."""
        return int(self._p("VISO_TYPE")) > 0 and \
            int(self._p("EK3_SRC1_POSXY")) == SOURCE_EXTNAV

    def position_ok(self, now: float) -> bool:
        """The EKF has a horizontal position: always from the plant, and from vision only
        with an EKF origin (SET_GPS_GLOBAL_ORIGIN since boot: without one ArduCopter's EKF3
        has no absolute position, so no LOCAL_POSITION_NED and no GUIDED)."""
        return not self.uses_extnav() or (self.origin_set and self.extnav.valid(now))

    def _navigate(self, now: float, s: State) -> None:
        """Replace the sensed position by the external-navigation estimate (kept as last
        known while there is none: the position modes are then refused or failsafed)."""
        use_z = int(self._p("EK3_SRC1_POSZ")) == SOURCE_EXTNAV
        p = self.extnav.position(now, s.vel, s.pos[2], use_z)
        if p is not None:
            s.pos = p
            self._nav_last = p
        else:
            last = getattr(self, "_nav_last", None)
            if last is not None:
                s.pos = (last[0], last[1], s.pos[2] if not use_z else last[2])

    _handlers: ClassVar[dict[str, Callable[[FakeFC, Msg, float, int, int], list[Msg]]]] = {
        "HEARTBEAT": _on_heartbeat,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "MANUAL_CONTROL": _on_manual_control,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
        "VISION_POSITION_ESTIMATE": _on_vision,
        "ODOMETRY": _on_vision,
        "SET_GPS_GLOBAL_ORIGIN": _on_origin,
    }

    # --- messages out --------------------------------------------------------------------------
    def _default(self, name: str) -> float:
        d = PARAMS[name].default
        return self._config_default(name) if d is None else float(d)

    def _param_msg(self, name: str) -> Msg:
        return mav.MAVLink_param_value_message(
            name.encode(), self.params[name], PARAMS[name].ptype, len(self._param_names),
            self._param_names.index(name))

    def _statustext(self, now: float, text: str, severity: int) -> None:
        self.events.append(text)
        self._pending.append(mav.MAVLink_statustext_message(severity, text[:50].encode()))
        if self.log is not None and not self.log.closed:
            self.log.write("MSG", self._us(now), text[:64])

    def _us(self, now: float) -> int:
        return max(0, round((now - self.boot_time) * 1e6))

    def _stream_due(self, now: float) -> bool:
        return bool(self._pending) or now >= self._earliest_due - 1e-9

    def _streams(self, now: float, s: State) -> list[Msg]:
        if now < self._earliest_due - 1e-9:
            # nothing is due: every stream with an interval has its next time (a change of
            # interval resets _earliest_due), so the loop below would send nothing
            return []
        out = []
        for mid, interval in self.intervals.items():
            if interval is None:
                continue
            due = self._next_due.get(mid)
            if due is None or now >= due - 1e-9:
                m = self._make(mid, now, s)
                if m is not None:
                    out.append(m)
                base = now if due is None or now - due > interval else due
                self._next_due[mid] = base + interval
        self._earliest_due = min((self._next_due[m] for m, iv in self.intervals.items()
                                  if iv is not None and m in self._next_due), default=math.inf)
        return out

    def _message_now(self, now: float, mid: int) -> Msg | None:
        if mid == R.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if mid in STREAMS:
            return self._make(mid, now, self.sense())
        return None

    def _autopilot_version(self) -> Msg:
        caps = (R.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | R.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | R.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | R.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | R.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | R.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION)
        return mav.MAVLink_autopilot_version_message(
            caps, FW_VERSION, 0, 0, 0, b"\x00" * 8, b"\x00" * 8, b"\x00" * 8, 0x1209, 0x5741,
            0x52514431, bytes(18))

    def _global(self, ned: Vec3) -> tuple[int, int, int]:
        f = self.cfg.fakes
        lat = f.home_lat + math.degrees(ned[0] / EARTH_RADIUS)
        lon = f.home_lon + math.degrees(ned[1] / (EARTH_RADIUS * math.cos(math.radians(
            f.home_lat))))
        return round(lat * 1e7), round(lon * 1e7), round((f.home_alt - ned[2])
                                                                         * 1000)

    def _home_msg(self, now: float) -> Msg:
        h = self.home_ned
        lat, lon, alt = self._global(h)
        return mav.MAVLink_home_position_message(lat, lon, alt, h[0], h[1], h[2],
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                 int(now * 1e6))

    def _base_mode(self) -> int:
        b: int = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | R.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in MANUAL:
            b |= R.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in (Mode.GUIDED, Mode.RTL, Mode.LAND, Mode.LOITER, Mode.POSHOLD,
                         Mode.BRAKE):
            b |= R.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            b |= R.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def _make(self, mid: int, now: float, s: State) -> Msg | None:
        tb = self.time_boot_ms(now)
        if mid == R.MAVLINK_MSG_ID_HEARTBEAT:
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            if self.failsafe_gcs or self.failsafe_batt or self.failsafe_radio:
                status = R.MAV_STATE_CRITICAL
            return mav.MAVLink_heartbeat_message(R.MAV_TYPE_QUADROTOR,
                                                 R.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 self._base_mode(), int(self.mode), status, 3)
        if mid == R.MAVLINK_MSG_ID_ATTITUDE:
            r, p, y = s.euler
            return mav.MAVLink_attitude_message(tb, r, p, y, *s.rates)
        if mid == R.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mav.MAVLink_attitude_quaternion_message(tb, *s.q, *s.rates,
                                                           [0.0, 0.0, 0.0, 0.0])
        if mid == R.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not self.position_ok(now):
                return None  # the EKF has no position (external navigation lost)
            return mav.MAVLink_local_position_ned_message(tb, *s.pos, *s.vel)
        if mid == R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self._global(s.pos)
            rel = round(-(s.pos[2] - self.home_ned[2]) * 1000)
            hdg = round(math.degrees(s.euler[2]) * 100) % 36000
            vx, vy, vz = (int(_clip(round(x * 100), -32768, 32767)) for x in s.vel)
            return mav.MAVLink_global_position_int_message(tb, lat, lon, alt, rel, vx, vy, vz,
                                                           hdg)
        if mid == R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.MAVLink_extended_sys_state_message(R.MAV_VTOL_STATE_UNDEFINED,
                                                          int(self.landed_state))
        if mid == R.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_msg(now)
        if mid == R.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (R.MAV_SYS_STATUS_SENSOR_3D_GYRO | R.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | R.MAV_SYS_STATUS_SENSOR_3D_MAG | R.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | R.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                       | R.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                       | R.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                       | R.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                       | R.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | R.MAV_SYS_STATUS_SENSOR_BATTERY
                       | R.MAV_SYS_STATUS_AHRS)
            health = sensors
            if self.failsafe_batt:
                health &= ~R.MAV_SYS_STATUS_SENSOR_BATTERY
            if self.armed or not self.prearm_failures(now):
                health |= R.MAV_SYS_STATUS_PREARM_CHECK
            present = sensors | R.MAV_SYS_STATUS_PREARM_CHECK
            return mav.MAVLink_sys_status_message(
                present, present, health, 200, int(_clip(s.voltage * 1000, 0, 65535)),
                int(_clip(s.current * 100, -1, 32767)), self._remaining_pct(s), 0, 0, 0, 0, 0,
                0, 0, 0, 0)
        if mid == R.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = self.cfg.vehicle.battery.cells
            cell_mv = int(_clip(s.voltage / cells * 1000, 0, 65534))
            volts = [cell_mv] * cells + [65535] * (10 - cells)
            state = (R.MAV_BATTERY_CHARGE_STATE_CRITICAL if self.failsafe_batt == 2 else
                     R.MAV_BATTERY_CHARGE_STATE_LOW if self.failsafe_batt == 1 else
                     R.MAV_BATTERY_CHARGE_STATE_OK)
            return mav.MAVLink_battery_status_message(
                0, R.MAV_BATTERY_FUNCTION_ALL, R.MAV_BATTERY_TYPE_LIPO, 32767, volts[:10],
                int(_clip(s.current * 100, -1, 32767)), int(s.mah), -1,
                self._remaining_pct(s), 0, state, [0, 0, 0, 0], 0, 0)
        if mid == R.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4:
            self.esc_count = (self.esc_count + 1) % 65536
            rpm = [int(_clip(abs(w) * 60 / (2 * math.pi), 0, 65535))
                   for w in self.plant.rotor_speeds().tolist()]
            cur = int(_clip(s.current / ROTORS * 100, 0, 65535))
            volt = int(_clip(s.voltage * 100, 0, 65535))
            mah = int(_clip(s.mah / ROTORS, 0, 65535))
            return mav.MAVLink_esc_telemetry_1_to_4_message([30] * 4, [volt] * 4, [cur] * 4,
                                                            [mah] * 4, rpm,
                                                            [self.esc_count] * 4)
        if mid == R.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.MAVLink_system_time_message(0, tb)
        if mid == R.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            pw = [*self.pwm, *([0] * (16 - ROTORS))]
            return mav.MAVLink_servo_output_raw_message(int(now * 1e6) & 0xFFFFFFFF, 0, *pw)
        return None

    def _remaining_pct(self, s: State) -> int:
        cap = self._p("BATT_CAPACITY")
        return int(_clip(100 * (1 - s.mah / cap), 0, 100)) if cap > 0 else -1

    # --- DataFlash -------------------------------------------------------------------------------
    def _log(self, now: float, s: State) -> None:
        log = self.log
        if log is None or log.closed:
            return
        us = self._us(now)
        if now - self._last_log >= LOG_INTERVAL - 1e-9:
            self._last_log = now
            log.write("RCOU", us, *self.pwm, *([0] * (14 - ROTORS)))
            poles = self._p("SERVO_BLH_POLES")
            for i, w in enumerate(self.plant.rotor_speeds().tolist()):
                rpm = abs(w) * 60 / (2 * math.pi)
                log.write("ESC", us, i, rpm, rpm * poles / 2, s.voltage, s.current / ROTORS,
                          30.0, s.mah / ROTORS, 30.0, 0)
            d = self._des_euler
            r, p, y = s.euler
            log.write("ATT", us, math.degrees(d[0]), math.degrees(r), math.degrees(d[1]),
                      math.degrees(p), math.degrees(d[2]) % 360, math.degrees(y) % 360,
                      0.0, 0.0, 3)
            alt = -(s.pos[2] - self.home_ned[2])
            log.write("CTUN", us, self._thrust_out / (ROTORS * self._thrust_max),
                      self._weight / (ROTORS * self._thrust_max),
                      -(self._shaper.p[2] - self.home_ned[2]), alt, -self._shaper.v[2],
                      -s.vel[2])
        if now - self._last_log_bat >= LOG_BAT_INTERVAL - 1e-9:
            self._last_log_bat = now
            log.write("BAT", us, 0, s.voltage, s.voltage, s.current, s.mah, 0.0, 25.0,
                      self.cfg.vehicle.battery.internal_resistance, self._remaining_pct(s))

    def close(self) -> None:
        """Close the DataFlash log (if any)."""
        if self.log is not None:
            self.log.close()
