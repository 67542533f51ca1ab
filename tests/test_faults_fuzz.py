"""Issue 9, item 8: bad input gives a clear error, never a crash. Hypothesis over config files
(random TOML values for random keys: always a ConfigError naming the key) and DataFlash logs
into ``rqd calibrate rotor --log`` (truncated and corrupted: exit 1 with a message).

The other decoders' fuzz tests, referenced rather than repeated:
- MAVLink into the fake FC: tests/test_fake_fc.py::test_random_bytes_never_crash,
  ::test_corrupted_valid_packets_never_crash, ::test_udp_garbage_then_service_continues;
  into rqd's FC driver (MAVSDK) from the FC's address: tests/test_faults_daemon.py
  ::test_mavlink_garbage_into_rqd_fc_driver; corrupted bytes on the live link:
  ::test_corrupted_mavlink_bytes_are_survived.
- CAN frames into the decoders: tests/test_rmdx.py::test_fuzz_decoders_only_raise_codec_errors,
  ::test_fuzz_reply_payloads, tests/test_odrive.py::test_fuzz_decoders_only_raise_codec_errors;
  into the fake servo: tests/test_fake_servo.py::test_fuzz_handle_never_raises. Added here:
  random frames through rqd's in-process servo adapter (the driver's backend) while it runs.
- Zenoh command payloads against a live daemon: tests/test_faults_daemon.py.
- Request parsing alone: tests/test_requests.py.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.cli import main as rqd_main
from rqd.config import Config, ConfigError, load_config
from rqd.drivers.fake.dataflash import DataFlashWriter
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.fc_link import FastRunner, InProcessLink
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.inproc import InProcessServo

EXAMPLES = int(os.environ.get("RQD_FUZZ_EXAMPLES", "0")) or None
"""Set RQD_FUZZ_EXAMPLES (e.g. 100000) for a long fuzz pass; CI runs the default."""


def _n(default: int) -> int:
    return EXAMPLES or default


# --- config files -----------------------------------------------------------------------------


def _leaves(d: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    if isinstance(d, dict) and d:
        out: list[tuple[str, ...]] = []
        for k, v in d.items():
            out += _leaves(v, (*prefix, str(k)))
        return out
    return [prefix]


_SIM = load_config(Path(__file__).resolve().parent.parent / "configs" / "sim.toml")
LEAVES = [p for p in _leaves(_SIM.model_dump(mode="json", exclude_none=True)) if len(p) >= 2]


def _tstr(s: str) -> str:
    """A TOML basic string (JSON's escapes are TOML's, but not surrogate pairs nor DEL)."""
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007F")


def _toml(v: Any) -> str:
    """A TOML literal for a JSON-ish value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _tstr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_tstr(k)} = {_toml(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


SCALARS = (st.booleans() | st.integers(min_value=-(2**63), max_value=2**63 - 1)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.text(alphabet=st.characters(codec="utf-8"), max_size=30))
VALUES = st.recursive(SCALARS, lambda c: st.lists(c, max_size=4)
                      | st.dictionaries(st.text("abcxyz_", min_size=1, max_size=6), c,
                                        max_size=3), max_leaves=8)


def _write(tmp: Path, path: tuple[str, ...], value: Any) -> Path:
    head = ".".join(p if p.replace("_", "").isalnum() and p.isascii() else _tstr(p)
                    for p in path[:-1])
    key = _tstr(path[-1])
    f = tmp / "fuzz.toml"
    f.write_text(f'include = ["sim.toml"]\n\n[{head}]\n{key} = {_toml(value)}\n',
                 encoding="utf-8")
    return f


def _check(f: Path, dotted: str) -> None:
    try:
        load_config(f)
    except ConfigError as e:
        assert e.problems, "a ConfigError with no problem listed"
        paths = [p.path for p in e.problems]
        assert any(p and (dotted.startswith(p) or p.startswith(dotted)) for p in paths), \
            f"{dotted}: the error names {paths}: {e}"
        assert all(p.message for p in e.problems)
    # any other exception fails the test


@settings(max_examples=_n(300), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(LEAVES), value=VALUES)
def test_random_values_for_known_keys(tmp_path: Path, path: tuple[str, ...],
                                      value: Any) -> None:
    _check(_write(tmp_path, path, value), ".".join(path))


@settings(max_examples=_n(100), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(LEAVES), extra=st.text("abcdefghij_", min_size=1, max_size=8),
       value=SCALARS)
def test_unknown_keys_are_named(tmp_path: Path, path: tuple[str, ...], extra: str,
                                value: Any) -> None:
    parent = path[:-1]
    if parent[-1] in ("fc_params",):
        return  # a free-form table of the fake FC's parameters (checked by the fake)
    dotted = ".".join((*parent, extra))
    if dotted in {".".join(p) for p in LEAVES}:
        return
    _check(_write(tmp_path, (*parent, extra), value), dotted)


@settings(max_examples=_n(100), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(max_size=200))
def test_random_text_is_a_config_error(tmp_path: Path, text: str) -> None:
    f = tmp_path / "junk.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError):
        load_config(f)


# --- DataFlash logs into the calibration ------------------------------------------------------


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A short real log: armed flat, a few motor-output levels (RCOU + ESC), disarmed."""
    cfg = _SIM
    path = tmp_path_factory.mktemp("df") / "small.bin"
    plant = Plant(cfg.vehicle, rate=cfg.fakes.plant_rate, seed=1)
    plant.place_flat()
    fc = FakeFC(cfg, plant, log=DataFlashWriter(path))
    link = InProcessLink(fc)
    run = FastRunner(plant, fc, [link])

    def cmd(c: int, *p: float) -> None:
        ps = [*p, *([0.0] * (7 - len(p)))]
        link.send_to_fc(mav.MAVLink_command_long_message(1, 1, c, 0, *ps), plant.t)
        link.receive()

    cmd(400, 1)
    for lvl in (0.1, 0.25, 0.4, 0.25):
        for _ in range(20):
            cmd(187, lvl, 0.5 - lvl, lvl, 0.5 - lvl, 0, 0, 0)
            run.run_for(0.02)
    cmd(400, 0)
    run.run_for(0.2)
    fc.close()
    data = path.read_bytes()
    assert len(data) > 5000
    return data


def _calibrate(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    capsys.readouterr()
    rc = rqd_main(["calibrate", "rotor", "--log", str(path)])
    return rc, capsys.readouterr().err


def test_the_small_log_calibrates_or_says_why(small_log: bytes, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The unmodified log is accepted by the reader (the fit may still refuse it as too
    short, with a message): the fuzz below starts from a log the reader understands."""
    f = tmp_path / "ok.bin"
    f.write_bytes(small_log)
    rc, err = _calibrate(f, capsys)
    assert rc == 0 or (rc == 1 and "rqd calibrate rotor:" in err and "DataFlash" not in err)


@settings(max_examples=_n(60), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), edits=st.lists(st.tuples(st.floats(0.0, 1.0),
                                                          st.integers(0, 255)), max_size=40))
def test_truncated_and_corrupted_logs_exit_1_with_a_message(
        small_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str], cut: float,
        edits: list[tuple[float, int]]) -> None:
    data = bytearray(small_log[:int(cut * len(small_log))])
    for where, val in edits:
        if data:
            data[int(where * (len(data) - 1))] = val
    f = tmp_path / "bad.bin"
    f.write_bytes(bytes(data))
    rc, err = _calibrate(f, capsys)
    assert rc in (0, 1), (rc, err)
    if rc == 1:
        assert err.startswith("rqd calibrate rotor:") and len(err.strip()) > 25, err
        assert "Traceback" not in err


@pytest.mark.parametrize("content", [b"", b"\xa3\x95", b"\x00" * 1000, b"not a log at all\n",
                                     bytes(range(256)) * 40])
def test_non_logs_exit_1_with_a_message(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        content: bytes) -> None:
    f = tmp_path / "x.bin"
    f.write_bytes(content)
    rc, err = _calibrate(f, capsys)
    assert rc == 1 and err.startswith("rqd calibrate rotor:"), (rc, err)


def test_missing_log_exits_1_with_a_message(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _calibrate(tmp_path / "nope.bin", capsys)
    assert rc == 1 and "nope.bin" in err


# --- CAN frames through rqd's servo adapter ---------------------------------------------------


class _Noisy:
    """A fake motor whose replies are interleaved with hypothesis' frames."""

    def __init__(self, motor: FakeRmdx) -> None:
        self.motor = motor
        self.extra: list[tuple[int, bytes]] = []

    def handle(self, can_id: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = [*self.extra, *self.motor.handle(can_id, data, now)]
        self.extra = []
        return out

    def tick(self, now: float) -> list[tuple[int, bytes]]:
        return list(self.motor.tick(now))


@settings(max_examples=_n(200), deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=20))
def test_random_frames_into_the_servo_adapter(frames: list[tuple[int, bytes]]) -> None:
    cfg: Config = _SIM
    plant = Plant(cfg.vehicle, rate=cfg.fakes.plant_rate, seed=1)
    plant.place_upright()
    dev = _Noisy(FakeRmdx(cfg.links.servo.motor_id, cfg.vehicle.wheel, plant))
    servo = InProcessServo(cfg, dev)
    t = 0.0
    for cid, data in frames:
        dev.extra.append((cid, data))
        servo.apply("hold", 0.0, t)
        servo.tick(t)
        t += 0.01
    # the adapter's view stays physical: a speed within what the motor can do, or none yet
    w = servo.sample(t)
    if w is not None:
        assert math.isfinite(w.omega) and abs(w.omega) < 1e4
    assert servo.health(t).state in ("ok", "connecting", "lost")
