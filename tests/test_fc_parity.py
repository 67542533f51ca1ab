"""Parity: the same MAVLink exchanges against the fake FC and against ArduCopter 4.7 SITL.

Each exchange returns its answers as a dict; :data:`EXPECTED` holds the firmware's (measured
with ``../shared/sitl``). The fake side runs everywhere (virtual time, in process), so CI without
SITL still catches a fake that is kinder than the firmware; the SITL side (marker ``sitl``)
checks that :data:`EXPECTED` is still what the firmware answers.

Exchanges: what streams unasked and when asked; arming refused in LAND with its text, and
accepted after a mode change; take-off, a resent take-off once in the air, the mode after
``land``; what a motor output does when a DO_SET_ACTUATOR override ends.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav
from support.fault_harness import without_extnav
from support.sitl_fc import Sitl, run_sitl

from rqd.config import Config, load_config
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.fc_link import FastRunner, InProcessLink
from rqd.drivers.fake.plant import Plant

ROOT = Path(__file__).resolve().parent.parent
TELEMETRY = ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "BATTERY_STATUS",
             "EXTENDED_SYS_STATE", "ESC_TELEMETRY_1_TO_4")
FAILED = mav.MAV_RESULT_FAILED
LAND, GUIDED = 9, 4

EXPECTED: dict[str, dict[str, Any]] = {
    "streams": {"unasked": [], "asked_attitude": True},
    "arming": {"land_mode": 0, "arm_in_land": FAILED, "text": "Arm: LAND mode not armable",
               "arm_in_guided": 0},
    "takeoff": {"takeoff": 0, "resent_in_air": FAILED, "mode_after_land": LAND,
                "disarmed_after_land": True},
    "override": {"during": (1600,) * 4, "after": (1500,) * 4},
}


class Port(Protocol):
    """One side of the exchange: send a message, let ``seconds`` of FC time pass."""

    def send(self, msg: Any) -> None: ...

    def run(self, seconds: float) -> list[Any]: ...


class FakePort:
    """The fake FC on the plant, in process, in virtual time."""

    def __init__(self, cfg: Config) -> None:
        self.plant = Plant(cfg.vehicle)
        self.fc = FakeFC(cfg, self.plant, now=self.plant.t)
        self.link = InProcessLink(self.fc, sysid=245, compid=191)
        self.runner = FastRunner(self.plant, self.fc, [self.link])

    def send(self, msg: Any) -> None:
        self.link.send_to_fc(msg, self.plant.t)

    def run(self, seconds: float) -> list[Any]:
        self.runner.run_for(seconds)
        return self.link.receive()


class SitlPort:
    """SITL over TCP; ``seconds`` of FC time are seconds / speedup of wall time."""

    def __init__(self, sitl: Sitl, speedup: float) -> None:
        self.m: Any = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sitl.port}",
                                                 source_system=245, source_component=191)
        assert self.m.wait_heartbeat(timeout=20) is not None, sitl.log()
        self.speedup = speedup

    def send(self, msg: Any) -> None:
        self.m.mav.send(msg)

    def run(self, seconds: float) -> list[Any]:
        out = []
        end = time.monotonic() + seconds / self.speedup
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            if msg is not None and msg.get_srcSystem() == 1:
                out.append(msg)
        return out


# ---- the exchanges -----------------------------------------------------------------------

def _command(port: Port, cmd: int, *p: float, wait: float = 1.0) -> tuple[int | None, list[Any]]:
    port.send(mav.MAVLink_command_long_message(1, 1, cmd, 0, *[*p, *([0.0] * (7 - len(p)))]))
    got = port.run(wait)
    acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == cmd]
    return (int(acks[0].result) if acks else None), got


def _texts(msgs: list[Any]) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def _ready(port: Port, limit: float = 120.0) -> None:
    """Wait until the FC takes GUIDED (the EKF has a position: about 38 s after a cold
    start of SITL) and arms in it (the pre-arm checks pass), then disarm."""
    t = 0.0
    while t < limit:
        mode, _ = _command(port, mav.MAV_CMD_DO_SET_MODE, 1, GUIDED)
        result = None
        if mode == 0:
            result, _ = _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result == 0:
            _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            return
        port.run(2.0)
        t += 4.0
    raise AssertionError(f"never armable in GUIDED within {limit} s")


def streams(port: Port) -> dict[str, Any]:
    unasked = sorted({m.get_type() for m in port.run(4.0)} & set(TELEMETRY))
    _command(port, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 100_000)
    n = sum(m.get_type() == "ATTITUDE" for m in port.run(3.0))
    return {"unasked": unasked, "asked_attitude": n >= 20}


def arming(port: Port) -> dict[str, Any]:
    _ready(port)
    land_mode, _ = _command(port, mav.MAV_CMD_DO_SET_MODE, 1, LAND)
    arm, got = _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    texts = [t for t in _texts(got) if "not armable" in t]
    _command(port, mav.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    arm_guided, _ = _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    return {"land_mode": land_mode, "arm_in_land": arm, "text": texts[0] if texts else None,
            "arm_in_guided": arm_guided}


def takeoff(port: Port) -> dict[str, Any]:
    _ready(port)
    _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    first, _ = _command(port, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0)
    port.run(5.0)
    resent, _ = _command(port, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0)
    _command(port, mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, 0, 0, 0)
    hb = None
    for _ in range(30):
        beats = [m for m in port.run(1.0) if m.get_type() == "HEARTBEAT"]
        if beats:
            hb = beats[-1]
            if not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                break
    assert hb is not None
    return {"takeoff": first, "resent_in_air": resent, "mode_after_land": int(hb.custom_mode),
            "disarmed_after_land": not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED}


def override(port: Port) -> dict[str, Any]:
    _ready(port)
    _command(port, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 50_000)
    _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    during: list[tuple[int, ...]] = []
    for _ in range(20):
        port.send(mav.MAVLink_command_long_message(1, 1, 187, 0, 0.2, 0.2, 0.2, 0.2, math.nan,
                                                   math.nan, 0))
        during += [(m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw)
                   for m in port.run(0.05) if m.get_type() == "SERVO_OUTPUT_RAW"]
    after = [(m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw)
             for m in port.run(2.0) if m.get_type() == "SERVO_OUTPUT_RAW"]
    _command(port, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    return {"during": max(during) if during else None, "after": after[-1] if after else None}


EXCHANGES = {"streams": streams, "arming": arming, "takeoff": takeoff, "override": override}


# ---- the fake side (always) --------------------------------------------------------------

def fake_config() -> Config:
    """The sim config with the FC's position from the plant (SITL has GPS)."""
    return without_extnav(load_config(ROOT / "configs" / "sim.toml"))


@pytest.mark.parametrize("name", list(EXCHANGES))
def test_fake_answers_as_the_firmware(name: str) -> None:
    assert EXCHANGES[name](FakePort(fake_config())) == EXPECTED[name]


# ---- the SITL side (marker sitl) ----------------------------------------------------------

SPEEDUP = 4.0


@pytest.fixture
def sitl_6dof(tmp_path: Path) -> Iterator[SitlPort]:
    """SITL with rqd.parm and the rotor script (the vehicle's setup)."""
    with run_sitl(tmp_path, speedup=SPEEDUP) as s:
        port = SitlPort(s, SPEEDUP)
        yield port
        port.m.close()


@pytest.fixture
def sitl_quad(tmp_path: Path) -> Iterator[SitlPort]:
    """SITL flying its own quad (FRAME_CLASS 1, no script): for the exchanges in the air."""
    with run_sitl(tmp_path, speedup=SPEEDUP, extra_defaults="FRAME_CLASS 1\n",
                  with_script=False) as s:
        port = SitlPort(s, SPEEDUP)
        yield port
        port.m.close()


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.parametrize("name", ["streams", "arming", "override"])
def test_firmware_answers_as_expected(name: str, sitl_6dof: SitlPort) -> None:
    assert EXCHANGES[name](sitl_6dof) == EXPECTED[name]


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.realtime
def test_firmware_takeoff_resend_and_mode_after_land(sitl_quad: SitlPort) -> None:
    assert takeoff(sitl_quad) == EXPECTED["takeoff"]
