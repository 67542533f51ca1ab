"""The boundary between the daemon's pure tick and whatever moves data to the vehicle.

:class:`Snapshot` is everything the drivers know at one instant (each value with its stamp,
each link with its health); :class:`Actuation` is everything the tick wants sent. The daemon's
driver-backed IO (``rqd.runtime.daemon``) and the fast simulation's in-process adapters
(``rqd.sim.fast``) both speak these two types, so the tick cannot tell them apart.
Units SI; world ENU, body FLU; wheel speed and torque at the wheel, positive rolling forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from rqd.controllers.estimator import MocapSample
from rqd.core.machine import FlightAction, FlightSetpoint

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
LinkState = Literal["connecting", "ok", "degraded", "lost", "locked_out"]


@dataclass(frozen=True, slots=True)
class LinkHealth:
    """A link as its driver reports it: state and age of the last good message [s]."""

    state: LinkState = "connecting"
    age_s: float = math.inf

    @property
    def ok(self) -> bool:
        """Usable: ok or degraded."""
        return self.state in ("ok", "degraded")


@dataclass(frozen=True, slots=True)
class Stamped:
    """Marker base: ``t`` is when the value was measured, on the daemon's clock [s]."""

    t: float


@dataclass(frozen=True, slots=True)
class PoseSample(Stamped):
    """Position [m], velocity [m/s] (ENU)."""

    position: Vec3
    velocity: Vec3


@dataclass(frozen=True, slots=True)
class AttitudeSample(Stamped):
    """Attitude quaternion [w, x, y, z] (body FLU -> world ENU) and body rates [rad/s]."""

    quaternion: Quat
    rates: Vec3


@dataclass(frozen=True, slots=True)
class WheelSample(Stamped):
    """Wheel spin rate [rad/s] and torque estimate [N m], at the wheel; servo status."""

    omega: float
    torque: float
    temperature: float = math.nan
    """[degC]"""
    errors: int = 0
    """Servo error bits (protocol's own, see the servo driver)."""
    faults: tuple[str, ...] = ()
    """The servo's error bits by name (:func:`rqd.drivers.servo.fault_names`): the motor
    reports a fault and cuts or limits its output."""


@dataclass(frozen=True, slots=True)
class BatterySample(Stamped):
    """Pack voltage [V], current [A], charge drawn [mAh], remaining [0..1 or NaN]."""

    voltage: float
    current: float = math.nan
    consumed_mah: float = math.nan
    remaining: float = math.nan


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What the drivers know at ``t`` [s]."""

    t: float
    fc: LinkHealth = LinkHealth()
    servo: LinkHealth = LinkHealth()
    rotors: LinkHealth = LinkHealth()
    armed: bool = False
    fc_mode: str = ""
    fc_preflight: tuple[str, ...] = ()
    """What the FC driver's preflight check found missing or wrong, by parameter name."""
    fc_refusal: str = ""
    """The FC's reason for its latest refusal to arm (ack result and PreArm texts)."""
    fc_refused_at: float = -math.inf
    """When that refusal came [s]."""
    landed: str = "unknown"
    """EXTENDED_SYS_STATE: unknown, on_ground, in_air, taking_off, landing."""
    pose: PoseSample | None = None
    attitude: AttitudeSample | None = None
    wheel: WheelSample | None = None
    battery: BatterySample | None = None
    esc_rpm: tuple[int, int, int, int] | None = None
    collision: bool = False


WheelMode = Literal["off", "hold", "torque"]


@dataclass(frozen=True, slots=True)
class Actuation:
    """What to send this tick.

    wheel: ``off`` (motor output off), ``hold`` (speed 0, braking), ``torque`` (wheel torque
    [N m]). rotors: four signed thrusts [N] as direct actuator commands, or None when rqd does
    not command the rotors (flying: the flight controller's own mixer does). flight_actions
    are one-shot; setpoint is the standing GUIDED setpoint (None: none).
    """

    wheel: WheelMode = "off"
    wheel_torque: float = 0.0
    rotors: tuple[float, float, float, float] | None = None
    flight_actions: tuple[FlightAction, ...] = ()
    setpoint: FlightSetpoint | None = None
    disarm: str | None = None
    saturated: tuple[str, ...] = field(default_factory=tuple)


class VehicleIO(Protocol):
    """The vehicle as the shell's step sees it, whatever moves the data: the real drivers
    (:class:`rqd.runtime.hardware.DriverIO`), the in-process adapters of virtual-time runs
    (:class:`rqd.sim.inproc.InProcessIO`) or a test's stand-in. Every method is quick and
    never blocks: the drivers' transports run elsewhere and only hand data over."""

    def ready(self) -> bool:
        """The links are up (what READY=1 waits for)."""
        ...

    def snapshot(self, now: float) -> Snapshot:
        """What the drivers know at ``now`` [s]."""
        ...

    def apply(self, act: Actuation, heading: float, now: float) -> None:
        """Send one tick's actuation; ``heading`` [rad, ENU] for flight setpoints."""
        ...

    def external_pose(self, sample: MocapSample, now: float) -> None:
        """Forward a validated motion-capture pose to the flight controller's EKF."""
        ...

    def take_errors(self) -> list[str]:
        """Driver errors since the last call (become events)."""
        ...


class Incoming(Protocol):
    """One request from a command source (the Zenoh API, a scenario's script, a test),
    waiting for the core's answer: a verb, its arguments (a JSON object), and where the
    reply goes (called once)."""

    @property
    def verb(self) -> str: ...

    @property
    def payload(self) -> Any: ...

    def reply(self, body: dict[str, Any]) -> None: ...
