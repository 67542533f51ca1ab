"""ArduCopter SITL as the fakes' flight controller: the JSON bridge, the parameter files, the
motor order, and (marker ``sitl``, with ``$RQD_SITL``) SITL itself flying rqd's plant."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.sitl_fc import sitl_binary

from rqd.config import Config, ConfigError, load_config, parse_config
from rqd.config.vehicle import Vehicle
from rqd.drivers.fake import sitl
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.sitl import (
    BridgeSetup,
    JsonBridge,
    SitlError,
    SitlFc,
    decode_servo_packet,
    motor_map,
    parse_parm,
    physics_json,
    resolve_binary,
)

ROOT = Path(__file__).resolve().parent.parent
BF_X_REV = {"FRAME_CLASS": 1.0, "FRAME_TYPE": 18.0}


def packet(pwm: list[int], count: int = 1, rate: int = 1200, n: int = 16) -> bytes:
    return struct.pack(f"<HHI{n}H", sitl.MAGIC_16 if n == 16 else sitl.MAGIC_32, rate, count,
                       *(pwm + [0] * (n - len(pwm))))


def outputs(motor_pwm: int, armed: bool) -> list[int]:
    """SERVO1..4 at ``motor_pwm``, SERVO16 the HAL script's arming state."""
    return [motor_pwm] * 4 + [0] * 11 + [2000 if armed else 1000]


def bridge(vehicle: Vehicle, params: dict[str, float] | None = None,
           reversal_delay: float = 0.0) -> JsonBridge:
    plant = Plant(vehicle, rate=1200.0)
    setup = BridgeSetup.from_params(vehicle, {**BF_X_REV, "MOT_PWM_TYPE": 6.0,
                                              **(params or {})},
                                    reversal_delay=reversal_delay)
    return JsonBridge(plant, setup)


# -- parameter files and the motor order ---------------------------------------------------------
def test_parm_files_parse_and_bad_lines_name_file_and_line() -> None:
    p = parse_parm("# c\nFRAME_TYPE 18\nSIM_BATT_VOLTAGE,16.8  # 4S\n\n", "x.parm")
    assert p == {"FRAME_TYPE": 18.0, "SIM_BATT_VOLTAGE": 16.8}
    with pytest.raises(ValueError, match=r"x.parm:2: .*FOO.*not a number"):
        parse_parm("A 1\nFOO bar\n", "x.parm")
    with pytest.raises(ValueError, match=r"x.parm:1: expected NAME VALUE"):
        parse_parm("A 1 2\n", "x.parm")


def test_the_bundled_parameter_files_parse_and_fly_the_plants_motor_order(
        vehicle: Vehicle) -> None:
    files = sitl.vehicle_parm_files()
    params = sitl.load_parms(files)
    assert files[-1] == sitl.SITL_PARM and files[0].exists()
    assert params["SIM_BATT_VOLTAGE"] == pytest.approx(4.2 * vehicle.battery.cells)
    if sitl.needs_script_params(params):
        # a scripted frame: the rotor outputs come from SITL once the script runs (the
        # bridge spins nothing until then); the SITL tests fly it
        assert BridgeSetup.from_params(vehicle, params).motors == ()
        return
    m = motor_map(vehicle, params)
    assert sorted(x.rotor for x in m) == [0, 1, 2, 3]
    # the rotor script's RQD_FNn name the output function of the paper's rotor n
    if "RQD_FN1" in params:
        for x in m:
            assert params[f"RQD_FN{x.rotor + 1}"] == sitl.MOTOR_FUNCTION_1 + x.motor - 1


def test_bf_x_rev_is_the_plants_layout(vehicle: Vehicle) -> None:
    m = {x.motor: x.rotor for x in motor_map(vehicle, BF_X_REV)}
    # Motor1 back right, Motor2 front right, Motor3 back left, Motor4 front left
    assert m == {1: 2, 2: 1, 3: 3, 4: 0}


def test_quad_x_spins_the_wrong_way_for_this_vehicle_and_says_so(vehicle: Vehicle) -> None:
    with pytest.raises(ValueError, match=r"FRAME_TYPE = 1 \(X\) spins motor 1.*BF_X_REV"):
        motor_map(vehicle, {"FRAME_TYPE": 1.0})
    with pytest.raises(ValueError, match="FRAME_TYPE = 3"):
        motor_map(vehicle, {"FRAME_TYPE": 3.0})
    with pytest.raises(ValueError, match="FRAME_CLASS = 2"):
        motor_map(vehicle, {"FRAME_CLASS": 2.0})
    with pytest.raises(ValueError, match=r"motor 3 has no output.*Motor3"):
        motor_map(vehicle, {**BF_X_REV, "SERVO3_FUNCTION": 0.0})


def test_a_scripted_frame_takes_its_rotor_outputs_from_the_rotor_script(
        vehicle: Vehicle) -> None:
    """FRAME_CLASS 16 (6DoF scripting): rotor n is the output of function RQD_FNn."""
    six = {"FRAME_CLASS": 16.0, "FRAME_TYPE": 0.0}
    assert sitl.needs_script_params(six)
    with pytest.raises(ValueError, match=r"FRAME_CLASS = 16 \(6DoF scripting\).*RQD_FN1"):
        motor_map(vehicle, six)
    fns = {"RQD_FN1": 35.0, "RQD_FN2": 33.0, "RQD_FN3": 36.0, "RQD_FN4": 34.0}
    assert not sitl.needs_script_params({**six, **fns})
    m = {x.channel: x.rotor for x in motor_map(vehicle, {**six, **fns})}
    assert m == {2: 0, 0: 1, 3: 2, 1: 3}
    with pytest.raises(ValueError, match=r"RQD_FN2 = 40: no motor output"):
        motor_map(vehicle, {**six, **fns, "RQD_FN2": 40.0})
    with pytest.raises(ValueError, match="one output for two rotors"):
        motor_map(vehicle, {**six, **fns, "RQD_FN2": 35.0})


def test_a_scripted_frame_spins_nothing_until_its_outputs_are_known(vehicle: Vehicle) -> None:
    plant = Plant(vehicle, rate=1200.0)
    setup = BridgeSetup.from_params(vehicle, {"FRAME_CLASS": 16.0, "MOT_PWM_TYPE": 6.0,
                                              "SERVO_BLH_3DMASK": 15.0})
    b = JsonBridge(plant, setup)
    try:
        assert setup.motors == ()
        for i in range(50):
            b.handle(packet(outputs(1800, True), count=i))
        assert np.all(plant.rotor_speeds() == 0.0)
        b.set_motors(motor_map(vehicle, {"FRAME_CLASS": 16.0, "RQD_FN1": 35.0,
                                         "RQD_FN2": 33.0, "RQD_FN3": 36.0, "RQD_FN4": 34.0}))
        for i in range(50, 200):
            b.handle(packet(outputs(1800, True), count=i))
        assert np.all(plant.rotor_speeds() > 100.0)
        assert all(e.reversible for e in b.escs)
    finally:
        b.stop()


def test_motor_map_follows_servo_functions(vehicle: Vehicle) -> None:
    swapped = {**BF_X_REV, "SERVO1_FUNCTION": 34.0, "SERVO2_FUNCTION": 33.0}
    m = {x.channel: x.rotor for x in motor_map(vehicle, swapped)}
    assert m[0] == 1 and m[1] == 2


# -- the wire format -----------------------------------------------------------------------------
def test_servo_packets_decode_and_bad_ones_say_why() -> None:
    fr = decode_servo_packet(packet([1100, 1200, 1300, 1400], count=7, rate=1000))
    assert (fr.frame_rate, fr.frame_count, fr.pwm[:4]) == (1000, 7, (1100, 1200, 1300, 1400))
    assert len(decode_servo_packet(packet([1500], n=32)).pwm) == 32
    with pytest.raises(ValueError, match="magic"):
        decode_servo_packet(struct.pack("<HHI16H", 1234, 1200, 0, *([0] * 16)))
    with pytest.raises(ValueError, match="bytes"):
        decode_servo_packet(b"\x1a\x48abc")
    with pytest.raises(ValueError, match="frame rate 0"):
        decode_servo_packet(packet([], rate=0))


def test_physics_json_is_compact_and_complete() -> None:
    line = physics_json(0.5, (0.0, 1.0, 2.0), (0.0, 0.0, -9.8), (1.0, 2.0, -3.0),
                        (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    text = line.decode()
    assert text.endswith("\n") and " " not in text
    d = json.loads(text)
    assert set(d) == {"timestamp", "imu", "position", "velocity", "quaternion"}
    assert set(d["imu"]) == {"gyro", "accel_body"}
    assert d["position"] == [1.0, 2.0, -3.0]


# -- the bridge ----------------------------------------------------------------------------------
def test_at_rest_the_imu_reads_gravity_up_and_the_frames_are_ned_frd(vehicle: Vehicle) -> None:
    b = bridge(vehicle)
    try:
        b.plant.place_flat(1.0, 2.0, yaw=0.0)   # ENU: 1 m east, 2 m north, facing east
        d = {}
        for i in range(5):
            d = json.loads(b.handle(packet(outputs(1000, False), count=i)) or b"{}")
        assert d["timestamp"] == pytest.approx(5 / 1200)
        assert d["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -vehicle.gravity], abs=1e-9)
        assert d["imu"]["gyro"] == pytest.approx([0.0, 0.0, 0.0])
        assert d["position"] == pytest.approx([2.0, 1.0, 0.0])          # north, east, down
        # facing east: heading 90 deg in NED, level
        w, x, y, z = d["quaternion"]
        assert (w, x, y, z) == pytest.approx((math.cos(math.pi / 4), 0.0, 0.0,
                                              math.sin(math.pi / 4)), abs=1e-9)
        assert b.frames == 5 and b.resent == 0
    finally:
        b.stop()


def test_in_free_fall_the_imu_reads_no_force_and_rates_and_velocity_are_frd_ned(
        vehicle: Vehicle) -> None:
    """Signs of every channel: an airborne body, tilted, turning, moving, rotors off."""
    b = bridge(vehicle)
    try:
        q = (math.cos(0.2), math.sin(0.2), 0.0, 0.0)        # rolled 0.4 rad about body x
        b.plant.place_airborne((0.0, 0.0, 10.0), velocity=(1.0, 2.0, 3.0), attitude=q,
                               body_rates=(0.1, 0.2, 0.3))
        b._v_prev = (1.0, 2.0, 3.0)
        d = json.loads(b.handle(packet(outputs(1000, False), count=1)) or b"{}")
        # free fall: specific force is only the small linear drag
        drag = vehicle.rotor.drag_coefficient * math.sqrt(14.0) / vehicle.mass
        assert np.linalg.norm(d["imu"]["accel_body"]) < 1.5 * drag
        assert d["imu"]["gyro"] == pytest.approx([0.1, -0.2, -0.3], abs=2e-3)
        assert d["velocity"] == pytest.approx([2.0, 1.0, -3.0], abs=0.02)
        assert d["position"][2] == pytest.approx(-10.0, abs=0.01)
        # +x of FLU is +x of FRD: the same roll (right side down) in the NED quaternion
        w, x, y, z = d["quaternion"]
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        assert roll == pytest.approx(0.4, abs=1e-3)   # and the 1/1200 s of its 0.1 rad/s
    finally:
        b.stop()


def test_a_resent_frame_is_answered_without_a_step(vehicle: Vehicle) -> None:
    b = bridge(vehicle)
    try:
        a = b.handle(packet(outputs(1000, False), count=1))
        t = b.plant.t
        assert b.handle(packet(outputs(1000, False), count=1)) == a
        assert b.plant.t == t and b.resent == 1
        assert b.handle(b"junk") is None and b.bad_packets == 1 and "bytes" in b.last_error
    finally:
        b.stop()


def test_the_bridge_measures_how_fast_sitl_time_runs(vehicle: Vehicle, tmp_path: Path) -> None:
    import socket

    from rqd.sim.realtime import sitl_speed

    b = bridge(vehicle).start()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(2.0)
    try:
        assert b.speed() == (0.0, 0.0)           # before the first frame
        for n in range(1, 101):                  # 100 frames of 1 ms
            s.sendto(packet(outputs(1000, False), count=n, rate=1000), ("127.0.0.1", b.port))
            s.recv(2048)
        sim, wall = b.speed()
        assert sim == pytest.approx(0.099, abs=1e-9) and wall > 0.0
    finally:
        s.close()
        b.stop()
    log = tmp_path / "fakes.log"
    log.write_text("noise\nrqd fakes: SITL ran at 0.345 of real time (10.0 s simulated in "
                   "29.0 s)\n")
    assert sitl_speed(log) == 0.345
    assert sitl_speed(tmp_path / "absent.log") is None


def test_disarmed_nothing_spins_whatever_the_outputs_say(vehicle: Vehicle) -> None:
    b = bridge(vehicle, {"SERVO_BLH_3DMASK": 15.0})
    try:
        for i, p in enumerate((1000, 1100, 1500, 1800, 2000)):
            b.handle(packet(outputs(p, False), count=i))
            assert not b.armed
            assert np.all(b.plant.rotor_speeds() == 0.0)
    finally:
        b.stop()


def test_armed_3d_outputs_stop_at_1500_and_spin_both_ways(vehicle: Vehicle) -> None:
    b = bridge(vehicle, {"SERVO_BLH_3DMASK": 15.0})
    try:
        b.handle(packet(outputs(1500, True), count=1))
        assert b.armed and np.all(b.plant.rotor_speeds() == 0.0)
        n = 2
        for _ in range(200):
            b.handle(packet(outputs(1700, True), count=n))
            n += 1
        assert np.all(b.plant.rotor_speeds() > 100.0)
        for _ in range(600):
            b.handle(packet(outputs(1300, True), count=n))
            n += 1
        assert np.all(b.plant.rotor_speeds() < -100.0)
    finally:
        b.stop()


def test_armed_normal_dshot_reads_1500_as_half_throttle(vehicle: Vehicle) -> None:
    """The issue's disarmed climb, armed: without the 3D mask 1500 us is no stop."""
    b = bridge(vehicle)
    try:
        for i in range(300):
            b.handle(packet(outputs(1500, True), count=i))
        assert np.all(b.plant.rotor_speeds() > 1000.0)
    finally:
        b.stop()


def test_one_motor_output_drives_its_own_rotor(vehicle: Vehicle) -> None:
    b = bridge(vehicle)
    try:
        pwm = outputs(1000, True)
        pwm[0] = 1400          # SERVO1 = Motor1 = back right on BF_X_REV = the paper's rotor 3
        for i in range(100):
            b.handle(packet(pwm, count=i))
        w = b.plant.rotor_speeds()
        assert w[2] > 100.0 and w[0] == w[1] == w[3] == 0.0
    finally:
        b.stop()


# -- config and errors ---------------------------------------------------------------------------
def test_no_binary_names_both_places(tmp_path: Path) -> None:
    with pytest.raises(SitlError, match=r"fakes\.sitl\.binary.*RQD_SITL"):
        resolve_binary(None, env={})
    with pytest.raises(SitlError, match=r"\$RQD_SITL = .*not an executable"):
        resolve_binary(None, env={"RQD_SITL": str(tmp_path / "nope")})
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert resolve_binary(exe, env={"RQD_SITL": "/elsewhere"}) == exe.resolve()


def test_fakes_fc_config_refuses_bad_values(sim_config: Config) -> None:
    data = sim_config.model_dump(mode="json")
    data["fakes"]["fc"] = "px4"
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    assert any("fakes.fc" in str(p) for p in e.value.problems)
    data["fakes"]["fc"] = "sitl"
    data["fakes"]["sitl"]["spedup"] = 3
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    assert any("fakes.sitl.spedup" in str(p) for p in e.value.problems)
    del data["fakes"]["sitl"]["spedup"]
    cfg = parse_config(data)
    assert cfg.fakes.fc == "sitl" and sitl.plant_rate(cfg) == 1000.0
    data["fakes"]["sitl"]["frame_rate"] = 800
    assert sitl.plant_rate(parse_config(data)) == 1600.0
    # ArduCopter refuses to arm with its gyro (= SITL's frame) rate below 1.8 x 400 Hz
    data["fakes"]["sitl"]["frame_rate"] = 400
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    assert any("fakes.sitl.frame_rate" in str(p) for p in e.value.problems)


def test_bad_parameters_fail_before_anything_starts(vehicle: Vehicle, tmp_path: Path) -> None:
    bad = tmp_path / "bad.parm"
    bad.write_text("FRAME_CLASS 1\nFRAME_TYPE 1\n")
    plant = Plant(vehicle, rate=1200.0)
    with pytest.raises(SitlError, match=r"bad.parm.*FRAME_TYPE = 1"):
        SitlFc(plant, Path("/bin/true"), (0.0, 0.0, 0.0, 0.0),
               parm_files=[*sitl.vehicle_parm_files(), bad])


# -- with SITL ------------------------------------------------------------------------------------
def wait_msgs(conn, deadline: float, want, what: str):  # type: ignore[no-untyped-def]
    """Read MAVLink messages until ``want(msg)`` returns a value; fail naming ``what``."""
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.5)
        if m is not None:
            got = want(m)
            if got:
                return got
    pytest.fail(f"SITL: {what} did not happen in time")


def read_params(conn, deadline: float) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Every parameter of the autopilot (PARAM_REQUEST_LIST, then reads of the gaps)."""
    conn.mav.param_request_list_send(1, 1)
    got: dict[int, tuple[str, float]] = {}
    count = None
    quiet_since = time.monotonic()
    while time.monotonic() < deadline:
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is None:
            if count is not None and time.monotonic() - quiet_since > 1.0:
                for i in set(range(count)) - set(got):
                    conn.mav.param_request_read_send(1, 1, b"", i)
                quiet_since = time.monotonic()
            continue
        quiet_since = time.monotonic()
        count = m.param_count
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
        got[m.param_index] = (name.rstrip("\x00"), float(m.param_value))
        if len(got) >= count:
            break
    assert count is not None and len(got) >= count, f"read {len(got)} of {count} parameters"
    return dict(got.values())


@pytest.mark.realtime
@pytest.mark.sitl
def test_sitl_lockstepped_at_rest_converges_and_the_disarmed_vehicle_stays_put_60s(
        sim_config: Config, tmp_path: Path) -> None:
    from pymavlink import mavutil

    binary = sitl_binary()
    plant = Plant(sim_config.vehicle, rate=1200.0)
    plant.place_flat(0.0, 0.0, yaw=0.3)
    p0, q0 = plant.position(), plant.attitude()
    wall0 = time.monotonic()
    fc = SitlFc(plant, binary, (47.397742, 8.545594, 488.0, 0.0), speedup=50.0,
                frame_rate=1200)
    conn = None
    try:
        fc.start()
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{fc.process.ports.mavlink}",
                                          source_system=245, source_component=191)
        prearm = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
        texts: list[str] = []

        def ready(m):  # type: ignore[no-untyped-def]
            if m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            return m.get_type() == "SYS_STATUS" and bool(
                m.onboard_control_sensors_health & prearm)

        # telemetry streams unasked (sitl.parm's MAV1_* rates); the pre-arm checks pass
        wait_msgs(conn, time.monotonic() + 90, ready, f"pre-arm checks passing ({texts[-5:]})")

        def ekf(m):  # type: ignore[no-untyped-def]
            # attitude, horizontal and vertical velocity, absolute horizontal and vertical
            # position: the EKF converged on the plant's data
            return m.get_type() == "EKF_STATUS_REPORT" and (m.flags & 0x37) == 0x37
        wait_msgs(conn, time.monotonic() + 90, ekf, "EKF3 converging")
        # every parameter of the files given to SITL exists in this firmware and took its value
        want = {k: v for k, v in sitl.load_parms(sitl.vehicle_parm_files()).items()
                if not k.startswith(sitl.SITL_ABSENT_PREFIXES)}
        assert fc.params_unknown == []
        have = read_params(conn, time.monotonic() + 60)
        missing = sorted(set(want) - set(have))
        assert not missing, f"not parameters of this SITL: {missing}"
        wrong = {k: (v, have[k]) for k, v in want.items()
                 if not math.isclose(have[k], v, rel_tol=1e-6, abs_tol=1e-6)}
        assert not wrong, f"values that did not take (file, SITL): {wrong}"
        # the vehicle has not moved since boot, and stays so to 60 s of simulated time
        moved = 0.0
        while True:
            assert fc.error is None, fc.error
            moved = max(moved, float(np.max(np.abs(plant.position() - p0))))
            if fc.bridge.sim_t >= 60.0:
                break
            conn.recv_match(blocking=True, timeout=0.2)   # keep the socket drained
        assert moved == 0.0
        hb = wait_msgs(conn, time.monotonic() + 10,
                       lambda m: m if m.get_type() == "HEARTBEAT" and m.type != 6 else None,
                       "a heartbeat")
        assert not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        b = fc.bridge
        # lock-stepped: one plant step per frame, frames = simulated time x frame rate
        assert b.frames == pytest.approx(b.sim_t * 1200, abs=2)
        assert plant.t == pytest.approx(b.sim_t, abs=1e-6)
        assert b.bad_packets == 0
        assert not b.armed and np.all(plant.rotor_speeds() == 0.0)
        assert np.allclose(plant.position(), p0, atol=1e-9)
        assert np.allclose(plant.attitude(), q0, atol=1e-9)
        wall = time.monotonic() - wall0
        print(f"\nSITL: {b.sim_t:.1f} s simulated in {wall:.1f} s wall "
              f"({b.sim_t / wall:.1f}x real time), {b.frames} frames, {b.resent} resent")
    finally:
        if conn is not None:
            conn.close()
        fc.close()
    assert not fc.process.running()


@pytest.fixture
def sitl_fakes(tmp_path: Path):  # type: ignore[no-untyped-def]
    """``rqd fakes --fc sitl`` as a process; yields its endpoint line; killed afterwards."""
    sitl_binary()
    cfg = tmp_path / "sitl.toml"
    cfg.write_text('include = ["sim.toml"]\n[fakes]\nfc = "sitl"\nfc_port = 0\n'
                   'servo_port = 0\n[fakes.sitl]\nspeedup = 4.0\n'
                   f'workdir = "{tmp_path / "sitl"}"\n'
                   '[zenoh]\nlisten = []\nconnect = []\n')
    load_config(cfg)
    log = open(tmp_path / "fakes.log", "wb")  # noqa: SIM115
    # a scenario that starts lying flat (the default start is upright: "Arm: Leaning")
    proc = subprocess.Popen([sys.executable, "-m", "rqd", "fakes", "--config", str(cfg),
                             "--scenario", "hybrid"],
                            stdout=subprocess.PIPE, stderr=log, start_new_session=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().decode()
        if not line.startswith("{"):
            proc.wait(10)
            pytest.fail(f"rqd fakes --fc sitl did not start: {line!r}; "
                        f"{(tmp_path / 'fakes.log').read_text()[-2000:]}")
        yield json.loads(line)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        log.close()
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == 0, (tmp_path / "fakes.log").read_text()[-2000:]


@pytest.mark.realtime
@pytest.mark.sitl
@pytest.mark.slow
async def test_an_unmodified_mavsdk_client_flies_the_rqd_fakes_sitl_stack(
        sitl_fakes: dict[str, object]) -> None:
    """Arm, take off to 1 m, hold, land and disarm: MAVSDK as it comes, asking for nothing."""
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    url = str(sitl_fakes["fc"])
    assert url.startswith("tcpout://127.0.0.1:")
    wall0 = time.monotonic()
    async with Mavsdk(Configuration.create_manual(245, 190, False)) as m:
        await m.add_any_connection(url)
        system = await m.first_autopilot(10.0)
        assert system is not None
        action, tel = ActionAsync(system), TelemetryAsync(system)

        async def armable() -> None:
            async for h in tel.subscribe_health():
                if h.is_armable and h.is_global_position_ok and h.is_home_position_ok:
                    return

        await asyncio.wait_for(armable(), 60.0)
        t_armable = time.monotonic() - wall0

        async def altitude() -> float:
            async for pv in tel.subscribe_position_velocity_ned():
                return -float(pv.position.down_m)
            return math.nan

        assert abs(await asyncio.wait_for(altitude(), 5.0)) < 0.1
        await action.set_takeoff_altitude(1.0)
        await action.arm()
        await action.takeoff()
        t0 = time.monotonic()
        alt = 0.0
        while time.monotonic() - t0 < 20.0:
            alt = await asyncio.wait_for(altitude(), 5.0)
            if abs(alt - 1.0) < 0.1:
                break
        assert abs(alt - 1.0) < 0.1, f"climbed to {alt:.2f} m, not 1 m"
        held = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            held.append(await asyncio.wait_for(altitude(), 5.0))
        assert len(held) > 10 and max(abs(a - 1.0) for a in held) < 0.15, held
        assert await tel.in_air()
        await action.land()

        async def disarmed() -> None:
            async for armed in tel.subscribe_armed():
                if not armed:
                    return

        await asyncio.wait_for(disarmed(), 30.0)

        async def on_ground() -> None:
            async for st_ in tel.subscribe_landed_state():
                if st_ == LandedState.ON_GROUND:
                    return

        await asyncio.wait_for(on_ground(), 10.0)
        # the EKF's height (baro and GPS, no truth here): back near the ground
        assert abs(await asyncio.wait_for(altitude(), 5.0)) < 0.3
    print(f"\nMAVSDK flight on SITL: armable after {t_armable:.1f} s, whole flight "
          f"{time.monotonic() - wall0:.1f} s wall")



def test_rqd_fakes_without_a_sitl_binary_names_both_places(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "RQD_SITL"}
    r = subprocess.run([sys.executable, "-m", "rqd", "fakes", "--fc", "sitl"], env=env,
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2
    assert "fakes.sitl.binary" in r.stderr and "RQD_SITL" in r.stderr
    assert r.stdout == ""


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)
        time.sleep(0.05)
    return False


@pytest.mark.realtime
@pytest.mark.sitl
def test_sitl_dies_with_a_sigkilled_rqd_fakes(tmp_path: Path) -> None:
    """No SITL left behind: a SIGKILL of ``rqd fakes`` takes SITL with it (PDEATHSIG)."""
    sitl_binary()
    cfg = tmp_path / "sitl.toml"
    cfg.write_text('include = ["sim.toml"]\n[fakes]\nfc = "sitl"\nfc_port = 0\n'
                   'servo_port = 0\n[zenoh]\nlisten = []\nconnect = []\n')
    proc = subprocess.Popen([sys.executable, "-m", "rqd", "fakes", "--config", str(cfg)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    pid = None
    try:
        assert proc.stdout is not None
        line = json.loads(proc.stdout.readline())
        pid = int(line["sitl"]["pid"])
        os.kill(pid, 0)                       # it runs
        proc.kill()
        proc.wait(5)
        assert _gone(pid, 5.0), "SITL outlived rqd fakes"
        workdir = Path(line["sitl"]["workdir"])
        assert workdir.exists()               # a SIGKILLed run cannot clean up ...
        assert workdir in sitl.remove_stale_workdirs(workdir.parent)   # ... the next one does
        assert not workdir.exists()
    finally:
        for p in (proc.pid, pid):
            if p is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(5)
        if proc.stdout is not None:
            proc.stdout.close()


def test_rqd_sim_with_sitl_refuses_what_it_cannot_do(capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    from rqd.cli import main

    assert main(["sim", "--fc", "sitl", "--fast", "--quiet", "--out", str(tmp_path)]) == 2
    assert "--fc sitl runs in real time" in capsys.readouterr().err
    assert main(["sim", "--fc", "sitl", "--vehicles", "2", "--quiet",
                 "--out", str(tmp_path)]) == 2
    assert "not --fc sitl" in capsys.readouterr().err


def test_the_run_config_of_a_sitl_sim_points_the_daemon_at_sitls_tcp_port(
        sim_config: Config, tmp_path: Path) -> None:
    from rqd.cli.fakes import with_fc
    from rqd.sim.realtime import write_run_config

    cfg = with_fc(sim_config, "sitl", 1.0)
    run = load_config(write_run_config(cfg, tmp_path, 14600, 14601, 14602))
    assert run.links.fc.url == "tcpout://127.0.0.1:14600"
    assert run.fakes.fc == "sitl" and run.fakes.fc_port == 14600
    assert load_config(write_run_config(sim_config, tmp_path, 14600, 14601, 14602)
                       ).links.fc.url == "udpout://127.0.0.1:14600"


def test_the_rc_pilot_flies_sitl_over_its_second_serial_port_as_its_gcs(
        sim_config: Config) -> None:
    from rqd.sim.realtime import pilot_link

    fake_gcs = int(sim_config.fakes.fc_params.get("MAV_GCS_SYSID", 255))
    assert pilot_link(sim_config, 14555) == ("udpout:127.0.0.1:14555", fake_gcs)
    data = sim_config.model_dump(mode="json")
    data["fakes"]["fc"] = "sitl"
    url, sysid = pilot_link(parse_config(data), 40000)
    # SERIAL1 (tcp:2) and the MAV_GCS_SYSID SITL boots with: ArduCopter takes MANUAL_CONTROL
    # only from its GCS's system id
    gcs = sitl.load_parms(sitl.vehicle_parm_files())["MAV_GCS_SYSID"]
    assert (url, sysid) == ("tcp:127.0.0.1:40002", int(gcs))
