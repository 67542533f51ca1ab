"""Direct rotor commands: signed thrust [N] -> DShot 3D -> MAV_CMD_DO_SET_ACTUATOR (187) value.

Pure part (no I/O, no clock): :func:`rotor_command` runs the whole chain for four rotors,

    thrust F_i [N] --Eq. 1 inverse (k_f, or k_f_rev when F_i < 0)--> signed speed w_i [rad/s]
      --Eq. 2 inverse--> normal-mode DShot throttle U_i (48..2047, 0 = stop)
      --3D band (vehicle.dshot.forward_band)--> 3D DShot value V_i
      --this module's actuator mapping--> actuator value a_i in -1..1,

and reports, per rotor, whether a limit was hit (never silent) and the thrust the quantised
actuator value really gives.

**The actuator mapping (defined here once).** a = 0 stops the rotor, a > 0 spins it forward
(thrust along body +z), a < 0 reversed; |a| = d / 500 where d = |PWM - 1500| [us] is the offset
of the PWM pulse the flight controller puts on a ``SERVO_BLH_3DMASK`` output. ArduPilot turns
that PWM into DShot 3D (:func:`dshot3d_from_pwm`, its RCOutput rule): 1500 us stop, above 1500
the low band 48..1047, below 1500 the high band 1048..2047, slow to fast away from 1500. Which
side is forward therefore follows the ESC's direction setting, ``vehicle.dshot.forward_band``:
"low" means forward lies above 1500 us, "high" below. The Lua script on the flight controller
(drivers/ardupilot/rqd_rotors.lua, its ``RQD_FWD_BAND`` parameter) and the fake flight
controller implement the inverse with :func:`pwm_from_actuator` then :func:`dshot3d_from_pwm`.
The resolution is that of the PWM: 500 steps per spin direction.

Driver part: :class:`RotorDriver` keeps the latest command and sends it at
``cfg.links.rotors.rate`` through the flight controller driver (fire-and-forget COMMAND_LONG,
see drivers/fc.py), only while the FC is armed; a command older than ``actuator_timeout`` is
not refreshed. Either way the rotors come to zero thrust by the flight controller itself: the
script's override expires after ``RQD_TIMEOUT`` and the output returns to ArduCopter's 6DoF
mixer, whose shut-down and ground-idle output is 1500 us, a 3D DShot stop
(drivers/ardupilot/INSTALL.md). The rotor link's health is the age of the last accepted
COMMAND_ACK for 187 (the script answers every one).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rqd.config.links import RotorLink
from rqd.config.vehicle import DShot, Rotor, Vehicle
from rqd.controllers import dshot as ds
from rqd.controllers import rotor as rm
from rqd.drivers.base import Clock, Health, LinkState, Measurement
from rqd.drivers.pwm import PWM_3D_STOP, PWM_SPAN, dshot3d_from_pwm, dshot_value

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

N_ROTORS = 4
PWM_NEUTRAL = PWM_3D_STOP
"""PWM [us] ArduPilot treats as stop on a 3D output."""
MAV_RESULT_ACCEPTED = 0

log = logging.getLogger("rqd.drivers.rotors")


# ---- the actuator mapping -------------------------------------------------------------------

def _forward_side(cfg: DShot) -> int:
    """+1 if forward spin is above 1500 us (forward band low), -1 if below (band high)."""
    return 1 if cfg.forward_band == "low" else -1


def pwm_from_actuator(cfg: DShot, a: ArrayLike) -> I64:
    """PWM [us] for actuator values a in -1..1 (what the Lua script does); clipped to -1..1.

    PWM = 1500 + s * floor(500 |a| + 0.5), s = +1 when a's direction lies above 1500 us.
    """
    aa = np.clip(np.nan_to_num(np.asarray(a, dtype=float), nan=0.0), -1.0, 1.0)
    d = np.floor(np.abs(aa) * PWM_SPAN + 0.5).astype(np.int64)  # half away from zero, as Lua
    side = _forward_side(cfg) * np.sign(aa).astype(np.int64)
    out: I64 = (PWM_NEUTRAL + side * d).astype(np.int64)
    return out


def actuator_from_dshot3d(cfg: DShot, v: ArrayLike) -> F64:
    """Actuator value in -1..1 whose PWM gives the 3D value nearest to ``v`` (0 stays 0).

    Band positions ArduPilot cannot produce (it has 500 PWM steps for 1000 band steps) go to
    the nearest one it can; the slowest band step maps to the first PWM step off neutral.
    """
    va = np.asarray(v, dtype=np.int64)
    high = va >= ds.BAND_HIGH[0]
    pos = np.where(high, va - ds.BAND_HIGH[0], va - ds.BAND_LOW[0]).astype(float)
    # above 1500 (low band): pos = 2 d (d < 500), pos 999 at d = 500; below: pos = 2 d - 1
    d = np.where(high, np.rint((pos + 1.0) / 2.0), np.rint(pos / 2.0))
    d = np.clip(d, 1, PWM_SPAN)
    pwm_side = np.where(high, -1, 1)
    forward = pwm_side == _forward_side(cfg)
    a = np.where(forward, d, -d) / PWM_SPAN
    return np.where(va >= ds.DSHOT_MIN, a, 0.0)


def dshot3d_from_actuator(cfg: DShot, a: ArrayLike) -> I64:
    """The DShot 3D value the flight controller sends for actuator values ``a``."""
    return dshot3d_from_pwm(pwm_from_actuator(cfg, a))


def speed_from_actuator(vehicle: Vehicle, a: ArrayLike) -> F64:
    """Signed rotor speed [rad/s] the ESC is commanded for actuator values ``a`` (Eq. 2)."""
    return _speed_from_3d(vehicle, dshot3d_from_actuator(vehicle.dshot, a))


def _speed_from_3d(vehicle: Vehicle, v: I64) -> F64:
    u, rev = ds.from_3d(vehicle.dshot, v)
    w = ds.speed_from_dshot(vehicle.dshot, u)
    return np.where(rev, -w, w)


# ---- the whole chain -------------------------------------------------------------------------

@dataclass(frozen=True)
class RotorCommand:
    """Four rotors' command, every stage of the chain, and what had to be limited."""

    thrust_demand: F64
    """Signed thrust asked for [N] (NaN kept as given)."""
    actuator: F64
    """MAV_CMD_DO_SET_ACTUATOR values in -1..1 (the thing sent)."""
    dshot: I64
    """Normal-mode DShot throttle before the 3D band (0 = stop)."""
    dshot3d: I64
    """3D DShot value the ESC receives for :attr:`actuator`."""
    omega: F64
    """Signed speed the ESC is commanded [rad/s] (Eq. 2 of :attr:`dshot3d`)."""
    thrust: F64
    """Thrust that speed gives [N] (Eq. 1): the demand after saturation and quantisation."""
    thrust_saturated: NDArray[np.bool_]
    """Demand outside [-thrust_rev_max, thrust_max] or not finite."""
    speed_saturated: NDArray[np.bool_]
    """Speed outside what DShot reaches (above its top, or below its lowest non-zero step)."""

    @property
    def saturated(self) -> NDArray[np.bool_]:
        """Per rotor: any limit hit."""
        return self.thrust_saturated | self.speed_saturated

    @property
    def any_saturated(self) -> bool:
        """True if any rotor hit a limit."""
        return bool(self.saturated.any())


def rotor_command(vehicle: Vehicle, thrusts: ArrayLike) -> RotorCommand:
    """Run the chain for four signed thrust demands [N] (see the module docstring).

    Raises ValueError if ``thrusts`` does not hold exactly four values; non-finite demands
    stop that rotor and are flagged saturated. Computed per rotor on Python floats
    (:func:`_rotor_chain`, which mirrors the vector functions stage by stage and is tested
    against them): numpy's per-call cost on 4-vectors made the vector chain ~140 us a tick.
    """
    f = np.asarray(thrusts, dtype=float).ravel()
    if f.size != N_ROTORS:
        raise ValueError(f"need {N_ROTORS} thrust demands, got {f.size}")
    k = _chain_constants(vehicle)
    stages = [_rotor_chain(k, x) for x in f.tolist()]
    a, dd, v3, omega, thrust, f_sat, w_sat = zip(*stages, strict=True)
    return RotorCommand(
        thrust_demand=f, actuator=np.array(a), dshot=np.array(dd, dtype=np.int64),
        dshot3d=np.array(v3, dtype=np.int64), omega=np.array(omega), thrust=np.array(thrust),
        thrust_saturated=np.array(f_sat), speed_saturated=np.array(w_sat))


def rotor_command_vector(vehicle: Vehicle, thrusts: ArrayLike) -> RotorCommand:
    """:func:`rotor_command` composed from the vector functions (the reference it must equal)."""
    f = np.asarray(thrusts, dtype=float).ravel()
    if f.size != N_ROTORS:
        raise ValueError(f"need {N_ROTORS} thrust demands, got {f.size}")
    sp = rm.speed_for_thrust(vehicle.rotor, np.where(np.isfinite(f), f, 0.0))
    dd = ds.dshot_from_speed(vehicle.dshot, sp.omega)
    v3 = ds.to_3d(vehicle.dshot, dd.value, sp.omega < 0)
    a = actuator_from_dshot3d(vehicle.dshot, v3)
    v_sent = dshot3d_from_actuator(vehicle.dshot, a)
    omega = _speed_from_3d(vehicle, v_sent)
    return RotorCommand(
        thrust_demand=f, actuator=a, dshot=dd.value, dshot3d=v_sent, omega=omega,
        thrust=rm.thrust(vehicle.rotor, omega),
        thrust_saturated=sp.saturated | ~np.isfinite(f), speed_saturated=dd.saturated)


@dataclass(frozen=True)
class _ChainConstants:
    """Per-vehicle numbers of the chain, taken from the vector functions once."""

    rotor: Rotor
    dshot: DShot
    fwd_side: int  # _forward_side
    fwd_high: bool  # forward band is the high one
    lo_w: float  # speed at DShot 48 [rad/s]
    hi_u: float  # u_peak
    hi_w: float  # speed_max [rad/s]


_CONSTANTS: dict[int, tuple[Vehicle, _ChainConstants]] = {}


def _chain_constants(vehicle: Vehicle) -> _ChainConstants:
    hit = _CONSTANTS.get(id(vehicle))
    if hit is not None and hit[0] is vehicle:
        return hit[1]
    d = vehicle.dshot
    k = _ChainConstants(rotor=vehicle.rotor, dshot=d, fwd_side=_forward_side(d),
                        fwd_high=d.forward_band == "high",
                        lo_w=float(ds.speed_from_dshot(d, ds.DSHOT_MIN)), hi_u=ds.u_peak(d),
                        hi_w=ds.speed_max(d))
    if len(_CONSTANTS) > 16:
        _CONSTANTS.clear()
    _CONSTANTS[id(vehicle)] = (vehicle, k)
    return k


def _rotor_chain(k: _ChainConstants, f: float
                 ) -> tuple[float, int, int, float, float, bool, bool]:
    """One rotor through the chain on floats: (actuator, dshot, dshot3d, omega [rad/s],
    thrust [N], thrust saturated, speed saturated). Each block mirrors the vector function
    named in its comment (np.rint and Python's round both round half to even)."""
    r, d = k.rotor, k.dshot
    finite = math.isfinite(f)
    f0 = f if finite else 0.0
    # rm.speed_for_thrust (clip_thrust: flagged when the clip moved it by > 1e-12)
    fc = min(max(f0, -r.thrust_rev_max), r.thrust_max)
    f_sat = abs(fc - f0) > 1e-12 or not finite
    w_dem = math.sqrt(fc / r.k_f) if fc >= 0 else -math.sqrt(-fc / r.k_f_rev)
    # ds.dshot_from_speed
    w = abs(w_dem)
    wc = min(max(w, k.lo_w), k.hi_w)
    if abs(d.p1) < 1e-15:
        u = (wc - d.p3) / d.p2
    else:
        u = (-d.p2 + math.sqrt(max(d.p2 * d.p2 - 4 * d.p1 * (d.p3 - wc), 0.0))) / (2 * d.p1)
    u = min(max(float(round(u)), ds.DSHOT_MIN), math.floor(k.hi_u))
    w_sat = w > k.hi_w * (1 + 1e-9) or (w > 0 and w < k.lo_w * (1 - 1e-9))
    dd = int(u) if w > 0 else ds.DSHOT_STOP
    # ds.to_3d (reverse when the demanded speed is negative)
    v3 = 0
    if dd >= ds.DSHOT_MIN:
        pos = round((min(dd, ds.DSHOT_MAX) - ds.DSHOT_MIN) * ds.BAND_SPAN
                    / (ds.DSHOT_MAX - ds.DSHOT_MIN))
        use_high = (not k.fwd_high) if w_dem < 0 else k.fwd_high
        v3 = (ds.BAND_HIGH[0] if use_high else ds.BAND_LOW[0]) + pos
    # actuator_from_dshot3d
    a = 0.0
    if v3 >= ds.DSHOT_MIN:
        high = v3 >= ds.BAND_HIGH[0]
        bpos = float(v3 - (ds.BAND_HIGH[0] if high else ds.BAND_LOW[0]))
        steps = min(max(round((bpos + 1.0) / 2.0 if high else bpos / 2.0), 1), PWM_SPAN)
        a = (steps if (-1 if high else 1) == k.fwd_side else -steps) / PWM_SPAN
    # dshot3d_from_actuator = dshot3d_from_pwm(pwm_from_actuator)
    side = k.fwd_side * (1 if a > 0 else -1 if a < 0 else 0)
    pwm = PWM_NEUTRAL + side * math.floor(abs(a) * PWM_SPAN + 0.5)
    v_sent = dshot_value(pwm, reversible=True)
    # _speed_from_3d (ds.from_3d, ds.speed_from_dshot)
    omega = 0.0
    if v_sent >= ds.DSHOT_MIN:
        high = v_sent >= ds.BAND_HIGH[0]
        un = ds.DSHOT_MIN + (v_sent - (ds.BAND_HIGH[0] if high else ds.BAND_LOW[0])) * (
            ds.DSHOT_MAX - ds.DSHOT_MIN) / ds.BAND_SPAN
        ws = max(d.p1 * un * un + d.p2 * un + d.p3, 0.0)
        rev = (not k.fwd_high) if high else k.fwd_high
        omega = -ws if rev else ws
    # rm.thrust
    thrust = r.k_f * omega * omega if omega >= 0 else -r.k_f_rev * omega * omega
    return a, dd, v_sent, omega, thrust, f_sat, w_sat


def stop_command(vehicle: Vehicle) -> RotorCommand:
    """All four rotors stopped."""
    return rotor_command(vehicle, np.zeros(N_ROTORS))


# ---- the driver --------------------------------------------------------------------------

class ActuatorSink(Protocol):
    """What the rotor driver needs of the flight controller driver (drivers/fc.py)."""

    def send_actuators(self, values: Sequence[float]) -> None:
        """Queue MAV_CMD_DO_SET_ACTUATOR with these values (fire-and-forget, latest wins)."""
        ...

    def actuator_ack(self) -> Measurement[int] | None:
        """The last COMMAND_ACK for 187: its MAV_RESULT and when it arrived."""
        ...

    def actuator_sent(self) -> float | None:
        """Clock time [s] of the last 187 handed to MAVSDK, None if none yet."""
        ...

    @property
    def armed(self) -> bool | None:
        """The FC's armed state (None before its first heartbeat)."""
        ...


class RotorDriver:
    """Streams the latest rotor command to the flight controller at ``cfg.rate``.

    :meth:`command` is what the control loop calls (pure computation, no await); the stream
    task only moves the latest actuator values to the flight controller driver.
    """

    def __init__(self, vehicle: Vehicle, cfg: RotorLink, sink: ActuatorSink,
                 clock: Clock) -> None:
        self.vehicle = vehicle
        self.cfg = cfg
        self.sink = sink
        self.clock = clock
        self._latest: Measurement[RotorCommand] | None = None
        self._task: asyncio.Task[None] | None = None
        self._sent = 0
        self._started_at: float | None = None

    def command(self, thrusts: ArrayLike) -> RotorCommand:
        """Compute and keep the command for four thrusts [N]; returns it with its flags."""
        cmd = rotor_command(self.vehicle, thrusts)
        self._latest = Measurement(cmd, self.clock())
        return cmd

    @property
    def latest(self) -> Measurement[RotorCommand] | None:
        """The last command and when it was made."""
        return self._latest

    @property
    def sent(self) -> int:
        """Commands handed to the flight controller driver since start."""
        return self._sent

    def tick(self) -> bool:
        """Send the latest command if it is fresher than actuator_timeout and the FC is
        armed; True if sent. Nothing goes out while disarmed: the FC's mixer holds zero
        thrust then (drivers/ardupilot/INSTALL.md), and no command could change that."""
        m = self._latest
        if m is None or m.age(self.clock()) > self.cfg.actuator_timeout:
            return False
        if self.sink.armed is not True:
            return False
        self.sink.send_actuators([float(x) for x in m.value.actuator])
        self._sent += 1
        return True

    def stop_rotors(self) -> None:
        """Command all rotors to stop now (and keep streaming the stop while armed)."""
        self._latest = Measurement(stop_command(self.vehicle), self.clock())
        if self.sink.armed is True:
            self.sink.send_actuators([0.0] * N_ROTORS)
            self._sent += 1

    async def start(self) -> None:
        """Start the stream task."""
        if self._task is None:
            self._started_at = self.clock()
            self._task = asyncio.get_running_loop().create_task(self._stream(),
                                                                name="rotors-stream")

    async def stop(self) -> None:
        """Send a stop, then end the stream task."""
        with contextlib.suppress(Exception):
            self.stop_rotors()
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def _stream(self) -> None:
        period = 1.0 / self.cfg.rate
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        while True:
            try:
                self.tick()
            except Exception as e:  # the stream must outlive one bad send
                log.warning("rotor command not sent: %s", e)
            nxt += period
            now = loop.time()
            if nxt < now:  # fell behind (host stall): skip, do not burst
                nxt = now + period
            await asyncio.sleep(nxt - now)

    def health(self) -> Health:
        """Rotor link health from the acks of the flight controller's script.

        ``lost`` when commands were sent recently but no accepted ack came within
        ``ack_timeout``; ``degraded`` when the last ack was a refusal; ``connecting`` before
        the first ack; ``ok`` otherwise (also when idle after good acks).
        """
        now = self.clock()
        ack = self.sink.actuator_ack()
        sent = self.sink.actuator_sent()
        age = None if ack is None else ack.age(now)
        refused = ack is not None and ack.value != MAV_RESULT_ACCEPTED
        if ack is None:
            waited = None if sent is None else now - sent
            state = (LinkState.LOST if self._started_at is not None and sent is not None
                     and now - self._started_at > self.cfg.ack_timeout
                     and waited is not None and waited < self.cfg.ack_timeout
                     else LinkState.CONNECTING)
        elif (sent is not None and now - sent < self.cfg.ack_timeout
              and age is not None and age > self.cfg.ack_timeout):
            state = LinkState.LOST
        elif refused:
            state = LinkState.DEGRADED
        else:
            state = LinkState.OK
        return Health(state=state, age=age, errors=0, reconnects=0, consecutive_failures=0,
                      last_error=(f"MAV_CMD_DO_SET_ACTUATOR refused (MAV_RESULT {ack.value})"
                                  if refused and ack is not None else None))
