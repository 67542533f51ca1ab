"""Rotor calibration (rqd calibrate rotor) on DataFlash logs the fake flight controller writes."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav
from support.fakeplant_stub import make_plant
from support.fault_harness import GPS_FC_PARAMS

from rqd.calibrate import CalibrationError, calibrate_rotors, throttle_from_pwm
from rqd.cli import calibrate as cli_calibrate
from rqd.config import Config, load_config, parse_config
from rqd.controllers.dshot import speed_from_dshot
from rqd.drivers.fake.dataflash import DataFlashWriter
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.fc_link import FastRunner, InProcessLink
from rqd.drivers.pwm import dshot_from_pwm, pwm_from_dshot

# the "true" vehicle the fake flies: coefficients unlike the defaults, p3 not zero
TRUE_P = (-2.6e-4, 2.05, 120.0)
TRUE_KF = 7.4e-7


def main(argv: list[str]) -> int:
    """``rqd ARGV`` with the calibrate sub-command (registered here until rqd.cli lists it)."""
    import argparse

    p = argparse.ArgumentParser(prog="rqd")
    cli_calibrate.register(p.add_subparsers(dest="command"))
    args = p.parse_args(argv)
    return int(args.func(args))


def true_config(tmp_path: Path) -> tuple[Config, Path]:
    base = load_config("configs/sim.toml").model_dump(mode="json")
    base["vehicle"]["dshot"].update(p1=TRUE_P[0], p2=TRUE_P[1], p3=TRUE_P[2])
    base["vehicle"]["rotor"]["k_f"] = TRUE_KF
    base["fakes"]["fc_params"].update(GPS_FC_PARAMS)  # flown without rqd's mocap path
    cfg = parse_config(base)
    path = tmp_path / "true.toml"
    path.write_text("include = [\"sim.toml\"]\n[vehicle.dshot]\n"
                    f"p1 = {TRUE_P[0]}\np2 = {TRUE_P[1]}\np3 = {TRUE_P[2]}\n"
                    f"[vehicle.rotor]\nk_f = {TRUE_KF}\n")
    return cfg, path


def fly_calibration(cfg: Config, log_path: Path) -> None:
    """On the ground: a DO_SET_ACTUATOR sweep of all four rotors, diagonal pairs equal (no
    roll or pitch moment, so the vehicle stays flat) and the two pairs crossing so the sum of
    thrusts stays below the weight; then a GUIDED take-off, 4 s of hover and a landing."""
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant, log=DataFlashWriter(log_path))
    link = InProcessLink(fc)
    run = FastRunner(plant, fc, [link])

    def cmd(c: int, *p: float) -> int:
        ps = [*p, *([0.0] * (7 - len(p)))]
        link.send_to_fc(mav.MAVLink_command_long_message(1, 1, c, 0, *ps), plant.t)
        acks = [m for m in link.receive() if m.get_type() == "COMMAND_ACK"]
        return int(acks[-1].result)

    assert cmd(400, 1) == 0
    levels = np.linspace(0.05, 0.85, 16)
    n = levels.size
    for k in range(n):
        a, b = levels[k], levels[n - 1 - k]
        v = [a, b, a, b]  # rotors 1 and 3, 2 and 4 sit diagonally opposite
        for _ in range(20):  # 0.4 s per level, commands at 50 Hz
            assert cmd(187, *v, 0, 0, 0) == 0
            run.run_for(0.02)
        assert plant.on_ground()
    assert abs(plant.position()[2] - fc.origin_enu[2]) < 0.01  # still lying flat
    run.run_for(0.5)
    assert cmd(176, 1, 4) == 0
    assert cmd(22, 0, 0, 0, 0, 0, 0, 1.0) == 0
    run.run_for(7.0)
    assert cmd(21) == 0
    run.run_for(5.0, until=lambda: not fc.armed)
    assert not fc.armed
    fc.close()


@pytest.fixture(scope="module")
def cal_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Config, Path, Path]:
    d = tmp_path_factory.mktemp("cal")
    cfg, cfg_path = true_config(d)
    log = d / "cal.bin"
    fly_calibration(cfg, log)
    return cfg, cfg_path, log


def test_recovers_known_coefficients(cal_log: tuple[Config, Path, Path]) -> None:
    cfg, _, log = cal_log
    res = calibrate_rotors(log, load_config("configs/sim.toml").vehicle)
    for got, want in zip((res.p1, res.p2, res.p3), TRUE_P, strict=True):
        assert got == pytest.approx(want, rel=0.02)
    assert res.k_f is not None
    assert res.k_f == pytest.approx(TRUE_KF, rel=0.02)
    assert res.r_squared > 0.999
    assert res.ground_only  # the sweep on the ground covers the range; flight data is biased
    assert all(n > 50 for n in res.samples_per_rotor)
    assert res.samples <= res.samples_total
    # the fit predicts the true curve within 1 % over the swept range
    u = np.linspace(*res.throttle_range, 50)
    true_w = speed_from_dshot(cfg.vehicle.dshot, u)
    assert np.max(np.abs(res.p1 * u**2 + res.p2 * u + res.p3 - true_w) / true_w) < 0.01


def test_cli_prints_section_and_residuals(cal_log: tuple[Config, Path, Path],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    _, cfg_path, log = cal_log
    assert main(["calibrate", "rotor", "--log", str(log), "--config", str(cfg_path)]) == 0
    out = capsys.readouterr().out
    assert "[vehicle.dshot]" in out and "[vehicle.rotor]" in out
    assert "R^2" in out and "RMS" in out
    # the printed section is valid config that reproduces the fit
    section = out.split("# fit:")[0].split("\n", 1)[1]
    doc = f'include = ["sim.toml"]\n{section}'
    p = cfg_path.parent / "calibrated.toml"
    p.write_text(doc)
    got = load_config(p).vehicle.dshot
    assert got.p2 == pytest.approx(TRUE_P[1], rel=0.02)


def test_cli_json(cal_log: tuple[Config, Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    _, cfg_path, log = cal_log
    assert main(["calibrate", "rotor", "--log", str(log), "--config", str(cfg_path),
                 "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["ok"] and d["dshot"]["p3"] == pytest.approx(TRUE_P[2], rel=0.02)
    assert d["samples"] > 0 and 0.999 < d["r_squared"] <= 1.0


def test_not_dataflash(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "x.bin"
    p.write_bytes(b"hello, this is not a log" * 100)
    with pytest.raises(CalibrationError, match="not a DataFlash"):
        calibrate_rotors(p, load_config("configs/sim.toml").vehicle)
    assert main(["calibrate", "rotor", "--log", str(p)]) == 1
    assert "not a DataFlash" in capsys.readouterr().err
    assert main(["calibrate", "rotor", "--log", str(tmp_path / "missing.bin")]) == 1
    assert "file not found" in capsys.readouterr().err


def test_log_without_esc(tmp_path: Path) -> None:
    p = tmp_path / "noesc.bin"
    with DataFlashWriter(p) as w:
        for i in range(100):
            w.write("RCOU", i * 20000, *([1500] * 14))
    with pytest.raises(CalibrationError, match="no ESC"):
        calibrate_rotors(p, load_config("configs/sim.toml").vehicle)


def test_log_with_rotors_stopped(tmp_path: Path) -> None:
    p = tmp_path / "idle.bin"
    with DataFlashWriter(p) as w:
        for i in range(100):
            w.write("RCOU", i * 20000, *([1000] * 14))
            for k in range(4):
                w.write("ESC", i * 20000, k, 0.0, 0.0, 16.0, 0.0, 30.0, 0.0, 30.0, 0)
    with pytest.raises(CalibrationError, match="no steady forward-spinning"):
        calibrate_rotors(p, load_config("configs/sim.toml").vehicle)


def test_truncated_and_damaged_logs_give_clear_errors(cal_log: tuple[Config, Path, Path],
                                                      tmp_path: Path) -> None:
    _, _, log = cal_log
    data = log.read_bytes()
    vehicle = load_config("configs/sim.toml").vehicle
    short = tmp_path / "short.bin"
    short.write_bytes(data[:2000])  # formats and parameters only
    with pytest.raises(CalibrationError):
        calibrate_rotors(short, vehicle)
    rng = np.random.default_rng(3)
    bad = bytearray(data)
    for i in rng.integers(0, len(bad), 200):
        bad[i] = int(rng.integers(0, 256))
    damaged = tmp_path / "damaged.bin"
    damaged.write_bytes(bytes(bad))
    try:
        res = calibrate_rotors(damaged, vehicle)
    except CalibrationError:
        return
    assert math.isfinite(res.p2)


@given(st.integers(0, 2100), st.booleans())
def test_pwm_dshot_round_trip(d: int, rev: bool) -> None:
    pwm = int(pwm_from_dshot(d, rev))
    back = int(dshot_from_pwm(pwm, rev))
    if d < 48:
        assert back == 0
    else:
        # one PWM step is two DShot steps (ArduPilot reaches neither 48 nor 1048 in 3D)
        assert abs(back - min(d, 2047)) <= 2
        if rev:
            band = (1048, 2047) if d >= 1048 else (48, 1047)
            assert band[0] <= back <= band[1]


def test_ardupilot_normal_mapping() -> None:
    # protocols.md: 0 if pwm <= 1000 else min(2 (pwm - 1000), 1999) + 48
    assert list(dshot_from_pwm([900, 1000, 1001, 1500, 2000, 2100])) == [0, 0, 50, 1048, 2047,
                                                                         2047]
    # 3D outputs (the rule of drivers/rotors.py): above 1500 the low band, below the high one
    assert list(dshot_from_pwm([1500, 1501, 2000, 1499, 1000], True)) == [0, 50, 1047, 1049,
                                                                          2047]


def test_throttle_from_pwm_reverse_band() -> None:
    cfg = load_config("configs/sim.toml").vehicle.dshot.model_copy(
        update={"forward_band": "high"})
    u, rev = throttle_from_pwm(cfg, [1250, 1750, 1500], True)  # forward below 1500
    assert not rev[0] and rev[1] and not rev[2]
    assert u[0] == pytest.approx(u[1], abs=3) and u[2] == 0
    assert struct.calcsize("<H") == 2
