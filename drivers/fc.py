"""The flight-controller driver: ArduCopter over MAVLink through MAVSDK's native binding (v4).

What it does: connects from ``cfg.url`` (``serial:///dev/ttyTHS0:921600`` on the Jetson,
``udpout://127.0.0.1:PORT`` here) as its own MAVLink system (``cfg.system_id``, component 191,
MAVSDK sends the companion's HEARTBEAT at 1 Hz); turns telemetry into :class:`Measurement`
values stamped with the injected clock (so every one has an age); arms, disarms, takes off,
lands and changes mode; streams GUIDED position or velocity setpoints at
``cfg.setpoint_rate``; sends the rotors' MAV_CMD_DO_SET_ACTUATOR; declares the link lost and
reconnects (drivers/base.py supervises) when nothing arrives from the FC for ``cfg.timeout``.

Telemetry on request: ArduCopter 4.7 streams nothing unless asked (every ``MAVn_*`` rate is
0), so the driver asks for every message it depends on (:data:`STREAMS`, one
MAV_CMD_SET_MESSAGE_INTERVAL each) when the link comes up, and again whenever the FC's
heartbeat flows but that telemetry does not (:data:`STREAM_GAP`; an FC that rebooted has
forgotten the intervals).

Link liveness is judged on telemetry, not heartbeats: only the streamed telemetry refreshes
the link, so an FC that answers heartbeats but streams nothing shows degraded, then lost (and
is reconnected). A missing HEARTBEAT alone also drops the link after :data:`HEARTBEAT_LOSS`
(3 s, MAVSDK's own rule); its age is ``telemetry.heartbeat``'s.

Preflight at connect: the firmware version (AUTOPILOT_VERSION) and the parameters rqd relies
on (:data:`PREFLIGHT_PARAMS`, 4.5 to 4.7 names) are read; what is missing or wrong is in
:attr:`FcDriver.preflight` by parameter name, and :meth:`FcDriver.arm` refuses with it.
With external navigation as the EKF's position source (``EK3_SRC1_POSXY`` = 6) the driver
sets the EKF origin (SET_GPS_GLOBAL_ORIGIN, ``cfg.ekf_origin``) each time it asks for the
streams, so after every boot too.

Arming (:meth:`FcDriver.arm`) goes through COMMAND_LONG 400 so that the FC's own answer comes
back: from a mode ArduCopter cannot arm in (LAND, BRAKE, RTL, AUTO, ...) the driver first
switches to GUIDED (STABILIZE when the FC has no position); a refusal raises at once with the
ack's result and the ``PreArm:`` / ``Arm:`` texts the FC sent with it.

Frames: rqd is ENU (world) and FLU (body); MAVLink is NED and FRD. The conversion lives in
:func:`ned_to_enu`, :func:`enu_to_ned`, :func:`euler_frd_ned_to_flu_enu` and
:func:`yaw_enu_to_ned`, nowhere else in this module.

Which path each message takes, and why:

=============================  ==========================  ======================================
message                        path                        why
=============================  ==========================  ======================================
HEARTBEAT (FC's)               mavlink_direct subscribe    its own age (MAVSDK only says "lost"
                                                           after 3 s); armed and ArduCopter
                                                           mode number as sent
HEARTBEAT (ours)               MAVSDK (always_send)        it is MAVSDK's job
ATTITUDE                       telemetry.attitude_euler,   MAVSDK decodes; attitude_quaternion
                               attitude_angular_velocity   needs ATTITUDE_QUATERNION, which
                                                           ArduPilot does not stream by default
LOCAL_POSITION_NED             telemetry.position_         MAVSDK decodes
                               velocity_ned
EXTENDED_SYS_STATE             telemetry.landed_state      MAVSDK decodes
BATTERY_STATUS / SYS_STATUS    telemetry.battery           MAVSDK decodes
ESC_TELEMETRY_1_TO_4           mavlink_direct subscribe    MAVSDK's telemetry has no ESC data
arm (400)                      mavlink_direct send_command the ack's own MAV_RESULT (MAVSDK's
                                                           arm hides it and sets BRAKE, which
                                                           ArduCopter cannot arm in)
disarm (400)                   action.disarm_async         MAVSDK retries, acks, ArduPilot quirks
take-off (176 GUIDED, 22)      action.takeoff_async        same; altitude via set_takeoff_alt.
land (21)                      action.land_async           same
SET_MESSAGE_INTERVAL (511)     mavlink_direct send_command 4.7 streams nothing unasked
PARAM_REQUEST_READ,            mavlink_direct send_message the preflight check; the EKF origin
SET_GPS_GLOBAL_ORIGIN                                      with external navigation
STATUSTEXT, PARAM_VALUE,       mavlink_direct subscribe    the FC's reasons, parameters, version
AUTOPILOT_VERSION
mode change (176)              mavlink_direct send_command MAVSDK has no generic ArduCopter
                                                           set-mode; send_command returns the ack
SET_POSITION_TARGET_LOCAL_NED  offboard.set_position_ned / MAVSDK keeps its own 20 Hz stream;
                               set_velocity_ned, re-set    the driver re-sets the latest at
                               at setpoint_rate            cfg.setpoint_rate so a reconnect or a
                                                           rate above 20 Hz is covered
offboard start / stop          offboard.start/stop_async   GUIDED (176 p2=4) / BRAKE (17)
DO_SET_ACTUATOR (187)          mavlink_direct send_message MAVSDK's set_actuator sends 183 on
                               (COMMAND_LONG as JSON),     ArduPilot; send_command would resend
                               acks seen by subscribing    a stale rotor command 4 times over 2 s
                               to COMMAND_ACK              and block a thread per command, so
                                                           the stream is fire-and-forget and
                                                           the acks give the rotor link's health
probe of the rotor script      mavlink_direct send_command one 187 with all rotors NaN: the ack
                                                           says whether the script is there
=============================  ==========================  ======================================

Threads: MAVSDK's callbacks arrive on its own thread and are handed to the event loop with
``call_soon_threadsafe``; its calls that may block (connection, plugin set-up, setters, sends,
teardown) run in this driver's own small thread pools, never on the loop; commands use the
callback (``*_async``) variants and every await has a deadline (``cfg.command_timeout``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import enum
import json
import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NoReturn

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rqd.config.links import FlightControllerLink
from rqd.controllers import frames as fr
from rqd.drivers.base import (
    Backoff,
    Clock,
    Driver,
    DriverError,
    DriverTimeout,
    Measurement,
    deadline,
)
from rqd.drivers.mavlink_signing import SigningHop, signing_of

F64 = NDArray[np.float64]

# ---- protocol constants (pymavlink's definitions) --------------------------------------------
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_DO_SET_ACTUATOR = mavlink.MAV_CMD_DO_SET_ACTUATOR
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_NAMES: dict[int, str] = {int(k): v.name for k, v in mavlink.enums["MAV_RESULT"].items()}
COPTER_MODES: dict[int, str] = dict(mavutil.mode_mapping_acm)
"""ArduCopter custom_mode number -> name (STABILIZE 0, GUIDED 4, LAND 9, BRAKE 17, ...)."""
COPTER_MODE_NUMBERS: dict[str, int] = {v: k for k, v in COPTER_MODES.items()}
HEARTBEAT_LOSS = 3.0
STREAMS: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 25.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4: 10.0,
}
"""Message id -> rate [Hz] the driver asks the FC for (MAV_CMD_SET_MESSAGE_INTERVAL)."""
STREAM_GAP = 1.0
"""Heartbeats arrive but no ATTITUDE for this long [s]: ask for the streams again."""
MIN_FIRMWARE = (4, 5)
"""Oldest ArduCopter (major, minor) rqd is tested against."""
ARMABLE_MODES = frozenset({"STABILIZE", "ACRO", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD",
                           "DRIFT", "SPORT", "FLOWHOLD", "GUIDED_NOGPS"})
"""ArduCopter modes it arms in (LAND, BRAKE, RTL, AUTO, ... refuse: "mode not armable")."""
EKF_SOURCE_EXTNAV = 6
"""EK3_SRC1_POSXY value of external navigation."""
PREFLIGHT_PARAMS: tuple[tuple[str, ...], ...] = (
    ("MAV_GCS_SYSID", "SYSID_MYGCS"),
    ("DISARM_DELAY",),
    ("FRAME_CLASS",),
    ("EK3_SRC1_POSXY",),
)
"""Parameters read at connect; each tuple holds one parameter's names, newest (4.7) first."""
FRAME_CLASS_6DOF = 16
"""FRAME_CLASS of the 6DoF scripting frame the rotor script defines (drivers/ardupilot)."""
TEXTS_AFTER_ACK = 0.3
"""How long [s] after a refused arm the driver waits for the FC's PreArm texts."""
"""No HEARTBEAT this long [s] also drops the link, even while other messages flow (ArduPilot
sends it at 1 Hz; MAVSDK itself gives a system up after 3 s)."""
VISION_IN_FLIGHT = 4
"""External poses waiting for the sending thread at most (more are dropped)."""
ACTUATOR_SET = 0
"""param7 of DO_SET_ACTUATOR: the actuator set rqd drives (the Lua script's RQD_SET)."""
N_ACTUATORS = 4


# ---- frames (the conversions are rqd.controllers.frames'; these wrap them for arrays) ---------

def ned_to_enu(v: ArrayLike) -> F64:
    """[north, east, down] -> [east, north, up] (positions or velocities)."""
    a = np.asarray(v, dtype=float)
    return np.array(fr.ned_to_enu((float(a[0]), float(a[1]), float(a[2]))))


def enu_to_ned(v: ArrayLike) -> F64:
    """[east, north, up] -> [north, east, down]."""
    a = np.asarray(v, dtype=float)
    return np.array(fr.enu_to_ned((float(a[0]), float(a[1]), float(a[2]))))


wrap_pi = fr.wrap_pi
yaw_ned_to_enu = fr.yaw_ned_to_enu
yaw_enu_to_ned = fr.yaw_enu_to_ned
euler_frd_ned_to_flu_enu = fr.euler_frd_ned_to_flu_enu


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> F64:
    """Unit quaternion [w, x, y, z] of ZYX Euler angles [rad]."""
    return np.array(fr.quat_from_euler(roll, pitch, yaw))


# ---- telemetry values ------------------------------------------------------------------------

class LandedState(enum.Enum):
    """EXTENDED_SYS_STATE landed state."""

    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


_LANDED = {0: LandedState.UNKNOWN, 1: LandedState.ON_GROUND, 2: LandedState.IN_AIR,
           3: LandedState.TAKING_OFF, 4: LandedState.LANDING}


@dataclass(frozen=True, slots=True)
class Attitude:
    """Body FLU in world ENU."""

    roll: float
    """[rad]"""
    pitch: float
    """[rad]"""
    yaw: float
    """[rad], counter-clockwise from east"""
    quaternion: F64
    """[w, x, y, z]"""


@dataclass(frozen=True, slots=True)
class BodyRates:
    """Angular velocity in body FLU [rad/s]."""

    p: float
    q: float
    r: float


@dataclass(frozen=True, slots=True)
class PositionVelocity:
    """Local position [m] and velocity [m/s], ENU, from the FC's EKF origin."""

    position: F64
    velocity: F64


@dataclass(frozen=True, slots=True)
class Battery:
    """Battery as the FC reports it."""

    voltage: float
    """[V]"""
    current: float
    """[A] (NaN if not measured)"""
    consumed_mah: float
    """[mAh] (NaN if not measured)"""
    remaining: float
    """0..1 (NaN if unknown)"""


@dataclass(frozen=True, slots=True)
class EscTelemetry:
    """ESC_TELEMETRY_1_TO_4. RPM is unsigned: the direction is what was commanded."""

    rpm: tuple[int, int, int, int]
    voltage: tuple[float, float, float, float]
    """[V]"""
    current: tuple[float, float, float, float]
    """[A]"""
    temperature: tuple[int, int, int, int]
    """[degC]"""


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The FC's HEARTBEAT."""

    armed: bool
    custom_mode: int
    mode: str
    """ArduCopter mode name, or ``MODE_<n>`` for numbers pymavlink does not know."""
    system_status: int


@dataclass
class FcTelemetry:
    """Latest telemetry, each value stamped with the driver's clock (None until received)."""

    heartbeat: Measurement[Heartbeat] | None = None
    attitude: Measurement[Attitude] | None = None
    rates: Measurement[BodyRates] | None = None
    position_velocity: Measurement[PositionVelocity] | None = None
    landed: Measurement[LandedState] | None = None
    battery: Measurement[Battery] | None = None
    esc: Measurement[EscTelemetry] | None = None
    actuator_ack: Measurement[int] | None = None
    """MAV_RESULT of the last COMMAND_ACK for DO_SET_ACTUATOR."""
    counts: dict[str, int] = field(default_factory=dict)
    """Messages received per kind since start."""
    texts: list[Measurement[str]] = field(default_factory=list)
    """The FC's latest STATUSTEXTs (at most 20)."""
    params: dict[str, float] = field(default_factory=dict)
    """Parameters read at connect (:data:`PREFLIGHT_PARAMS`), by the name the FC uses."""
    firmware: tuple[int, int, int] | None = None
    """ArduCopter version (major, minor, patch) from AUTOPILOT_VERSION."""


# ---- decoding of mavlink_direct JSON (pure; bad input -> ValueError naming the problem) ------

def _fields(fields_json: str, name: str) -> dict[str, Any]:
    try:
        d = json.loads(fields_json)
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{name}: fields are not JSON ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{name}: fields are not a JSON object")
    return d


def _num(d: dict[str, Any], key: str, name: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{name}.{key}: expected a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{name}.{key}: not finite ({v})")
    return f


def _arr(d: dict[str, Any], key: str, name: str, n: int = 4) -> list[float]:
    v = d.get(key)
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        raise ValueError(f"{name}.{key}: expected {n} numbers, got {v!r}")
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{name}.{key}: not finite ({v!r})")
    return out


def parse_heartbeat(fields_json: str) -> Heartbeat:
    """HEARTBEAT fields (mavlink_direct JSON) -> :class:`Heartbeat`."""
    d = _fields(fields_json, "HEARTBEAT")
    base = int(_num(d, "base_mode", "HEARTBEAT"))
    mode = int(_num(d, "custom_mode", "HEARTBEAT"))
    return Heartbeat(armed=bool(base & MAV_MODE_FLAG_SAFETY_ARMED), custom_mode=mode,
                     mode=COPTER_MODES.get(mode, f"MODE_{mode}"),
                     system_status=int(_num(d, "system_status", "HEARTBEAT")))


def parse_esc(fields_json: str) -> EscTelemetry:
    """ESC_TELEMETRY_1_TO_4 fields -> :class:`EscTelemetry` (cV -> V, cA -> A)."""
    name = "ESC_TELEMETRY_1_TO_4"
    d = _fields(fields_json, name)
    rpm, volt = _arr(d, "rpm", name), _arr(d, "voltage", name)
    cur, temp = _arr(d, "current", name), _arr(d, "temperature", name)
    return EscTelemetry(
        rpm=(int(rpm[0]), int(rpm[1]), int(rpm[2]), int(rpm[3])),
        voltage=(volt[0] / 100, volt[1] / 100, volt[2] / 100, volt[3] / 100),
        current=(cur[0] / 100, cur[1] / 100, cur[2] / 100, cur[3] / 100),
        temperature=(int(temp[0]), int(temp[1]), int(temp[2]), int(temp[3])))


def parse_ack(fields_json: str) -> tuple[int, int]:
    """COMMAND_ACK fields -> (command, MAV_RESULT)."""
    d = _fields(fields_json, "COMMAND_ACK")
    return int(_num(d, "command", "COMMAND_ACK")), int(_num(d, "result", "COMMAND_ACK"))


def command_long_json(cfg: FlightControllerLink, command: int,
                      params: Sequence[float | None]) -> str:
    """COMMAND_LONG fields as mavlink_direct JSON; None (JSON null) is sent as NaN."""
    if len(params) > 7:
        raise ValueError(f"COMMAND_LONG has 7 params, got {len(params)}")
    p = list(params) + [0.0] * (7 - len(params))
    d: dict[str, Any] = {"target_system": cfg.target_system,
                         "target_component": cfg.target_component,
                         "command": int(command), "confirmation": 0}
    for i, v in enumerate(p):
        if v is not None and not math.isfinite(v):
            raise ValueError(f"COMMAND_LONG {command} param{i + 1}: not finite ({v})")
        d[f"param{i + 1}"] = v
    return json.dumps(d)


def actuator_json(cfg: FlightControllerLink, values: Sequence[float]) -> str:
    """MAV_CMD_DO_SET_ACTUATOR for the four rotors: params 1..4 in -1..1, 5..6 NaN."""
    if len(values) != N_ACTUATORS:
        raise ValueError(f"DO_SET_ACTUATOR: need {N_ACTUATORS} values, got {len(values)}")
    for i, v in enumerate(values):
        if not math.isfinite(v) or abs(v) > 1.0:
            raise ValueError(f"DO_SET_ACTUATOR value {i + 1}: {v} outside -1..1")
    return command_long_json(cfg, MAV_CMD_DO_SET_ACTUATOR,
                             [*(float(v) for v in values), None, None, float(ACTUATOR_SET)])


def preflight_problems(params: dict[str, float], firmware: tuple[int, int, int] | None,
                       complete: bool) -> list[str]:
    """What is missing or wrong for rqd, by parameter name (empty: all good).

    ``params`` as read (by the name the firmware uses), ``complete`` once every read was
    answered or given up on.
    """
    out: list[str] = []
    if firmware is None:
        if complete:
            out.append("firmware version unknown (no AUTOPILOT_VERSION)")
    elif firmware[:2] < MIN_FIRMWARE:
        out.append(f"ArduCopter {'.'.join(map(str, firmware))} is older than "
                   f"{'.'.join(map(str, MIN_FIRMWARE))}")
    for names in PREFLIGHT_PARAMS:
        have = [n for n in names if n in params]
        if not have:
            if complete:
                out.append(f"{' / '.join(names)}: no such parameter on the FC")
            continue
        name, v = have[0], params[have[0]]
        if name == "DISARM_DELAY" and v != 0:
            out.append(f"DISARM_DELAY is {v:g}, must be 0 (ArduCopter disarms a vehicle "
                       "rolling on the ground after that many seconds)")
        elif name == "FRAME_CLASS" and v != FRAME_CLASS_6DOF:
            out.append(f"FRAME_CLASS is {v:g}, must be {FRAME_CLASS_6DOF} (6DoF scripting "
                       "with rqd_rotors.lua: zero thrust at 1500 us)")
    return out


def _version(sw: int) -> tuple[int, int, int]:
    """AUTOPILOT_VERSION.flight_sw_version -> (major, minor, patch)."""
    return (sw >> 24) & 0xFF, (sw >> 16) & 0xFF, (sw >> 8) & 0xFF


# ---- errors ----------------------------------------------------------------------------------

class FcCommandError(DriverError):
    """The FC answered a command with a refusal (or MAVSDK refused to send it)."""

    def __init__(self, what: str, result: str) -> None:
        self.what = what
        self.result = result
        super().__init__(f"fc: {what} refused: {result}")


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A GUIDED setpoint in ENU: a position [m] or a velocity [m/s], with a yaw [rad]."""

    kind: str
    """"position" or "velocity"."""
    value: tuple[float, float, float]
    yaw: float


_mavsdk_log = logging.getLogger("rqd.mavsdk")
_routed = False


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines (process-wide) to the ``rqd.mavsdk`` Python logger."""
    global _routed
    if _routed:
        return
    from mavsdk import LogLevel, log_subscribe

    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO,
              LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}

    def forward(level: Any, message: str, file: str | None, line: int) -> bool:
        _mavsdk_log.log(levels.get(level, logging.INFO), "%s (%s:%d)", message, file, line)
        return True

    log_subscribe(forward)
    _routed = True


def _set_if_pending(fut: asyncio.Future[Any], value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


# ---- the driver ------------------------------------------------------------------------------

class FcDriver(Driver):
    """ArduCopter through MAVSDK: telemetry, commands, setpoints, rotor actuators, link state.

    Args:
        cfg: the ``links.fc`` section.
        clock: monotonic clock [s] that stamps every measurement.
        backoff, lockout_after: reconnect policy (drivers/base.py).
    """

    def __init__(self, cfg: FlightControllerLink, clock: Clock, *,
                 backoff: Backoff | None = None, lockout_after: int = 10,
                 signing_key: bytes | None = None) -> None:
        super().__init__("fc", clock, timeout=cfg.timeout, connect_timeout=cfg.connect_timeout,
                         backoff=backoff, lockout_after=lockout_after)
        if cfg.signing is not None and signing_key is None:
            raise DriverError("fc: links.fc.signing is set but no signing key was given (the "
                              "runtime reads links.fc.signing.key_file)")
        self.cfg = cfg
        self._signing_key = signing_key
        self.telemetry = FcTelemetry()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._tx: concurrent.futures.ThreadPoolExecutor | None = None
        self._session = 0
        self._mavsdk: Any = None
        self._built: Any = None
        """A Mavsdk the pool built for this session and no connect has taken yet: one whose
        connect gave up on its deadline is destroyed by the next close, never left to the
        garbage collector (its destructor aborts the process from the wrong thread)."""
        self._build_lock = threading.Lock()
        self._system: Any = None
        self._tel: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._direct: Any = None
        self._mocap: Any = None
        self.vision_sent = 0
        self._vision_busy = 0
        self._vision_dropped = 0
        self._subs: list[tuple[Any, Callable[[Any], None]]] = []  # (handle, unsubscribe)
        self._setpoint: Setpoint | None = None
        self._act_pending: str | None = None
        self._act_busy = False
        self._act_sent_at: float | None = None
        self._act_sent = 0
        self._act_dropped = 0
        self._connected_at = 0.0
        self._hop: SigningHop | None = None
        """MAVLink signing between MAVSDK and the FC (``cfg.signing``), else None."""
        self._setup_task: asyncio.Task[None] | None = None
        self._streams_asked_at: float | None = None
        self._preflight_complete = False
        self.preflight: list[str] = []
        """What the preflight check found missing or wrong (empty: nothing, or not read yet;
        see :attr:`preflight_complete`)."""
        self.stream_requests = 0
        self._origin_sent_for = -1
        self.last_refusal: Measurement[str] | None = None
        """The FC's (or the preflight check's) latest refusal to arm, and when."""
        """Times the driver asked the FC for its streams (connects and re-requests)."""

    # ---- lifecycle ------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the link supervision (returns at once; watch :attr:`state`)."""
        route_mavsdk_logs()
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(4, thread_name_prefix="rqd-fc")
            self._tx = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="rqd-fc-tx")
        self._loop = asyncio.get_running_loop()
        await super().start()

    async def stop(self) -> None:
        """Stop supervision, close MAVSDK and the thread pools."""
        await super().stop()
        for pool in (self._tx, self._pool):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        self._pool = self._tx = None

    async def _run(self, what: str, fn: Callable[..., Any], *args: Any,
                   timeout: float | None = None) -> Any:
        """Run a possibly blocking MAVSDK call in the driver's pool, under a deadline."""
        if self._pool is None or self._loop is None:
            raise DriverError(f"fc: {what}: driver not started")
        fut = self._loop.run_in_executor(self._pool, fn, *args)
        return await deadline(fut, self.cfg.command_timeout if timeout is None else timeout,
                               f"fc: {what}")

    async def _connect(self) -> None:
        from mavsdk import Configuration, Mavsdk
        from mavsdk.exceptions import ConnectionError as MavsdkConnectionError

        self._session += 1
        session = self._session
        loop = asyncio.get_running_loop()
        cfg = self.cfg

        def build() -> Any:
            hop = None
            if cfg.signing is not None:  # MAVSDK cannot sign: it talks raw:// to the hop
                assert self._signing_key is not None
                hop = SigningHop(cfg.url, signing_of(cfg.signing, self._signing_key),
                                 on_problem=lambda text: self._signing_problem(session, text))
                hop.open()
            conf = Configuration.create_manual(cfg.system_id, cfg.component_id, True)
            m = Mavsdk(conf)
            try:
                m.add_any_connection_with_handle("raw://" if hop is not None else cfg.url)
                if hop is not None:
                    hop.attach(m)
            except Exception:
                if hop is not None:
                    hop.close()
                m.destroy()
                raise
            with self._build_lock:
                stale = session != self._session  # its connect was closed meanwhile
                if not stale:
                    self._built, self._hop = m, hop
            if stale:
                if hop is not None:
                    hop.close()
                m.destroy()
                raise DriverError(f"fc: open {cfg.url}: given up while it was being opened")
            return m

        t0 = loop.time()
        try:
            self._mavsdk = await self._run("open " + cfg.url, build, timeout=self.connect_timeout)
            with self._build_lock:
                self._built = None
        except (MavsdkConnectionError, OSError) as e:
            raise DriverError(f"fc: cannot open {cfg.url}: {e}") from None
        # leave a margin inside the base's connect deadline so our own error names the cause
        wait = max(0.05, self.connect_timeout - (loop.time() - t0) - 0.1)
        found: asyncio.Future[Any] = loop.create_future()
        handle = self._mavsdk.first_autopilot_async(
            wait,
            lambda s: loop.call_soon_threadsafe(_set_if_pending, found, s))
        try:
            system = await found
        finally:
            with contextlib.suppress(Exception):
                self._mavsdk.cancel_first_autopilot(handle)
        if system is None:
            why = self._hop.diagnosis() if self._hop is not None else ""
            raise DriverError(f"fc: no autopilot heartbeat on {cfg.url} within {wait:.2f} s"
                              + (f"; {why}" if why else ""))
        sysid = system.get_system_id()
        if sysid != cfg.target_system:
            raise DriverError(f"fc: autopilot has system id {sysid}, config expects "
                              f"{cfg.target_system}")
        self._system = system
        await self._run("plugins", self._make_plugins, session, timeout=self.connect_timeout)
        self._mark_good()  # discovery means a heartbeat just came
        self._connected_at = self.clock()

    def _make_plugins(self, session: int) -> None:
        """Create plugins and subscriptions (runs in the pool)."""
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        s = self._system
        self._tel, self._action = Telemetry(s), Action(s)
        self._offboard, self._direct = Offboard(s), MavlinkDirect(s)
        from mavsdk.plugins.mocap import Mocap
        self._mocap = Mocap(s)
        tel, direct = self._tel, self._direct

        def hand(handler: Callable[[Any], object]) -> Callable[[Any, Any], None]:
            def cb(data: Any, _ud: Any) -> None:
                loop = self._loop
                if loop is None or session != self._session:
                    return
                with contextlib.suppress(RuntimeError):  # loop closed
                    loop.call_soon_threadsafe(self._on_msg, session, handler, data)
            return cb

        subs: list[tuple[Any, Callable[[Any], None]]] = []  # (handle, unsubscribe)
        direct_handlers: tuple[tuple[str, Callable[[Any], object]], ...] = (
            ("HEARTBEAT", self._on_heartbeat), ("ESC_TELEMETRY_1_TO_4", self._on_esc),
            ("COMMAND_ACK", self._on_ack), ("STATUSTEXT", self._on_text),
            ("PARAM_VALUE", self._on_param), ("AUTOPILOT_VERSION", self._on_version))
        for name, handler in direct_handlers:
            h = direct.subscribe_message(name, hand(handler))
            subs.append((h, direct.unsubscribe_message))
        tel_handlers: tuple[tuple[Any, Any, Callable[[Any], object]], ...] = (
                (tel.subscribe_attitude_euler, tel.unsubscribe_attitude_euler,
                 self._on_attitude),
                (tel.subscribe_attitude_angular_velocity_body,
                 tel.unsubscribe_attitude_angular_velocity_body, self._on_rates),
                (tel.subscribe_position_velocity_ned, tel.unsubscribe_position_velocity_ned,
                 self._on_posvel),
                (tel.subscribe_landed_state, tel.unsubscribe_landed_state, self._on_landed),
                (tel.subscribe_battery, tel.unsubscribe_battery, self._on_battery))
        for sub, unsub, th in tel_handlers:
            subs.append((sub(hand(th)), unsub))
        self._subs = subs

    async def _serve(self) -> None:
        period = 1.0 / self.cfg.setpoint_rate
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        hb_limit = max(self.timeout, HEARTBEAT_LOSS)
        while True:
            now = self.clock()
            age = self.health().age
            if age is not None and age > self.timeout:
                raise DriverError(f"fc: nothing from the FC for {age:.2f} s (timeout "
                                  f"{self.timeout:g} s)")
            hb = self.telemetry.heartbeat
            # a heartbeat from before this connection does not count against it: after a
            # reconnect the FC gets HEARTBEAT_LOSS to be heard again, or the link could never
            # come back once it was lost for want of heartbeats
            since = self._connected_at if hb is None else max(hb.stamp, self._connected_at)
            hb_age = now - since
            if hb_age > hb_limit:
                raise DriverError(f"fc: no HEARTBEAT for {hb_age:.2f} s (limit {hb_limit:g} s)")
            if self._streams_due(now):
                self._start_setup()
            if self._setpoint is not None:
                self._push_setpoint(self._setpoint)
            nxt += period
            now = loop.time()
            if nxt < now:
                nxt = now + period
            await asyncio.sleep(min(nxt - now, self.timeout / 4))

    # ---- streams, preflight, EKF origin ------------------------------------------------------
    def _streams_due(self, now: float) -> bool:
        """Ask for the streams: never asked this session, or heartbeats flow while the
        attitude stream does not (an FC that rebooted forgot the intervals)."""
        task = self._setup_task
        if task is not None and not task.done():
            return False
        asked = self._streams_asked_at
        if asked is None:
            return True
        att = self.telemetry.attitude
        hb = self.telemetry.heartbeat
        last = asked if att is None else max(att.stamp, asked)
        hb_fresh = hb is not None and now - hb.stamp < HEARTBEAT_LOSS
        return hb_fresh and now - last > STREAM_GAP

    def _start_setup(self) -> None:
        self._streams_asked_at = self.clock()
        self._setup_task = asyncio.get_running_loop().create_task(
            self._setup(self._session), name="fc-setup")

    async def _setup(self, session: int) -> None:
        """Ask for the streams; once per connection read version and parameters; set the
        EKF origin when the position source is external navigation. Failures are counted
        link errors (the next gap asks again)."""
        try:
            self.stream_requests += 1
            first = not self._preflight_complete
            if first:  # answered while the streams are asked for
                self._request_params()
            for mid, rate in STREAMS.items():
                await self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                        [float(mid), 1e6 / rate], f"stream {mid}")
                self._origin_if_extnav()
            if first:
                await self._read_preflight(session)
            self._origin_if_extnav()
        except (DriverError, ValueError) as e:
            if session == self._session:
                self._count_error(f"setup: {e}")

    def _request_params(self) -> None:
        """PARAM_REQUEST_READ for every preflight parameter not read yet (fire-and-forget)."""
        for group in PREFLIGHT_PARAMS:
            for n in group:
                if n not in self.telemetry.params:
                    self._send_direct("PARAM_REQUEST_READ", json.dumps(
                        {"target_system": self.cfg.target_system,
                         "target_component": self.cfg.target_component,
                         "param_id": n, "param_index": -1}))

    def _origin_if_extnav(self) -> None:
        """SET_GPS_GLOBAL_ORIGIN once this boot's EK3_SRC1_POSXY says external navigation
        (sent again at every stream request: an FC that rebooted has no origin)."""
        if self.telemetry.params.get("EK3_SRC1_POSXY") == EKF_SOURCE_EXTNAV \
                and self._origin_sent_for != self.stream_requests:
            self._origin_sent_for = self.stream_requests
            self._send_direct("SET_GPS_GLOBAL_ORIGIN", self._origin_json())

    async def _read_preflight(self, session: int) -> None:
        tel = self.telemetry
        with contextlib.suppress(DriverError):
            await self.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                    [float(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)],
                                    "request AUTOPILOT_VERSION")
        for _ in range(3):
            self._request_params()
            await asyncio.sleep(0.5)
            if session != self._session:
                return
            if all(any(n in tel.params for n in g) for g in PREFLIGHT_PARAMS) \
                    and tel.firmware is not None:
                break
        self._preflight_complete = True
        self.preflight = preflight_problems(tel.params, tel.firmware, True)

    @property
    def preflight_complete(self) -> bool:
        """The preflight check has run on this connection."""
        return self._preflight_complete

    def _origin_json(self) -> str:
        lat, lon, alt = self.cfg.ekf_origin
        return json.dumps({"target_system": self.cfg.target_system,
                           "latitude": round(lat * 1e7), "longitude": round(lon * 1e7),
                           "altitude": round(alt * 1000), "time_usec": 0})

    def _send_direct(self, name: str, fields_json: str) -> None:
        """Fire-and-forget one message through mavlink_direct (the sending thread)."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        direct, tx = self._direct, self._tx
        if direct is None or tx is None:
            return
        msg = MavlinkMessage(name, self.cfg.system_id, self.cfg.component_id,
                             self.cfg.target_system, self.cfg.target_component, fields_json)
        tx.submit(direct.send_message, msg).add_done_callback(self._tx_done)

    async def _close(self) -> None:
        task, self._setup_task = self._setup_task, None
        if task is not None:
            task.cancel()
        self._streams_asked_at = None
        self._preflight_complete = False
        with self._build_lock:
            self._session += 1  # late callbacks and builds of the old session are ignored
            built, self._built = self._built, None
        m, subs = self._mavsdk or built, self._subs
        self._mavsdk = self._system = self._tel = self._action = None
        self._offboard = self._direct = self._mocap = None
        self._subs = []
        self._act_busy = False
        self._act_pending = None
        hop, self._hop = self._hop, None
        if m is None:
            return

        def teardown() -> None:
            for h, unsub in subs:
                with contextlib.suppress(Exception):
                    unsub(h)
            if hop is not None:
                hop.close()
            m.destroy()

        if self._pool is not None:
            await deadline(asyncio.get_running_loop().run_in_executor(self._pool, teardown),
                            self.connect_timeout, "fc: close")

    # ---- MAVLink signing ---------------------------------------------------------------------
    def _signing_problem(self, session: int, text: str) -> None:
        """The hop's thread: rejected traffic becomes a link error (health.last_error)."""
        loop = self._loop
        if loop is None or session != self._session:
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._count_error, text)

    @property
    def signing_stats(self) -> dict[str, int] | None:
        """MAVLink signing counters of the current connection (None when signing is off)."""
        return None if self._hop is None else self._hop.stats.as_dict()

    # ---- incoming (event-loop thread) -------------------------------------------------------
    def _on_msg(self, session: int, handler: Callable[[Any], object], data: Any) -> None:
        if session != self._session:
            return
        try:
            if handler(data) is not False:
                self._mark_good()
        except (ValueError, TypeError, AttributeError) as e:
            self._count_error(f"bad telemetry: {e}")

    def _count(self, kind: str) -> None:
        self.telemetry.counts[kind] = self.telemetry.counts.get(kind, 0) + 1

    def _from_fc(self, msg: Any) -> bool:
        return bool(msg.system_id == self.cfg.target_system
                    and msg.component_id == self.cfg.target_component)

    def _on_heartbeat(self, msg: Any) -> bool:
        if not self._from_fc(msg):
            return False
        self.telemetry.heartbeat = Measurement(parse_heartbeat(msg.fields_json), self.clock())
        self._count("heartbeat")
        return False  # the link is judged on telemetry (the module docstring)

    def _on_text(self, msg: Any) -> bool:
        if not self._from_fc(msg):
            return False
        text = _fields(msg.fields_json, "STATUSTEXT").get("text")
        if not isinstance(text, str):
            raise ValueError(f"STATUSTEXT.text: expected a string, got {text!r}")
        texts = self.telemetry.texts
        texts.append(Measurement(text.rstrip("\x00"), self.clock()))
        del texts[:-20]
        self._count("text")
        return False

    def _on_param(self, msg: Any) -> bool:
        if not self._from_fc(msg):
            return False
        d = _fields(msg.fields_json, "PARAM_VALUE")
        name = d.get("param_id")
        if not isinstance(name, str):
            raise ValueError(f"PARAM_VALUE.param_id: expected a string, got {name!r}")
        self.telemetry.params[name.rstrip("\x00")] = _num(d, "param_value", "PARAM_VALUE")
        return False

    def _on_version(self, msg: Any) -> bool:
        if not self._from_fc(msg):
            return False
        d = _fields(msg.fields_json, "AUTOPILOT_VERSION")
        self.telemetry.firmware = _version(int(_num(d, "flight_sw_version", "AUTOPILOT_VERSION")))
        return False

    def _on_esc(self, msg: Any) -> bool:
        if not self._from_fc(msg):
            return False
        self.telemetry.esc = Measurement(parse_esc(msg.fields_json), self.clock())
        self._count("esc")
        return True

    def _on_ack(self, msg: Any) -> bool:
        if not self._from_fc(msg) or msg.target_system_id not in (0, self.cfg.system_id):
            return False  # not from the FC, or meant for another of its clients
        command, result = parse_ack(msg.fields_json)
        if command == MAV_CMD_DO_SET_ACTUATOR:
            self.telemetry.actuator_ack = Measurement(result, self.clock())
            self._count("actuator_ack")
        return True

    def _on_attitude(self, msg: Any) -> None:
        r, p, y = euler_frd_ned_to_flu_enu(math.radians(msg.roll_deg),
                                           math.radians(msg.pitch_deg), math.radians(msg.yaw_deg))
        if not all(math.isfinite(x) for x in (r, p, y)):
            raise ValueError(f"ATTITUDE not finite: {msg}")
        self.telemetry.attitude = Measurement(
            Attitude(r, p, y, quaternion_from_euler(r, p, y)), self.clock())
        self._count("attitude")

    def _on_rates(self, msg: Any) -> None:
        rates = (msg.roll_rad_s, -msg.pitch_rad_s, -msg.yaw_rad_s)
        if not all(math.isfinite(x) for x in rates):
            raise ValueError(f"body rates not finite: {rates}")
        self.telemetry.rates = Measurement(BodyRates(*rates), self.clock())
        self._count("rates")

    def _on_posvel(self, msg: Any) -> None:
        pos = ned_to_enu([msg.position.north_m, msg.position.east_m, msg.position.down_m])
        vel = ned_to_enu([msg.velocity.north_m_s, msg.velocity.east_m_s, msg.velocity.down_m_s])
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            # a bad sample is counted and dropped: the last good one ages into pose_stale
            raise ValueError(f"LOCAL_POSITION_NED not finite: {pos.tolist()} {vel.tolist()}")
        self.telemetry.position_velocity = Measurement(PositionVelocity(pos, vel), self.clock())
        self._count("position_velocity")

    def _on_landed(self, msg: Any) -> None:
        self.telemetry.landed = Measurement(_LANDED.get(int(msg), LandedState.UNKNOWN),
                                            self.clock())
        self._count("landed")

    def _on_battery(self, msg: Any) -> None:
        rem = msg.remaining_percent / 100.0 if math.isfinite(msg.remaining_percent) else math.nan
        self.telemetry.battery = Measurement(
            Battery(msg.voltage_v, msg.current_battery_a, msg.capacity_consumed_ah * 1000.0, rem),
            self.clock())
        self._count("battery")

    # ---- convenience readers ----------------------------------------------------------------
    @property
    def armed(self) -> bool | None:
        """Armed according to the last heartbeat (None before the first)."""
        hb = self.telemetry.heartbeat
        return None if hb is None else hb.value.armed

    @property
    def mode(self) -> str | None:
        """ArduCopter mode name according to the last heartbeat."""
        hb = self.telemetry.heartbeat
        return None if hb is None else hb.value.mode

    # ---- commands ---------------------------------------------------------------------------
    def _require(self, what: str) -> None:
        if not self.connected or self._action is None or self._loop is None:
            raise DriverError(f"fc: {what}: link is {self.state.value}, not connected")

    async def _action_call(self, what: str, start: Callable[..., None], *args: Any) -> None:
        """Call an ``*_async`` MAVSDK method; wait for its result under the deadline."""
        from mavsdk.plugins.action import ActionResult
        from mavsdk.plugins.offboard import OffboardResult

        self._require(what)
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        start(*args, lambda result, _ud: loop.call_soon_threadsafe(_set_if_pending, fut, result))
        result = await deadline(fut, self.cfg.command_timeout, f"fc: {what}")
        if result in (ActionResult.SUCCESS, OffboardResult.SUCCESS):
            return
        if result in (ActionResult.TIMEOUT, OffboardResult.TIMEOUT):
            raise DriverTimeout(f"fc: {what} (no COMMAND_ACK from the FC)",
                                self.cfg.command_timeout)
        raise FcCommandError(what, result.name)

    async def arm(self) -> None:
        """Arm from an armable mode; raises at once with the FC's reason if it refuses.

        Refused before asking when the preflight check found a problem. From LAND, BRAKE,
        RTL, AUTO, ... it first switches to GUIDED (STABILIZE without a position). The FC's
        refusal: FcCommandError naming the ack's result and its ``PreArm:`` / ``Arm:`` texts.
        """
        self._require("arm")
        if self.preflight:
            self._refused("preflight: " + "; ".join(self.preflight))
        if self.armed:
            return
        mode = self.mode
        if mode is not None and mode not in ARMABLE_MODES:
            await self.set_mode("GUIDED" if self._has_position() else "STABILIZE")
        since = self.clock()
        result = await self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], "arm")
        if result == MAV_RESULT_ACCEPTED:
            return
        await asyncio.sleep(TEXTS_AFTER_ACK)  # the texts may trail the ack
        why = [t.value for t in self.telemetry.texts
               if t.stamp >= since - TEXTS_AFTER_ACK and t.value.startswith(("PreArm", "Arm"))]
        self._refused(MAV_RESULT_NAMES.get(result, str(result))
                      + (": " + "; ".join(dict.fromkeys(why)) if why else ""))

    def _refused(self, why: str) -> NoReturn:
        self.last_refusal = Measurement(why, self.clock())
        raise FcCommandError("arm", why)

    def _has_position(self) -> bool:
        pv = self.telemetry.position_velocity
        return pv is not None and pv.age(self.clock()) < self.timeout

    async def disarm(self) -> None:
        """Disarm (ArduPilot refuses in flight)."""
        self._require("disarm")
        await self._action_call("disarm", self._action.disarm_async)

    async def takeoff(self, altitude: float) -> None:
        """Take off to ``altitude`` [m] above ground in GUIDED; returns on the ack."""
        if not (math.isfinite(altitude) and 0.1 <= altitude <= 100.0):
            raise ValueError(f"takeoff altitude {altitude} m outside 0.1..100")
        self._require("takeoff")
        await self._action_call("set takeoff altitude", self._action.set_takeoff_altitude_async,
                                float(altitude))
        await self._action_call("takeoff", self._action.takeoff_async)

    async def land(self) -> None:
        """Land here (MAV_CMD_NAV_LAND; ArduCopter switches to LAND)."""
        self._require("land")
        self._setpoint = None
        await self._action_call("land", self._action.land_async)

    async def command_long(self, command: int, params: Sequence[float | None],
                           what: str | None = None) -> int:
        """Send one COMMAND_LONG through mavlink_direct and return the ack's MAV_RESULT.

        MAVSDK resends it until an ack arrives; DriverTimeout if none does.
        """
        from mavsdk.plugins.mavlink_direct import MavlinkDirectResult, MavlinkMessage

        label = what or f"command {command}"
        self._require(label)
        direct = self._direct
        msg = MavlinkMessage("COMMAND_LONG", self.cfg.system_id, self.cfg.component_id,
                             self.cfg.target_system, self.cfg.target_component,
                             command_long_json(self.cfg, command, params))
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        direct.send_command_async(msg, lambda res, ack, _ud: loop.call_soon_threadsafe(
            _set_if_pending, fut, (res, ack)))
        res, ack = await deadline(fut, self.cfg.command_timeout, f"fc: {label}")
        if res == MavlinkDirectResult.TIMEOUT:
            raise DriverTimeout(f"fc: {label} (no COMMAND_ACK from the FC)",
                                self.cfg.command_timeout)
        if res != MavlinkDirectResult.SUCCESS:
            raise FcCommandError(label, MavlinkDirectResult(res).name)
        return parse_ack(ack.fields_json)[1]

    async def set_mode(self, mode: str | int) -> None:
        """Switch ArduCopter mode by name (``"STABILIZE"``, ``"GUIDED"``...) or number."""
        number = mode if isinstance(mode, int) else COPTER_MODE_NUMBERS.get(mode.upper())
        if number is None or number not in COPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {mode!r}; known: "
                             + ", ".join(sorted(COPTER_MODE_NUMBERS)))
        what = f"set mode {COPTER_MODES[number]}"
        result = await self.command_long(
            MAV_CMD_DO_SET_MODE, [float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number)], what)
        if result != MAV_RESULT_ACCEPTED:
            raise FcCommandError(what, MAV_RESULT_NAMES.get(result, str(result)))

    # ---- GUIDED setpoints -------------------------------------------------------------------
    def set_position_target(self, position_enu: ArrayLike, yaw: float) -> None:
        """Hold a position [m, ENU] with yaw [rad, ENU]; streamed until changed or stopped."""
        self._setpoint = self._make_setpoint("position", position_enu, yaw)
        self._push_setpoint(self._setpoint)

    def set_velocity_target(self, velocity_enu: ArrayLike, yaw: float) -> None:
        """Fly a velocity [m/s, ENU] holding yaw [rad, ENU] (ArduCopter stops it after
        GUID_TIMEOUT if the stream stops)."""
        self._setpoint = self._make_setpoint("velocity", velocity_enu, yaw)
        self._push_setpoint(self._setpoint)

    @staticmethod
    def _make_setpoint(kind: str, v: ArrayLike, yaw: float) -> Setpoint:
        a = np.asarray(v, dtype=float).ravel()
        if a.size != 3 or not np.all(np.isfinite(a)) or not math.isfinite(yaw):
            raise ValueError(f"{kind} setpoint must be 3 finite numbers and a finite yaw, "
                             f"got {a.tolist()} / {yaw}")
        return Setpoint(kind, (float(a[0]), float(a[1]), float(a[2])), float(yaw))

    @property
    def setpoint(self) -> Setpoint | None:
        """The setpoint being streamed, if any."""
        return self._setpoint

    def _push_setpoint(self, sp: Setpoint) -> concurrent.futures.Future[Any] | None:
        off, tx = self._offboard, self._tx
        if off is None or tx is None:
            return None
        from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw

        n, e, d = enu_to_ned(sp.value)
        yaw_deg = math.degrees(yaw_enu_to_ned(sp.yaw))
        if sp.kind == "position":
            arg: Any = PositionNedYaw(float(n), float(e), float(d), yaw_deg)
            fn = off.set_position_ned
        else:
            arg = VelocityNedYaw(float(n), float(e), float(d), yaw_deg)
            fn = off.set_velocity_ned
        fut = tx.submit(fn, arg)
        fut.add_done_callback(self._tx_done)
        return fut

    def _tx_done(self, fut: concurrent.futures.Future[Any]) -> None:
        exc = fut.exception() if not fut.cancelled() else None
        loop = self._loop
        if exc is not None and loop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._count_error, f"send failed: {exc}")

    # ---- external navigation ----------------------------------------------------------------
    def send_vision(self, t: float, position_enu: Sequence[float],
                    q_enu_flu: Sequence[float]) -> bool:
        """Forward an external pose (motion capture) to the FC's EKF as
        VISION_POSITION_ESTIMATE: position [m, ENU], attitude quaternion [w, x, y, z] body FLU
        -> world ENU, ``t`` [s] the capture time on this driver's clock. Non-blocking: handed
        to the sending thread, at most VISION_IN_FLIGHT waiting there (more are dropped and
        counted: a stuck link must not queue poses). Returns True when handed over."""
        moc, tx = self._mocap, self._tx
        if moc is None or tx is None:
            return False
        p = [float(c) for c in position_enu]
        q = [float(c) for c in q_enu_flu]
        if len(p) != 3 or len(q) != 4 or not all(math.isfinite(c) for c in p + q):
            raise ValueError(f"vision pose must be 3 + 4 finite numbers, got {p} / {q}")
        if self._vision_busy >= VISION_IN_FLIGHT:
            self._vision_dropped += 1
            return False
        from mavsdk.plugins.mocap import AngleBody, Covariance, PositionBody, VisionPositionEstimate

        n, e, d = fr.enu_to_ned((p[0], p[1], p[2]))
        roll, pitch, yaw = fr.euler_from_quat(fr.quat_enu_flu_to_ned_frd((q[0], q[1], q[2], q[3])))
        est = VisionPositionEstimate(
            time_usec=max(0, int(t * 1e6)), position_body=PositionBody(n, e, d),
            angle_body=AngleBody(roll, pitch, yaw),
            pose_covariance=Covariance([math.nan]), reset_counter=0)
        self._vision_busy += 1
        fut = tx.submit(moc.set_vision_position_estimate, est)
        fut.add_done_callback(self._vision_done)
        return True

    def _vision_done(self, fut: concurrent.futures.Future[Any]) -> None:
        """(the sending thread) Hand the outcome to the loop, which owns the counters."""
        exc = fut.exception() if not fut.cancelled() else None
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._vision_finished, exc)

    def _vision_finished(self, exc: BaseException | None) -> None:
        self._vision_busy = max(0, self._vision_busy - 1)
        if exc is not None:
            self._count_error(f"vision send failed: {exc}")
        else:
            self.vision_sent += 1

    async def start_offboard(self) -> None:
        """Enter GUIDED and follow the setpoint (set one first)."""
        if self._setpoint is None:
            raise DriverError("fc: start offboard: set a position or velocity target first")
        self._require("start offboard")
        pushed = self._push_setpoint(self._setpoint)
        if pushed is not None:  # MAVSDK refuses to start before it holds a setpoint
            await deadline(asyncio.wrap_future(pushed), self.cfg.command_timeout,
                           "fc: first setpoint")
        await self._action_call("start offboard", self._offboard.start_async)

    async def stop_offboard(self) -> None:
        """Stop following setpoints (MAVSDK switches ArduCopter to BRAKE)."""
        self._setpoint = None
        self._require("stop offboard")
        await self._action_call("stop offboard", self._offboard.stop_async)

    # ---- rotor actuators (drivers/rotors.py's sink) -------------------------------------------
    def send_actuators(self, values: Sequence[float]) -> None:
        """Queue DO_SET_ACTUATOR for the four rotors (fire-and-forget, latest wins).

        Raises ValueError for values that are not four finite numbers in -1..1; does nothing
        (counted in :attr:`actuators_dropped`) while the link is down. Call it from the event
        loop's thread (the control loop), like every method of the driver.
        """
        payload = actuator_json(self.cfg, values)
        if self._direct is None or self._tx is None:
            self._act_dropped += 1
            return
        if self._act_busy:
            if self._act_pending is not None:
                self._act_dropped += 1
            self._act_pending = payload
            return
        self._send_actuator_payload(payload)

    def _send_actuator_payload(self, payload: str) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        direct, tx = self._direct, self._tx
        if direct is None or tx is None:
            return
        msg = MavlinkMessage("COMMAND_LONG", self.cfg.system_id, self.cfg.component_id,
                             self.cfg.target_system, self.cfg.target_component, payload)
        self._act_busy = True
        self._act_sent_at = self.clock()
        self._act_sent += 1
        fut = tx.submit(direct.send_message, msg)
        session = self._session

        def done(f: concurrent.futures.Future[Any]) -> None:
            self._tx_done(f)
            loop = self._loop
            if loop is not None:
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._actuator_done, session)

        fut.add_done_callback(done)

    def _actuator_done(self, session: int) -> None:
        if session != self._session:
            return
        self._act_busy = False
        pending, self._act_pending = self._act_pending, None
        if pending is not None:
            self._send_actuator_payload(pending)

    def actuator_ack(self) -> Measurement[int] | None:
        """The last COMMAND_ACK for DO_SET_ACTUATOR (its MAV_RESULT and arrival time)."""
        return self.telemetry.actuator_ack

    def actuator_sent(self) -> float | None:
        """Clock time [s] of the last DO_SET_ACTUATOR handed to MAVSDK."""
        return self._act_sent_at

    @property
    def actuators_sent(self) -> int:
        """DO_SET_ACTUATOR messages handed to MAVSDK since start."""
        return self._act_sent

    @property
    def actuators_dropped(self) -> int:
        """DO_SET_ACTUATOR commands dropped (link down, or superseded while one was sending)."""
        return self._act_dropped

    async def probe_actuators(self) -> int:
        """Ask the rotor script to answer (187 with every rotor NaN = leave alone).

        Returns the MAV_RESULT: 0 means the script is running and accepts rqd's set;
        3 (UNSUPPORTED) usually means no script (ArduPilot's own answer).
        """
        return await self.command_long(
            MAV_CMD_DO_SET_ACTUATOR, [None, None, None, None, None, None, float(ACTUATOR_SET)],
            "probe rotor script")
