"""Hardware links: flight controller (MAVLink), wheel servo (CAN), rotors (through the FC)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from rqd.config.base import Model

_FC_URL = re.compile(r"^(udpin|udpout|tcpin|tcpout)://[^:/]+:\d{1,5}$|^serial://[^:]+(:\d+)?$")


class MavlinkSigning(Model):
    """MAVLink 2 message signing on the FC link (drivers/mavlink_signing.py): rqd signs what it
    sends and drops what the FC sends unsigned or badly signed. The FC must hold the same key
    (ArduPilot: set up once over a trusted link, e.g. MAVProxy's ``signing setup``)."""

    key_file: Path = Field(..., description="Secret file (mode 0600, the service user's): the "
                                            "32-byte key as 64 hex digits, or a passphrase "
                                            "whose SHA-256 is the key")
    link_id: int = Field(0, ge=0, le=255, description="Link id in our signatures (one per "
                                                      "physical link)")


class FlightControllerLink(Model):
    """MAVLink link to the flight controller (MAVSDK URL syntax)."""

    backend: Literal["mavsdk", "fake"] = Field("mavsdk", description="Driver backend name")
    url: str = Field("udpout://127.0.0.1:14555",
                     description="MAVSDK connection URL: udpin://HOST:PORT, udpout://HOST:PORT, "
                                 "tcpout://HOST:PORT or serial:///dev/ttyTHS0:921600")
    system_id: int = Field(245, ge=1, le=255, description="rqd's own MAVLink system id")
    timeout: float = Field(1.5, gt=0, le=60,
                           description="Nothing from the FC (heartbeat or telemetry) this long "
                                       "declares the link lost [s]")
    command_timeout: float = Field(2.5, gt=0, le=30, description="Deadline on a command [s]")
    setpoint_rate: float = Field(20.0, gt=0, le=200, description="Setpoint stream rate [Hz]")
    component_id: int = Field(191, ge=1, le=255,
                              description="rqd's own MAVLink component id (191: onboard computer)")
    target_system: int = Field(1, ge=1, le=255, description="The FC's MAVLink system id")
    target_component: int = Field(1, ge=1, le=255, description="The FC's MAVLink component id")
    connect_timeout: float = Field(5.0, gt=0, le=60,
                                   description="Deadline on opening the link and discovering "
                                               "the FC [s]")
    signing: MavlinkSigning | None = Field(None, description="MAVLink 2 signing (None: off)")
    ekf_origin: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="EKF origin the driver sets (SET_GPS_GLOBAL_ORIGIN) when the FC's position "
                    "source is external navigation (EK3_SRC1_POSXY = 6): latitude [deg], "
                    "longitude [deg], altitude [m above sea level]")

    @field_validator("ekf_origin")
    @classmethod
    def _origin(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        lat, lon, alt = v
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= alt <= 10000):
            raise ValueError(f"ekf_origin: latitude -90..90, longitude -180..180, altitude "
                             f"-1000..10000 m, got {v}")
        return v

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        if not _FC_URL.match(v):
            raise ValueError(
                "expected udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT "
                f"or serial:///dev/DEVICE:BAUD, got {v!r}")
        return v

    @model_validator(mode="after")
    def _signable(self) -> FlightControllerLink:
        if self.signing is not None and self.url.startswith("tcp"):
            raise ValueError("signing: supported on udpin://, udpout:// and serial:// links, "
                             f"not {self.url}")
        return self


class ServoLink(Model):
    """CAN link to the wheel servomotor."""

    protocol: Literal["rmdx", "odrive"] = Field("rmdx", description="Servo CAN protocol")
    interface: Literal["socketcan", "virtual", "socketcand"] = Field(
        "socketcan", description="python-can interface")
    channel: str = Field("can0", min_length=1, description="CAN channel name")
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000, description="CAN bitrate [bit/s]")
    host: str = Field("127.0.0.1", description="socketcand server host (socketcand only)")
    port: int = Field(29536, ge=1, le=65535, description="socketcand server port")
    motor_id: int = Field(1, ge=1, le=32, description="Motor CAN id (RMD-X 1..32, ODrive node)")
    comm_loss_timeout_ms: int = Field(300, ge=0, le=60000,
                                      description="0xB3 comm-loss protection [ms], 0 = off")
    telemetry_rate: float = Field(100.0, gt=0, le=1000, description="Status poll rate [Hz]")
    timeout: float = Field(0.25, gt=0, le=10, description="Silence that declares link lost [s]")
    direction: Literal[1, -1] = Field(1, description="+1 if positive servo speed rolls forward")


class RotorLink(Model):
    """Direct rotor commands through the FC (MAV_CMD_DO_SET_ACTUATOR, 187)."""

    actuator_timeout: float = Field(0.25, gt=0, le=5,
                                    description="Rotors stop this long after the last command [s]")
    rate: float = Field(50.0, gt=0, le=500, description="Command rate [Hz]")
    ack_timeout: float = Field(0.5, gt=0, le=10,
                               description="No accepted COMMAND_ACK for MAV_CMD_DO_SET_ACTUATOR "
                                           "this long while sending: rotor link lost [s]")


class Links(Model):
    """All hardware links."""

    fc: FlightControllerLink = FlightControllerLink()
    servo: ServoLink = ServoLink()
    rotors: RotorLink = RotorLink()
