"""The fake flight controller: MAVSDK over UDP, pymavlink Stabilize, direct rotor control,
failsafes, parameters, frames and bad bytes. Fast cases run in-process in virtual time."""

from __future__ import annotations

import asyncio
import functools
import math
import os
import socket
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav
from support.fakeplant_stub import make_plant

from rqd.config import Config, load_config, parse_config
from rqd.controllers.dshot import speed_from_dshot
from rqd.controllers.frames import (
    enu_to_ned,
    euler_from_quat,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    qconj,
    qmul,
    quat_enu_flu_to_ned_frd,
    quat_from_euler,
)
from rqd.controllers.mixer import mix, unmix
from rqd.drivers.fake.fc import (
    PARAMS,
    ROTORS,
    STREAMS,
    UNASKED,
    FakeFC,
    Landed,
    Mode,
    _thrust_heading_error,
    vehicle_parm,
)
from rqd.drivers.fake.fc_link import (
    Codec,
    FastRunner,
    Faults,
    FcPtyServer,
    FcUdpServer,
    InProcessLink,
    RealTimeRunner,
    build_fc,
)

NAN = float("nan")


def config(**fc_params: float) -> Config:
    d = load_config("configs/sim.toml").model_dump(mode="json")
    d["fakes"]["fc_params"] = fc_params
    return parse_config(d)


class Rig:
    """Plant stub + fake FC + in-process link, stepped in virtual time."""

    def __init__(self, cfg: Config | None = None, sysid: int = 245,
                 faults: Faults | None = None) -> None:
        self.cfg = cfg or config()
        self.plant = make_plant(self.cfg)
        self.fc = FakeFC(self.cfg, self.plant)
        self.link = InProcessLink(self.fc, sysid=sysid, compid=190, faults=faults)
        self.auto_heartbeat = False
        self._next_hb = 0.0
        self.run = FastRunner(self.plant, self.fc, [self.link], extra_ticks=[self._hb])
        self.seen: list[Any] = []
        self.ask_streams()

    def ask_streams(self) -> None:
        """What rqd's FC driver asks for (ArduCopter 4.7 and this fake stream nothing else)."""
        for mid, interval in STREAMS.items():
            if interval is not None and mid not in UNASKED:
                self.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), interval * 1e6)
        self.seen.clear()

    def _hb(self, now: float) -> None:
        if self.auto_heartbeat and now >= self._next_hb:
            self._next_hb = now + 0.5
            self.heartbeat()

    def send(self, msg: Any) -> None:
        self.link.send_to_fc(msg, self.plant.t)

    def take(self, kind: str | None = None) -> list[Any]:
        self.seen += self.link.receive()
        if kind is None:
            return self.seen
        return [m for m in self.seen if m.get_type() == kind]

    def cmd(self, c: int, *p: float) -> int | None:
        ps = [*p, *([0.0] * (7 - len(p)))]
        n0 = len(self.take())
        self.send(mav.MAVLink_command_long_message(1, 1, c, 0, *ps))
        acks = [m for m in self.take()[n0:] if m.get_type() == "COMMAND_ACK"]
        return int(acks[-1].result) if acks else None

    def heartbeat(self) -> None:
        self.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))

    def alt(self) -> float:
        return float(self.plant.position()[2] - self.fc.origin_enu[2])

    def takeoff(self, alt: float = 1.0) -> None:
        assert self.cmd(400, 1) == 0
        assert self.cmd(176, 1, 4) == 0
        assert self.cmd(22, 0, 0, 0, 0, 0, 0, alt) == 0
        self.run.run_for(6.0, until=lambda: abs(self.alt() - alt) < 0.05)
        assert abs(self.alt() - alt) < 0.05


# --- frames ----------------------------------------------------------------------------------

def _rot(q: tuple[float, float, float, float], v: tuple[float, float, float]
         ) -> tuple[float, float, float]:
    r = qmul(qmul(q, (0.0, *v)), qconj(q))
    return (r[1], r[2], r[3])


angles = st.floats(-3.0, 3.0)
vecs = st.tuples(*[st.floats(-10, 10)] * 3)


@given(angles, st.floats(-1.4, 1.4), angles, vecs)
def test_frames_agree(roll: float, pitch: float, yaw: float, b: tuple[float, ...]) -> None:
    q_enu = quat_from_euler(roll, pitch, yaw)
    q_ned = quat_enu_flu_to_ned_frd(q_enu)
    bv = (b[0], b[1], b[2])
    # a body vector rotated to the world must be the same arrow in both conventions
    w_enu = _rot(q_enu, bv)
    w_ned = _rot(q_ned, flu_to_frd(bv))
    assert np.allclose(enu_to_ned(w_enu), w_ned, atol=1e-9)
    assert np.allclose(ned_to_enu(enu_to_ned(bv)), bv)
    assert np.allclose(flu_to_frd(flu_to_frd(bv)), bv)


def test_heading_conventions() -> None:
    # nose east in ENU (yaw 0) is heading 90 deg in NED; nose north (ENU yaw 90) is 0
    assert euler_from_quat(quat_enu_flu_to_ned_frd((1, 0, 0, 0)))[2] == pytest.approx(math.pi / 2)
    q = quat_from_euler(0, 0, math.pi / 2)
    assert euler_from_quat(quat_enu_flu_to_ned_frd(q))[2] == pytest.approx(0, abs=1e-12)
    # FLU roll +0.2 about x forward lifts the left side: right wing down, FRD roll +0.2;
    # FLU pitch +0.2 about y left puts the nose down: FRD pitch -0.2
    r = euler_from_quat(quat_enu_flu_to_ned_frd(quat_from_euler(0.2, 0.0, 0.0)))
    assert r[0] == pytest.approx(0.2) and r[1] == pytest.approx(0.0, abs=1e-12)
    p = euler_from_quat(quat_enu_flu_to_ned_frd(quat_from_euler(0.0, 0.2, 0.0)))
    assert p[1] == pytest.approx(-0.2) and p[0] == pytest.approx(0.0, abs=1e-12)


# --- MAVSDK over UDP ------------------------------------------------------------------------

@pytest.mark.realtime
async def test_mavsdk_takeoff_hold_land_disarm() -> None:
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    # an unmodified MAVSDK asks for no streams: the MAVn_* rates must be set (as on 4.7)
    cfg = config(MAV1_EXT_STAT=2, MAV1_POSITION=25, MAV1_EXTRA1=10, MAV1_EXTRA3=2)
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)
    with RealTimeRunner(plant, fc, [srv]) as runner:
        async with Mavsdk(Configuration.create_manual(245, 190, False)) as m:
            await m.add_any_connection(srv.url)
            system = await m.first_autopilot(5.0)
            assert system is not None
            action, tel = ActionAsync(system), TelemetryAsync(system)
            await action.set_takeoff_altitude(1.0)
            await action.arm()
            await action.takeoff()
            alt: list[float] = []

            async def altitude() -> float:
                async for pv in tel.subscribe_position_velocity_ned():
                    return -float(pv.position.down_m)
                return math.nan

            t0 = time.monotonic()
            while time.monotonic() - t0 < 8.0:
                a = await asyncio.wait_for(altitude(), 2.0)
                if abs(a - 1.0) < 0.1:
                    break
            hold_t = time.monotonic()
            while time.monotonic() - hold_t < 2.0:
                alt.append(await asyncio.wait_for(altitude(), 2.0))
            assert len(alt) > 20
            assert max(abs(a - 1.0) for a in alt) < 0.10
            assert (await tel.flight_mode()).name == "OFFBOARD"  # MAVSDK's name for GUIDED
            assert await tel.in_air()
            # offboard (GUIDED) position, then velocity setpoints; stop() brakes (BRAKE)
            off = OffboardAsync(system)
            await off.set_position_ned(PositionNedYaw(0.5, 0.0, -1.0, 90.0))
            await off.start()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 5.0:
                pv = (await tel.position_velocity_ned()).position
                if abs(pv.north_m - 0.5) < 0.05:
                    break
                await asyncio.sleep(0.1)
            assert abs(pv.north_m - 0.5) < 0.05 and abs(pv.down_m + 1.0) < 0.1
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.3, 0.0, 90.0))
            await asyncio.sleep(1.5)
            assert (await tel.position_velocity_ned()).velocity.east_m_s == pytest.approx(
                0.3, abs=0.08)
            await off.stop()
            await asyncio.sleep(0.6)
            assert fc.mode == Mode.BRAKE
            assert (await tel.flight_mode()).name == "HOLD"  # MAVSDK's name for BRAKE
            await action.land()

            async def landed() -> None:
                async for armed in tel.subscribe_armed():
                    if not armed:
                        return

            async def on_ground() -> None:
                async for st_ in tel.subscribe_landed_state():
                    if st_ == LandedState.ON_GROUND:
                        return

            await asyncio.wait_for(landed(), 8.0)
            await asyncio.wait_for(on_ground(), 2.0)
        assert runner.error is None
    assert fc.events.count("Arming motors") == 1
    assert any(e.startswith("Disarming motors (Landed)") for e in fc.events)
    assert plant.on_ground()


# --- Stabilize by hand (pymavlink as the GCS, system id 255) --------------------------------

@pytest.mark.realtime
def test_stabilize_manual_control_tracks_roll_pitch() -> None:
    cfg = config()
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{srv.port}", source_system=255,
                                     source_component=190)
    amax = math.radians(30)
    errs: list[tuple[float, float]] = []
    try:
        with RealTimeRunner(plant, fc, [srv]) as runner:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
            assert gcs.wait_heartbeat(timeout=3) is not None
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                      mav.MAVLINK_MSG_ID_ATTITUDE, 20_000, 0, 0, 0, 0, 0)
            gcs.mav.manual_control_send(1, 0, 0, 0, 0, 0)
            time.sleep(0.05)
            gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
            assert ack is not None and ack.result == 0
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:  # climb off the floor
                gcs.mav.manual_control_send(1, 0, 0, 700, 0, 0)
                time.sleep(0.02)
            assert not plant.on_ground()
            t0 = time.monotonic()
            last: tuple[float, float] = (0.0, 0.0)
            # a host stall (the runner skips ahead) is not the FC's tracking: samples within
            # 0.3 s of one are left out, as the benchmarks count stalls apart
            stalls, skip_until = runner.stalls, 0.0
            while (t := time.monotonic() - t0) < 3.5:
                if runner.stalls != stalls:
                    stalls, skip_until = runner.stalls, t + 0.3
                rc = 0.25 * math.sin(2 * math.pi * 0.5 * t)
                pc = 0.2 * math.sin(2 * math.pi * 0.4 * t + 1.0)
                gcs.mav.manual_control_send(1, int(-pc / amax * 1000), int(rc / amax * 1000),
                                            500, 0, 0)
                end = time.monotonic() + 0.02
                while time.monotonic() < end:
                    a = gcs.recv_match(type="ATTITUDE", blocking=True, timeout=0.02)
                    if a is not None and t > 0.7 and t > skip_until:
                        errs.append((a.roll - last[0], a.pitch - last[1]))
                last = (rc, pc)
            assert runner.error is None
    finally:
        gcs.close()
    e = np.abs(np.array(errs))
    assert len(errs) > 50
    # tracking against the command sent one period earlier (the link's own delay)
    print(f"Stabilize tracking: max |roll err| {e[:, 0].max():.4f} rad, "
          f"max |pitch err| {e[:, 1].max():.4f} rad over {len(errs)} samples")
    assert e[:, 0].max() < 0.08 and e[:, 1].max() < 0.08
    assert fc.mode == Mode.STABILIZE and fc.armed


def test_manual_control_only_from_sysid_mygcs() -> None:
    rig = Rig(sysid=245)
    rig.send(mav.MAVLink_manual_control_message(1, 0, 500, 800, 0, 0))
    assert rig.fc.manual_time is None
    rig2 = Rig(sysid=255)
    rig2.send(mav.MAVLink_manual_control_message(1, 0, 500, 800, 0, 0))
    assert rig2.fc.manual_time is not None


def test_stabilize_refuses_arming_with_throttle_up() -> None:
    rig = Rig(sysid=255)
    rig.send(mav.MAVLink_manual_control_message(1, 0, 0, 600, 0, 0))
    assert rig.cmd(400, 1) == mav.MAV_RESULT_FAILED
    assert any("Throttle too high" in m.text for m in rig.take("STATUSTEXT"))
    rig.send(mav.MAVLink_manual_control_message(1, 0, 0, 0, 0, 0))
    assert rig.cmd(400, 1) == 0


# --- large lean in Stabilize: attitude over thrust ------------------------------------------

def _bank_rig(angle_max_cdeg: float = 8000) -> Rig:
    """Rig with the GCS as system 255, armed in Stabilize and hovering at about 3.5 m."""
    rig = Rig(config(ANGLE_MAX=angle_max_cdeg), sysid=255)
    rig.send(mav.MAVLink_manual_control_message(1, 0, 0, 0, 0, 0))
    assert rig.cmd(400, 1) == 0
    _hold(rig, 0.0, 0.0, 4.0, alt=3.5)
    assert abs(rig.alt() - 3.5) < 0.2
    return rig


def _stick_for(rig: Rig, roll: float, pitch: float, alt: float) -> tuple[int, int, int]:
    """MANUAL_CONTROL x, y, z: the angles (ANGLE_MAX at full stick) and a height-holding
    throttle (a pilot's feel: half stick hovers, the angle boost does the rest)."""
    am = math.radians(rig.fc.params["ANGLE_MAX"] / 100)
    vz = float(rig.plant.velocity()[2])
    thr = 0.5 * (1 + max(-0.9, min(0.9, (3.0 * (alt - rig.alt()) - 2.5 * vz) / 9.81)))
    return int(-pitch / am * 1000), int(roll / am * 1000), int(thr * 1000)


def _hold(rig: Rig, roll: float, pitch: float, seconds: float, alt: float = 3.5
          ) -> list[tuple[float, float, float]]:
    """Fly the stick for ``seconds``, sending at 50 Hz; (roll, pitch, tilt) seen each send."""
    out = []
    end = rig.plant.t + seconds
    while rig.plant.t < end:
        x, y, z = _stick_for(rig, roll, pitch, alt)
        rig.send(mav.MAVLink_manual_control_message(1, x, y, z, 0, 0))
        rig.run.run_for(0.02)
        r, p, _ = rig.fc.sense().euler
        out.append((r, p, math.acos(max(-1.0, min(1.0, math.cos(r) * math.cos(p))))))
    return out


def test_full_throttle_is_what_the_escs_give() -> None:
    """The mixer's full thrust is what DShot's top speed gives (Eq. 1 at Eq. 2's peak), so
    that it never plans on thrust the ESCs cannot make."""
    cfg = config()
    fc = FakeFC(cfg, make_plant(cfg))
    v = cfg.vehicle
    top = v.rotor.k_f * float(speed_from_dshot(v.dshot, 2047)) ** 2
    assert fc._thrust_max == pytest.approx(min(v.rotor.thrust_max, top), rel=1e-6)
    f = fc._allocate(10 * ROTORS * fc._thrust_max, (0.0, 0.0, 0.0), True)
    assert max(f) <= fc._thrust_max + 1e-9


@pytest.mark.parametrize("bank", [math.radians(60), math.radians(70)])
def test_stabilize_holds_a_steep_bank_and_recovers(bank: float) -> None:
    """60 and 70 deg of bank held in Stabilize without a tumble (70 deg needs more thrust
    than the rotors have, so the vehicle sinks, but keeps its attitude), then level."""
    rig = _bank_rig()
    seen = _hold(rig, bank, 0.0, 1.2)
    settled = [r for r, _, _ in seen[len(seen) // 2:]]
    assert max(abs(r - bank) for r in settled) < 0.05
    assert max(t for _, _, t in seen) < bank + 0.12  # no run-away past the bank
    level = _hold(rig, 0.0, 0.0, 1.5)
    assert max(abs(r) for r, _, _ in level[-15:]) < 0.03
    assert max(abs(p) for _, p, _ in level[-15:]) < 0.03
    assert rig.alt() > 1.0 and not rig.plant.on_ground()


def test_stabilize_steep_pitch_and_diagonal_lean() -> None:
    """Pitch and a combined roll + pitch (ANGLE_MAX's circular limit) hold as well."""
    rig = _bank_rig(6500)
    seen = _hold(rig, 0.0, -math.radians(60), 1.0)
    assert max(abs(p + math.radians(60)) for _, p, _ in seen[len(seen) // 2:]) < 0.05
    _hold(rig, 0.0, 0.0, 1.0)
    seen = _hold(rig, 1.0, 1.0, 1.0)  # beyond the limit together: scaled to 65 deg of lean
    tilt = [t for _, _, t in seen[len(seen) // 2:]]
    assert max(tilt) < math.radians(65) + 0.05 and min(tilt) > math.radians(55)
    _hold(rig, 0.0, 0.0, 1.5)
    assert rig.alt() > 1.0 and abs(rig.fc.sense().euler[0]) < 0.05


def test_stabilize_zero_throttle_in_the_air_keeps_attitude() -> None:
    """Throttle cut in the air: the rotors idle at MOT_SPIN_MIN and the attitude holds
    (they used to stop, and the vehicle tumbled)."""
    rig = _bank_rig()
    am = math.radians(rig.fc.params["ANGLE_MAX"] / 100)
    for _ in range(15):  # 0.3 s at zero throttle with 0.5 rad of roll commanded
        rig.send(mav.MAVLink_manual_control_message(1, 0, int(0.5 / am * 1000), 0, 0, 0))
        rig.run.run_for(0.02)
    assert min(rig.fc.rotor_cmd) > 0
    assert abs(rig.fc.sense().euler[0] - 0.5) < 0.1
    _hold(rig, 0.0, 0.0, 2.0, alt=2.0)
    assert not rig.plant.on_ground() and abs(rig.fc.sense().euler[0]) < 0.05


@functools.cache
def _mixer_fc() -> tuple[Config, FakeFC]:
    cfg = config()
    return cfg, FakeFC(cfg, make_plant(cfg))


@given(st.floats(0.0, 8.0), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-0.3, 0.3))
@settings(max_examples=200, deadline=None)
def test_mixer_attitude_over_thrust(thrust: float, tx: float, ty: float, tz: float) -> None:
    """In the air: every rotor inside its range; roll/pitch torque given whole whenever any
    collective could fit it (else scaled, direction kept), whatever the collective asked."""
    cfg, fc = _mixer_fc()
    fmax = fc._thrust_max
    fmin = fc.params["MOT_SPIN_MIN"] ** 2 * fmax
    total = thrust * ROTORS
    f = fc._allocate(total, (tx, ty, 0.0), True)
    assert all(fmin - 1e-9 <= x <= fmax + 1e-9 for x in f)
    got = mix(cfg.vehicle, f)  # [thrust, tx, ty, tz] in FLU
    want = frd_to_flu((tx, ty, 0.0))
    spread = max(unmix(cfg.vehicle, [0.0, want[0], want[1], 0.0])) - \
        min(unmix(cfg.vehicle, [0.0, want[0], want[1], 0.0]))
    if spread <= fmax - fmin - 1e-6:
        assert got[1] == pytest.approx(want[0], abs=1e-6)
        assert got[2] == pytest.approx(want[1], abs=1e-6)
        assert not fc._mix_limited[0]
    else:
        k = got[1] / want[0] if abs(want[0]) > 1e-9 else got[2] / want[1]
        assert 0 <= k < 1
        assert got[1] == pytest.approx(k * want[0], abs=1e-6)
        assert got[2] == pytest.approx(k * want[1], abs=1e-6)
        assert fc._mix_limited[0]
    f3 = fc._allocate(total, (tx, ty, tz), True)
    assert all(fmin - 1e-9 <= x <= fmax + 1e-9 for x in f3)


@given(st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.0, 3.0),
       st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.0, 3.0))
@settings(max_examples=200)
def test_thrust_heading_error_splits_tilt_from_heading(r0: float, p0: float, y0: float,
                                                       r1: float, p1: float, y1: float) -> None:
    """The roll/pitch part of the attitude error tilts the thrust axis exactly onto the
    target's; a pure heading change is all yaw."""
    q = quat_from_euler(r0, p0, y0)
    qd = quat_from_euler(r1, p1, y1)
    ex, ey, _ = _thrust_heading_error(q, qd)
    ang = math.hypot(ex, ey)
    if ang > 1e-9:
        h = math.sin(ang / 2)
        q_tilt = (math.cos(ang / 2), ex / ang * h, ey / ang * h, 0.0)
        z_after = _rot(qmul(q, q_tilt), (0.0, 0.0, 1.0))
    else:
        z_after = _rot(q, (0.0, 0.0, 1.0))
    z_target = _rot(qd, (0.0, 0.0, 1.0))
    assert np.allclose(z_after, z_target, atol=1e-6)
    # the same attitude turned about its own thrust axis: all heading, no tilt
    ex, ey, ez = _thrust_heading_error(q, qmul(q, quat_from_euler(0.0, 0.0, 0.3)))
    assert abs(ex) < 1e-9 and abs(ey) < 1e-9 and ez == pytest.approx(0.3)


# --- GUIDED setpoints -------------------------------------------------------------------------

def test_guided_position_then_velocity_with_timeout() -> None:
    rig = Rig(config(GUID_TIMEOUT=1.0))
    rig.takeoff(1.0)
    # position 0x9F8 in LOCAL_NED: 1 m north, 0.5 m east, 1.5 m up
    rig.send(mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0x9F8, 1.0, 0.5, -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0))
    rig.run.run_for(6.0)
    p = rig.plant.position() - np.array(rig.fc.origin_enu)
    assert np.allclose(p, [0.5, 1.0, 1.5], atol=0.05)  # ENU: east, north, up
    # velocity 0x9C7: 0.5 m/s east, then the stream stops: GUID_TIMEOUT brakes it
    for _ in range(20):
        rig.send(mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0x9C7, 0, 0, 0, 0.0, 0.5, 0.0, 0, 0, 0, 0.0, 0))
        rig.run.run_for(0.1)
    assert rig.plant.velocity()[0] == pytest.approx(0.5, abs=0.1)
    rig.run.run_for(3.0)
    assert np.linalg.norm(rig.plant.velocity()) < 0.05
    assert rig.fc.mode == Mode.GUIDED


def test_setpoints_ignored_outside_guided() -> None:
    rig = Rig()
    rig.send(mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0x9F8, 1.0, 0.5, -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0))
    rig.run.run_for(1.0)
    assert rig.plant.on_ground() and rig.fc._guided_p is None


# --- commands, parameters, streams ----------------------------------------------------------

def test_commands_idempotent_and_acked_to_sender() -> None:
    rig = Rig()
    assert rig.cmd(400, 1) == 0
    assert rig.cmd(400, 1) == 0
    assert rig.cmd(176, 1, 4) == 0
    assert rig.cmd(22, 0, 0, 0, 0, 0, 0, 1.0) == 0
    # a resent take-off once off the ground fails, as ArduCopter's (MAVSDK resends only
    # while no ack came)
    rig.run.run_for(0.5)
    assert rig.cmd(22, 0, 0, 0, 0, 0, 0, 1.0) == mav.MAV_RESULT_FAILED
    ack = rig.take("COMMAND_ACK")[-1]
    assert (ack.target_system, ack.target_component) == (245, 190)
    assert rig.cmd(176, 1, 99) == mav.MAV_RESULT_FAILED  # unknown mode
    assert rig.cmd(31337) == mav.MAV_RESULT_UNSUPPORTED
    rig.run.run_for(0.5)
    assert rig.cmd(400, 0) == mav.MAV_RESULT_FAILED  # in the air
    assert rig.cmd(400, 0, 21196) == 0  # kill
    assert not rig.fc.armed


def test_request_message_interval_and_autopilot_version() -> None:
    rig = Rig()
    assert rig.cmd(512, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    av = rig.take("AUTOPILOT_VERSION")
    assert av and av[0].capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert rig.cmd(520, 1) == 0
    assert rig.cmd(512, mav.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert rig.take("HOME_POSITION")
    assert rig.cmd(512, 9999) == mav.MAV_RESULT_FAILED
    # ATTITUDE at 200 Hz on request, and off
    assert rig.cmd(511, mav.MAVLINK_MSG_ID_ATTITUDE, 5000) == 0
    rig.take()
    rig.seen.clear()
    rig.run.run_for(1.0)
    n = len(rig.take("ATTITUDE"))
    assert 190 <= n <= 210
    assert rig.cmd(511, mav.MAVLINK_MSG_ID_ATTITUDE, -1) == 0
    rig.seen.clear()
    rig.run.run_for(0.5)
    assert not rig.take("ATTITUDE")
    hb = rig.take("HEARTBEAT")
    assert hb and hb[-1].type == mav.MAV_TYPE_QUADROTOR
    assert hb[-1].autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb[-1].get_srcSystem() == 1 and hb[-1].get_srcComponent() == 1


def test_streams_present_at_rates() -> None:
    rig = Rig()
    rig.run.run_for(2.0)
    counts: dict[str, int] = {}
    for m in rig.take():
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    for kind in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE",
                 "SYS_STATUS", "BATTERY_STATUS", "ESC_TELEMETRY_1_TO_4", "HEARTBEAT"):
        assert counts.get(kind, 0) >= 2, kind
    assert counts["HEARTBEAT"] in (2, 3)
    gp = rig.take("GLOBAL_POSITION_INT")[-1]
    assert gp.lat == round(rig.cfg.fakes.home_lat * 1e7)
    ss = rig.take("SYS_STATUS")[-1]
    assert ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert ss.voltage_battery > 10000


def test_parameter_protocol() -> None:
    rig = Rig()
    rig.send(mav.MAVLink_param_request_list_message(1, 1))
    vals = rig.take("PARAM_VALUE")
    assert len(vals) == len(PARAMS) and vals[0].param_count == len(PARAMS)
    names = {v.param_id for v in vals}
    for want in ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "BATT_LOW_VOLT", "BATT_CRT_VOLT",
                 "BATT_FS_LOW_ACT", "BATT_FS_CRT_ACT", "GUID_TIMEOUT", "MAV_GCS_SYSID",
                 "SERVO_BLH_3DMASK"):
        assert want in names
    rig.seen.clear()
    rig.send(mav.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 5.0, 2))
    echo = rig.take("PARAM_VALUE")
    assert echo[-1].param_id == "FS_GCS_ENABLE" and echo[-1].param_value == 5.0
    rig.send(mav.MAVLink_param_request_read_message(1, 1, b"BATT_LOW_VOLT", -1))
    assert rig.take("PARAM_VALUE")[-1].param_value == pytest.approx(
        rig.cfg.vehicle.battery.low_voltage)
    rig.seen.clear()
    rig.send(mav.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
    assert not rig.take("PARAM_VALUE")
    with pytest.raises(ValueError, match="NO_SUCH"):
        FakeFC(config(NO_SUCH=1.0), make_plant(config()))


# --- direct rotor control -------------------------------------------------------------------

def test_do_set_actuator_spins_rotors_and_they_stop_after_timeout() -> None:
    rig = Rig()
    assert rig.cmd(187, 0.5, -0.5, 0.3, NAN, 0, 0, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.cmd(400, 1) == 0
    assert rig.cmd(187, 1.5, 0, 0, 0, 0, 0, 0) == mav.MAV_RESULT_DENIED
    for _ in range(10):
        assert rig.cmd(187, 0.5, -0.5, 0.3, NAN, 0, 0, 0) == 0
        rig.run.run_for(0.02)
    w = rig.plant.rotor_speeds()
    d = rig.cfg.vehicle.dshot
    w_half = float(speed_from_dshot(d, 48 + 0.5 * 1999))
    assert w[0] == pytest.approx(w_half, rel=0.03)
    assert w[1] == pytest.approx(-w_half, rel=0.03)  # reversed spin in the other band
    assert w[2] == pytest.approx(float(speed_from_dshot(d, 48 + 0.3 * 1999)), rel=0.03)
    assert w[3] == pytest.approx(0.0, abs=1.0)  # NaN: unchanged (never set)
    # ArduPilot sends PWM above 1500 us as the low band: forward there when the forward
    # band is "low" (the vehicle's config), below 1500 when it is "high"
    if d.forward_band == "low":
        assert rig.fc.pwm[1] < 1500 < rig.fc.pwm[0]
    else:
        assert rig.fc.pwm[0] < 1500 < rig.fc.pwm[1]
    assert rig.cmd(187, 0.5, 0, 0, 0, 0, 0, 1) == mav.MAV_RESULT_UNSUPPORTED  # another set
    # commands stop: outputs fall back after links.rotors.actuator_timeout
    timeout = rig.cfg.links.rotors.actuator_timeout
    rig.run.run_for(timeout - 0.05)
    assert abs(rig.plant.rotor_speeds()[0]) > 0.5 * w_half
    rig.run.run_for(0.3)
    assert np.all(np.abs(rig.plant.rotor_speeds()) < 0.01 * w_half)
    assert rig.plant.on_ground()


def test_disarm_delay_even_while_rolling_on_the_rotors() -> None:
    """ArduCopter's default DISARM_DELAY (10 s) disarms a vehicle armed on the ground, rotor
    overrides (rolling) included; rqd.parm (and sim.toml) set 0."""
    rig = Rig()
    assert rig.fc.params["DISARM_DELAY"] == 10
    assert rig.cmd(400, 1) == 0
    for _ in range(200):  # rolling on the rotors for 8 s: no exemption
        rig.cmd(187, 0.1, 0.1, 0.1, 0.1, 0, 0, 0)
        rig.run.run_for(0.04)
    assert rig.fc.armed
    for _ in range(75):
        rig.cmd(187, 0.1, 0.1, 0.1, 0.1, 0, 0, 0)
        rig.run.run_for(0.04)
    assert not rig.fc.armed
    assert any("auto disarm" in e for e in rig.fc.events)
    rig2 = Rig(config(DISARM_DELAY=0))  # as rqd.parm: stays armed on the ground
    assert rig2.cmd(400, 1) == 0
    rig2.run.run_for(12.0)
    assert rig2.fc.armed


def test_sim_config_repeats_the_vehicle_parameters() -> None:
    """configs/sim.toml's fakes.fc_params agree with drivers/ardupilot/rqd.parm on every
    name the fake has, and the fake has no parameter ArduPilot lacks."""
    parm = vehicle_parm()
    sim = load_config("configs/sim.toml").fakes.fc_params
    shared = sorted(n for n in parm if n in PARAMS)
    assert {"DISARM_DELAY", "FRAME_CLASS", "MAV_GCS_SYSID"} <= set(shared)
    effective = {n: sim.get(n, PARAMS[n].default) for n in shared}
    assert effective == {n: parm[n] for n in shared}
    assert "ATC_ACCEL_FF" not in PARAMS and "SYSID_MYGCS" not in PARAMS


# --- failsafes --------------------------------------------------------------------------------

def test_gcs_heartbeat_loss_lands_in_flight() -> None:
    rig = Rig(config(FS_GCS_ENABLE=5, FS_GCS_TIMEOUT=2.0, MAV_GCS_SYSID=245))
    rig.auto_heartbeat = True
    rig.takeoff(1.0)
    rig.run.run_for(3.0)
    assert rig.fc.mode == Mode.GUIDED and not rig.fc.failsafe_gcs
    rig.auto_heartbeat = False
    rig.run.run_for(2.5)  # silence > FS_GCS_TIMEOUT
    assert rig.fc.failsafe_gcs and rig.fc.mode == Mode.LAND
    assert any(m.text == "GCS Failsafe" for m in rig.take("STATUSTEXT"))
    rig.run.run_for(1.0)
    assert rig.take("HEARTBEAT")[-1].system_status == mav.MAV_STATE_CRITICAL
    rig.run.run_for(6.0, until=lambda: not rig.fc.armed)
    assert not rig.fc.armed and rig.plant.on_ground()
    rig.heartbeat()
    rig.run.run_for(0.1)
    assert not rig.fc.failsafe_gcs


def test_gcs_heartbeat_loss_on_ground_disarms_and_rtl_action() -> None:
    rig = Rig(config(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=1.0, MAV_GCS_SYSID=245))
    rig.heartbeat()
    assert rig.cmd(400, 1) == 0
    rig.run.run_for(1.5)
    assert not rig.fc.armed
    rig2 = Rig(config(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=1.0, MAV_GCS_SYSID=245, RTL_ALT=200))
    rig2.auto_heartbeat = True
    rig2.takeoff(1.0)
    rig2.auto_heartbeat = False
    rig2.run.run_for(1.6)
    assert rig2.fc.mode == Mode.RTL
    rig2.run.run_for(2.0)
    assert rig2.alt() > 1.3  # climbing to RTL_ALT before returning


def test_heartbeats_from_other_systems_do_not_count() -> None:
    rig = Rig(config(FS_GCS_ENABLE=5, FS_GCS_TIMEOUT=1.0), sysid=245)  # MAV_GCS_SYSID 255
    rig.heartbeat()
    rig.takeoff(1.0)
    rig.run.run_for(1.5)
    assert not rig.fc.failsafe_gcs  # never saw its GCS: no failsafe (as ArduPilot)


def test_battery_low_and_critical_failsafes() -> None:
    rig = Rig(config(BATT_FS_LOW_ACT=2, BATT_FS_CRT_ACT=1, BATT_LOW_TIMER=1, RTL_ALT=200))
    rig.takeoff(1.0)
    low, crt = rig.cfg.vehicle.battery.low_voltage, rig.cfg.vehicle.battery.critical_voltage

    def drain_to(volts: float) -> None:
        for _ in range(400):
            if rig.plant.battery_voltage() < volts:
                return
            rig.run.drain_battery(5.0)
            rig.run.run_for(0.002)
        raise AssertionError(f"could not drain to {volts} V")

    drain_to((low + crt) / 2)
    rig.run.run_for(1.5)
    assert rig.fc.failsafe_batt == 1 and rig.fc.mode == Mode.RTL
    assert rig.take("BATTERY_STATUS")[-1].charge_state == mav.MAV_BATTERY_CHARGE_STATE_LOW
    drain_to(crt - 0.3)
    rig.run.run_for(1.5)
    assert rig.fc.failsafe_batt == 2 and Mode(int(rig.fc.mode)) == Mode.LAND
    assert any("critical" in m.text for m in rig.take("STATUSTEXT"))
    rig.run.run_for(8.0, until=lambda: not rig.fc.armed)
    assert not rig.fc.armed
    assert rig.cmd(400, 1) == mav.MAV_RESULT_FAILED  # pre-arm: battery failsafe


def test_extended_sys_state_follows_takeoff_and_landing() -> None:
    rig = Rig()
    rig.takeoff(1.0)
    states = []
    assert rig.cmd(21) == 0
    for _ in range(80):
        rig.run.run_for(0.1)
        states.append(rig.fc.landed_state)
    assert Landed.LANDING in states and states[-1] == Landed.ON_GROUND


# --- faults and bad bytes -----------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_crash(data: bytes) -> None:
    fc = _FC_FOR_FUZZ
    codec = Codec()
    for m in codec.decode("fuzz", data):
        fc.handle(m, 1.0)
    fc.tick(1.0)


_FC_FOR_FUZZ = FakeFC(config(), make_plant(config()))


def _valid_packets() -> list[bytes]:
    out = []
    m = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    for msg in (mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
                mav.MAVLink_command_long_message(1, 1, 187, 0, 9e9, NAN, -1e30, 0, 0, 0, 0),
                mav.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, 1, 0x9F8, NAN, 1e38, -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0),
                mav.MAVLink_manual_control_message(1, 32767, -32768, 1000, 0, 0),
                mav.MAVLink_param_set_message(1, 1, b"\xff\xfe", NAN, 9)):
        out.append(msg.pack(m))
    return out


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5), st.integers(0, 300), st.integers(0, 255)),
                max_size=6))
def test_corrupted_valid_packets_never_crash(edits: list[tuple[int, int, int]]) -> None:
    pk = _valid_packets()
    codec = Codec()
    for which, pos, val in edits:
        b = bytearray(pk[which])
        b[pos % len(b)] = val
        for m in codec.decode("fuzz", bytes(b)):
            _FC_FOR_FUZZ.handle(m, 2.0)
    for p in pk:
        for m in codec.decode("fuzz", p):
            _FC_FOR_FUZZ.handle(m, 2.0)
    _FC_FOR_FUZZ.tick(2.0)


@pytest.mark.realtime
def test_udp_garbage_then_service_continues() -> None:
    cfg = config()
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(0.05)
    try:
        with RealTimeRunner(plant, fc, [srv]) as runner:
            rng = np.random.default_rng(7)
            for _ in range(200):
                sock.sendto(rng.integers(0, 256, int(rng.integers(1, 300)),
                                         dtype=np.uint8).tobytes(), ("127.0.0.1", srv.port))
            for p in _valid_packets():
                b = bytearray(p)
                b[len(b) // 2] ^= 0x55
                sock.sendto(bytes(b), ("127.0.0.1", srv.port))
            req = mav.MAVLink_param_request_read_message(1, 1, b"GUID_TIMEOUT", -1)
            sock.sendto(req.pack(mav.MAVLink(None, 245, 190)), ("127.0.0.1", srv.port))
            parser = mav.MAVLink(None)
            parser.robust_parsing = True
            got = None
            end = time.monotonic() + 2.0
            while got is None and time.monotonic() < end:
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "PARAM_VALUE":
                        got = m
            assert got is not None and got.param_value == pytest.approx(3.0)
            assert srv.codec.rx_errors > 0
            assert runner.error is None
    finally:
        sock.close()


def test_fault_hooks_drop_duplicate_silent_reboot() -> None:
    f = Faults(drop=1.0)
    rig = Rig(faults=f)
    rig.run.run_for(1.5)
    assert not rig.take()
    f.drop, f.duplicate = 0.0, 1.0
    rig.run.run_for(1.0)
    hb = rig.take("HEARTBEAT")
    assert len(hb) >= 2 and len(hb) % 2 == 0
    f.duplicate, f.silent = 0.0, True
    rig.seen.clear()
    rig.run.run_for(1.5)
    assert not rig.take()
    f.silent = False
    f.delay = 0.5
    rig.run.run_for(0.3)
    assert not rig.take("HEARTBEAT")
    rig.run.run_for(1.5)
    assert rig.take("HEARTBEAT")
    f.delay = 0.0
    assert rig.cmd(400, 1) == 0
    rig.run.reboot()
    assert not rig.fc.armed and rig.fc.silent(rig.plant.t)
    assert rig.cmd(400, 1) is None  # rebooting: no answer
    rig.run.run_for(1.6)
    assert rig.cmd(400, 1) == 0


@pytest.mark.realtime
def test_pty_serial_link() -> None:
    if not hasattr(os, "openpty"):
        pytest.skip("no pseudo-terminals on this platform")
    cfg = config()
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    pty = FcPtyServer(fc)
    assert pty.url.startswith("serial:///dev/")
    with RealTimeRunner(plant, fc, [pty]):
        # a serial client without pyserial: the terminal opened raw, MAVLink parsed by hand
        fd = os.open(pty.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(fd)
            parser = mav.MAVLink(None)
            parser.robust_parsing = True
            me = mav.MAVLink(None, srcSystem=245, srcComponent=190)

            def wait(kind: str) -> Any:
                end = time.monotonic() + 3.0
                while time.monotonic() < end:
                    try:
                        data = os.read(fd, 4096)
                    except BlockingIOError:
                        time.sleep(0.005)
                        continue
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == kind:
                            return m
                return None

            hb = wait("HEARTBEAT")
            assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            os.write(fd, mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0,
                                                          0).pack(me))
            ack = wait("COMMAND_ACK")
            assert ack is not None and ack.result == 0
        finally:
            os.close(fd)
    assert fc.armed


def test_dataflash_written_when_configured(tmp_path: Path) -> None:
    for where, expect in ((tmp_path / "run.bin", tmp_path / "run.bin"),
                          (tmp_path / "logs", None)):
        d = config().model_dump(mode="json")
        d["fakes"]["dataflash_log"] = str(where)
        cfg = parse_config(d)
        plant = make_plant(cfg)
        fc = build_fc(cfg, plant)
        FastRunner(plant, fc, []).run_for(0.5)
        fc.close()
        files = [expect] if expect is not None else list((tmp_path / "logs").glob("fc-*.bin"))
        assert len(files) == 1 and files[0].stat().st_size > 1000
    assert build_fc(config(), make_plant(config())).log is None


@pytest.mark.realtime
def test_a_starved_plant_thread_skips_ahead_and_says_how_far_behind() -> None:
    """Holding the runner's lock for 0.3 s starves the plant the way a loaded host does: it
    stands still, then skips ahead (no burst of catch-up physics under old commands), and the
    stall is counted with how far behind real time it was (``rqd fakes`` logs it)."""
    cfg = config()
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)
    with RealTimeRunner(plant, fc, [srv]) as runner:
        time.sleep(0.2)
        with runner.lock:
            t_frozen = plant.t
            time.sleep(0.3)
            assert plant.t == t_frozen
        deadline = time.monotonic() + 2.0
        while runner.stalls == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert runner.stalls >= 1
        t, behind = runner.last_stall
        assert t == pytest.approx(t_frozen, abs=0.01) and behind >= 0.25
        assert runner.longest_stall >= behind


def test_crash_check_disarms_as_arducopter() -> None:
    """crash_check.cpp: armed in the air, leaning past 15 deg with the thrust vector more than
    30 deg off its target, slow and not accelerating, for 2 s: "Crash: Disarming"."""
    from rqd.drivers.fake.fc import State

    def still(roll: float) -> State:
        return State(pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0),
                     euler=(roll, 0.0, 0.0), rates=(0.0, 0.0, 0.0), on_ground=True,
                     voltage=16.0, current=0.0, mah=0.0)

    for landed, lean, error, crashes in ((False, 0.5, 0.8, True), (True, 0.5, 0.8, False),
                                         (False, 0.2, 0.8, False), (False, 0.5, 0.4, False)):
        rig = Rig()
        fc = rig.fc
        assert rig.cmd(400, 1) == 0
        fc.landed, fc._thrust_error = landed, error
        t = 0.0
        while t < 1.9:
            fc._crash_check(t, still(lean), 0.01)
            t += 0.01
        assert fc.armed
        for _ in range(20):
            fc._crash_check(t, still(lean), 0.01)
            t += 0.01
        assert fc.armed is not crashes, (landed, lean, error)
        if crashes:
            assert any(e.startswith("Crash: Disarming: AngErr=46>30, Accel=0.0<3.0")
                       for e in fc.events), fc.events
