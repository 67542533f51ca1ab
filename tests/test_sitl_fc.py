"""The flight-controller side of rqd against ArduCopter 4.7 SITL (its own ``--model quad``).

The rotor path (rqd_rotors.lua on the 6DoF scripting frame): disarmed and at idle the motor
outputs sit at 1500 us (zero thrust; stop on 3D DShot), a DO_SET_ACTUATOR moves them, and when
commands stop the outputs return to 1500 by the firmware's own override timeout. rqd.parm:
every name exists in the firmware and every value takes. Skipped without RQD_SITL.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from support.sitl_fc import PARM, ROOT, Sitl, run_sitl

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.realtime]

HARDWARE_ONLY = {"SERVO_BLH_3DMASK", "SERVO_BLH_AUTO"}
"""rqd.parm names SITL lacks: it has no BLHeli / DShot outputs (../shared/sitl/README.md)."""
FAKE_ONLY = {"SERVO_BLH_3DMASK", "SERVO_BLH_POLES"}
"""Fake FC parameters SITL lacks only because it has no BLHeli / DShot outputs."""
STOP_PWM = 1500
SERVO_OUTPUT_RAW = 36


class Link:
    """pymavlink to SITL as rqd's system id (245, its MAV_GCS_SYSID in rqd.parm)."""

    def __init__(self, sitl: Sitl) -> None:
        self.m: Any = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sitl.port}",
                                                 source_system=245, source_component=191)
        if self.m.wait_heartbeat(timeout=20) is None:
            raise AssertionError("no heartbeat from SITL: " + sitl.log())
        self.texts: list[str] = []

    def command(self, cmd: int, *p: float) -> None:
        q = [*p, *([0.0] * (7 - len(p)))]
        self.m.mav.command_long_send(1, 1, cmd, 0, *q)

    def pump(self, seconds: float, on: Callable[[Any], None] | None = None) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if on is not None:
                on(msg)

    def wait(self, what: str, pred: Callable[[Any], bool], timeout: float) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if pred(msg):
                return msg
        raise AssertionError(f"{what}: not within {timeout} s; texts {self.texts[-12:]}")

    def close(self) -> None:
        self.m.close()


@pytest.fixture
def sitl(tmp_path: Path) -> Iterator[Sitl]:
    with run_sitl(tmp_path) as s:
        yield s


def _outputs(msg: Any) -> tuple[int, int, int, int]:
    return (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)


def test_rotor_outputs_stop_disarmed_armed_idle_and_after_commands_stop(sitl: Sitl) -> None:
    link = Link(sitl)
    try:
        link.command(511, SERVO_OUTPUT_RAW, 50_000)  # MAV_CMD_SET_MESSAGE_INTERVAL 20 Hz
        seen: list[tuple[int, int, int, int]] = []
        link.pump(3.0, lambda m: seen.append(_outputs(m))
                  if m.get_type() == "SERVO_OUTPUT_RAW" else None)
        # no pulse at all until the script has set its motors up (a loaded host starts it
        # late), then zero thrust: never anything else
        assert seen and set(seen) <= {(0,) * 4, (STOP_PWM,) * 4}, (seen[:5], link.texts)
        if (STOP_PWM,) * 4 not in seen:
            link.pump(5.0, lambda m: seen.append(_outputs(m))
                      if m.get_type() == "SERVO_OUTPUT_RAW" else None)
        assert set(seen) <= {(0,) * 4, (STOP_PWM,) * 4} and (STOP_PWM,) * 4 in seen, \
            (seen[-5:], link.texts)
        # a non-zero command while disarmed is refused by the script, nothing moves
        link.command(187, 0.3, 0.3, 0.3, 0.3, math.nan, math.nan, 0)
        ack = link.wait("ack of 187 disarmed", lambda m: m.get_type() == "COMMAND_ACK"
                        and m.command == 187, 10.0)
        assert ack.result == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        # arm (pre-arm checks pass after ~20 s of simulated time)
        deadline = time.monotonic() + 40.0
        while True:
            link.command(400, 1)
            ack = link.wait("arm ack", lambda m: m.get_type() == "COMMAND_ACK"
                            and m.command == 400, 5.0)
            if ack.result == 0:
                break
            assert time.monotonic() < deadline, f"never armed: {link.texts[-10:]}"
            link.pump(1.0)
        armed: list[tuple[int, int, int, int]] = []
        link.pump(1.0, lambda m: armed.append(_outputs(m))
                  if m.get_type() == "SERVO_OUTPUT_RAW" else None)
        assert armed and set(armed) == {(STOP_PWM,) * 4}, armed[:5]  # idle = zero thrust
        # commands move the outputs (forward above 1500 with RQD_FWD_BAND 0) ...
        moved: list[tuple[int, int, int, int]] = []
        for _ in range(20):
            link.command(187, 0.2, 0.2, 0.2, 0.2, math.nan, math.nan, 0)
            link.pump(0.05, lambda m: moved.append(_outputs(m))
                      if m.get_type() == "SERVO_OUTPUT_RAW" else None)
        assert (1600,) * 4 in moved, moved[-5:]
        # ... and return to zero thrust by themselves once commands stop (RQD_TIMEOUT 250 ms)
        after: list[tuple[int, int, int, int]] = []
        link.pump(2.0, lambda m: after.append(_outputs(m))
                  if m.get_type() == "SERVO_OUTPUT_RAW" else None)
        assert after[-10:] == [(STOP_PWM,) * 4] * 10, after[-10:]
        assert not any("rqd_rotors off" in t or "Lua:" in t for t in link.texts), link.texts
    finally:
        link.close()


def test_no_script_no_outputs_and_no_arming(tmp_path: Path) -> None:
    """Without the script the 6DoF frame has no motors: no output pulses, arming refused."""
    with run_sitl(tmp_path, with_script=False) as s:
        link = Link(s)
        try:
            link.command(511, SERVO_OUTPUT_RAW, 100_000)
            seen: list[tuple[int, int, int, int]] = []
            link.pump(3.0, lambda m: seen.append(_outputs(m))
                      if m.get_type() == "SERVO_OUTPUT_RAW" else None)
            assert seen and set(seen) == {(0, 0, 0, 0)}, seen[:5]
            link.wait("pre-arm refusal", lambda m: m.get_type() == "STATUSTEXT"
                      and "Check frame class" in m.text, 40.0)
        finally:
            link.close()


def test_script_without_mavlink_modules_still_sets_up_the_frame(tmp_path: Path) -> None:
    """The MAVLink Lua modules missing: the motors are set up all the same (zero thrust at
    1500 us), only rqd's per-rotor commands are off, and the FC says so."""
    with run_sitl(tmp_path, with_modules=False) as s:
        link = Link(s)
        try:
            link.command(511, SERVO_OUTPUT_RAW, 100_000)
            link.wait("the warning", lambda m: m.get_type() == "STATUSTEXT"
                      and "no MAVLink modules" in m.text, 30.0)
            seen: list[tuple[int, int, int, int]] = []
            link.pump(1.0, lambda m: seen.append(_outputs(m))
                      if m.get_type() == "SERVO_OUTPUT_RAW" else None)
            assert seen and set(seen) == {(STOP_PWM,) * 4}, seen[:5]
        finally:
            link.close()


def _parm() -> dict[str, float]:
    out: dict[str, float] = {}
    for line in PARM.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, value = line.split()[:2]
            out[name] = float(value)
    return out


def test_rqd_parm_names_exist_and_values_take(sitl: Sitl) -> None:
    link = Link(sitl)
    try:
        want = {k: v for k, v in _parm().items() if k not in HARDWARE_ONLY}
        got: dict[str, float] = {}
        for _ in range(3):
            for name in want.keys() - got.keys():
                link.m.mav.param_request_read_send(1, 1, name.encode(), -1)

            def keep(m: Any) -> None:
                if m.get_type() == "PARAM_VALUE":
                    got[m.param_id] = float(m.param_value)

            link.pump(2.0, keep)
            if want.keys() <= got.keys():
                break
        missing = sorted(want.keys() - got.keys())
        assert not missing, f"not parameters of this firmware: {missing}"
        wrong = {k: (v, got[k]) for k, v in want.items() if not math.isclose(got[k], v)}
        assert not wrong, f"values that did not take (wanted, got): {wrong}"
        # the old (4.5) names are gone in 4.7
        link.m.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        old: list[str] = []
        link.pump(1.5, lambda m: old.append(m.param_id) if m.get_type() == "PARAM_VALUE"
                  else None)
        assert "SYSID_MYGCS" not in old
    finally:
        link.close()


# ---- rqd's FC driver against the firmware ----------------------------------------------------

def _driver_cfg(port: int) -> Any:
    from rqd.config import load_config

    cfg = load_config(ROOT / "configs" / "sim.toml").links.fc
    return cfg.model_copy(update={"url": f"tcpout://127.0.0.1:{port}", "connect_timeout": 10.0})


async def _until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    import asyncio

    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.05)


async def test_driver_gets_telemetry_preflight_and_the_fcs_reasons(sitl: Sitl) -> None:
    """FcDriver on 4.7 SITL: it asks for its streams (nothing comes unasked) and gets them,
    reads version and parameters (rqd.parm's pass), an early arm is refused at once with the
    FC's PreArm reason, and from LAND (not armable) it switches mode and arms."""
    import asyncio

    from rqd.drivers.base import LinkState
    from rqd.drivers.fc import FcCommandError, FcDriver

    d = FcDriver(_driver_cfg(sitl.port), time.monotonic)
    await d.start()
    try:
        await d.wait_state(LinkState.OK, timeout=20.0)
        tel = d.telemetry
        await _until(lambda: tel.attitude is not None and tel.battery is not None
                     and tel.landed is not None, 10.0, "the asked streams")
        await _until(lambda: d.preflight_complete, 10.0, "the preflight check")
        assert d.preflight == [], d.preflight
        assert tel.firmware is not None and tel.firmware[:2] == (4, 7)
        assert tel.params["MAV_GCS_SYSID"] == 245 and tel.params["DISARM_DELAY"] == 0
        # arming before the EKF and pre-arm checks are ready: the FC's reason, not a timeout
        t0 = time.monotonic()
        refusals: list[str] = []
        armed = False
        while time.monotonic() - t0 < 60.0:
            t1 = time.monotonic()
            try:
                await d.arm()
                armed = True
                break
            except FcCommandError as e:
                assert time.monotonic() - t1 < 3.0, "a refusal must not wait for a timeout"
                refusals.append(e.result)
                await asyncio.sleep(2.0)
        assert armed, refusals[-3:]
        if refusals:  # e.g. "MAV_RESULT_FAILED: Arm: Accels inconsistent; Arm: EKF attitude
            # is bad" (on an arm command ArduCopter prefixes its checks with "Arm:")
            assert all("MAV_RESULT_FAILED: Arm: " in r for r in refusals), refusals
        await _until(lambda: d.armed is True, 5.0, "armed in the heartbeat")
        await d.disarm()
        await _until(lambda: d.armed is False, 5.0, "disarmed")
        # LAND is not armable: the FC says so, the driver switches to GUIDED and arms
        await d.set_mode("LAND")
        await _until(lambda: d.mode == "LAND", 5.0, "LAND")
        result = await d.command_long(400, [1.0], "raw arm")
        assert result != 0
        await asyncio.sleep(0.5)
        assert any("LAND mode not armable" in t.value for t in tel.texts), \
            [t.value for t in tel.texts]
        await d.arm()
        await _until(lambda: d.armed is True, 5.0, "armed after the mode change")
        assert d.mode in ("GUIDED", "STABILIZE")
        await d.disarm()
    finally:
        await d.stop()


async def test_preflight_names_a_wrong_parameter(tmp_path: Path) -> None:
    """DISARM_DELAY left at ArduCopter's 10 s: the preflight check names it, arming is
    refused with it before the FC is even asked."""
    from rqd.drivers.base import LinkState
    from rqd.drivers.fc import FcCommandError, FcDriver

    with run_sitl(tmp_path, extra_defaults="DISARM_DELAY 10\n") as s:
        d = FcDriver(_driver_cfg(s.port), time.monotonic)
        await d.start()
        try:
            await d.wait_state(LinkState.OK, timeout=20.0)
            await _until(lambda: d.preflight_complete, 15.0, "the preflight check")
            assert [p.split(" ")[0] for p in d.preflight] == ["DISARM_DELAY"], d.preflight
            with pytest.raises(FcCommandError, match="preflight: DISARM_DELAY is 10"):
                await d.arm()
        finally:
            await d.stop()


def test_every_fake_fc_parameter_exists_in_the_firmware(sitl: Sitl) -> None:
    """The fake FC carries no parameter ArduCopter 4.7 lacks (names as the firmware's)."""
    from rqd.drivers.fake.fc import PARAMS

    link = Link(sitl)
    try:
        got: set[str] = set()

        def keep(m: Any) -> None:
            if m.get_type() == "PARAM_VALUE":
                got.add(m.param_id)

        for _ in range(4):  # ten at a time: the firmware's queue of requests is short
            todo = sorted(PARAMS.keys() - got)
            for k in range(0, len(todo), 10):
                for name in todo[k:k + 10]:
                    link.m.mav.param_request_read_send(1, 1, name.encode(), -1)
                link.pump(0.7, keep)
            if PARAMS.keys() <= got:
                break
        missing = sorted(PARAMS.keys() - got - FAKE_ONLY)
        assert not missing, f"the fake FC has parameters ArduCopter 4.7 lacks: {missing}"
    finally:
        link.close()
