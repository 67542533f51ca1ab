"""Issue 9, item 8: bad input gives a clear error, never a crash. Hypothesis harnesses, one
per decoder the issue lists:

- config files: random TOML values for random keys (always a ConfigError naming the key),
  unknown keys, random text;
- DataFlash logs into ``rqd calibrate rotor --log`` (truncated and corrupted: exit 1 with a
  message);
- Zenoh command payloads: random bytes, broken JSON, wrong types, NaN and inf, huge numbers,
  huge payloads, unknown verbs, unicode into the daemon's request parser (a RequestError with a
  code and a message, or a valid request);
- CAN frames into both servo decoders (RMD-X and ODrive: only their codec errors) and through
  rqd's in-process servo adapter while it runs;
- MAVLink bytes into the FC link: valid, mutated and random frames into the fake FC (its codec
  and its message handler), into rqd's signing hop (nothing forged passes), and the FC
  driver's decoders of MAVSDK's JSON (only ValueError).

Every harness takes its example count from ``RQD_FUZZ_EXAMPLES`` (e.g. 100000 for a long
pass, see ``make fuzz``); CI runs the short defaults. Elsewhere, referenced rather than
repeated: MAVLink garbage into the live FC driver (tests/test_faults_daemon.py
::test_mavlink_garbage_into_rqd_fc_driver, ::test_corrupted_mavlink_bytes_are_survived),
Zenoh command payloads against a live daemon (tests/test_faults_daemon.py), the fake servo
(tests/test_fake_servo.py::test_fuzz_handle_never_raises).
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
from rqd.core.requests import VERBS, ErrorCode, RequestError, parse_request
from rqd.drivers import fc as fcd
from rqd.drivers import odrive, rmdx
from rqd.drivers.fake.dataflash import DataFlashWriter
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.fc_link import Codec, FastRunner, InProcessLink
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.drivers.mavlink_signing import Signing, SigningHop, strip_signature
from rqd.sim.inproc import InProcessServo

pytestmark = pytest.mark.fuzz

EXAMPLES = int(os.environ.get("RQD_FUZZ_EXAMPLES", "0")) or None
"""Set RQD_FUZZ_EXAMPLES (e.g. 100000) for a long fuzz pass; CI runs the default."""
FUZZ_SETTINGS: dict[str, Any] = {"deadline": None, **({"database": None} if EXAMPLES else {})}
"""No per-example deadline (a shared machine); a long pass keeps no example database."""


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


# --- Zenoh command payloads into the daemon's request parser --------------------------------

_NUMS = st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1e308",
                         "123456789012345678901234567890", "-0", "0.1e-400", "true", "null",
                         '"1"', "[]", "{}"])
_JSON_TEXT = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True)
    | st.text(alphabet=st.characters(codec="utf-8"), max_size=12),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(
        st.sampled_from(["to", "x", "y", "z", "speed", "altitude", "path", "kind", "force",
                         "radius", "points", "vx", "\u202e", "x" * 40]) | st.text(max_size=6),
        c, max_size=4), max_leaves=8).map(lambda v: json.dumps(v, allow_nan=True))


def _templated(key: str, lit: str) -> bytes:
    return f'{{"{key}": {lit}, "y": 0, "z": 1}}'.encode()


PAYLOADS = st.one_of(
    st.binary(max_size=200),
    _JSON_TEXT.map(str.encode),
    _JSON_TEXT.map(lambda t: t[: len(t) // 2].encode()),  # truncated JSON
    st.builds(_templated, st.sampled_from(["x", "to", "speed", "altitude", "path"]), _NUMS),
    st.integers(1, 5000).map(lambda n: b"[" * n + b"]" * n),  # deep nesting
    st.integers(60_000, 70_000).map(lambda n: b" " * n + b"{}"),  # around the size limit
    st.text(alphabet=st.characters(codec="utf-8"), max_size=40).map(
        lambda t: json.dumps({"to": t, "kind": t}).encode()))


@settings(max_examples=_n(400), **FUZZ_SETTINGS)
@given(verb=st.sampled_from([*VERBS, "", "ARM", "arm ", "\u0430rm", "cmd/arm", "x" * 300]),
       payload=PAYLOADS)
def test_zenoh_command_payloads_get_a_coded_refusal_or_a_request(verb: str,
                                                                 payload: bytes) -> None:
    try:
        req = parse_request(verb, payload, speed_max=_SIM.controllers.mpc.speed_max)
    except RequestError as e:
        assert e.code in ErrorCode and e.message
        body = e.reply().to_json()
        json.dumps(body, allow_nan=False)  # the refusal itself is strict JSON
        assert body["ok"] is False and body["error"]["code"] == e.code.value
    else:
        assert req.verb == verb
        for v in req.model_dump().values():  # an accepted request carries finite numbers
            if isinstance(v, float):
                assert math.isfinite(v), (verb, payload, v)


# --- CAN frames into both servo decoders ------------------------------------------------------

@settings(max_examples=_n(400), **FUZZ_SETTINGS)
@given(node=st.integers(0, 40), can_id=st.integers(0, 0x7FF), data=st.binary(max_size=12))
def test_can_frames_into_both_servo_decoders(node: int, can_id: int, data: bytes) -> None:
    for name, fn, err in (("rmdx.decode_reply", rmdx.decode_reply, rmdx.RmdxError),
                          ("rmdx.decode_request", rmdx.decode_request, rmdx.RmdxError),
                          ("odrive.decode", odrive.decode, odrive.OdriveError),
                          ("odrive.decode_command", odrive.decode_command, odrive.OdriveError)):
        try:
            out = fn(max(node, 1), can_id, data)
        except err as e:
            assert str(e), name
        except Exception as e:
            raise AssertionError(f"{name}({node}, {can_id:#x}, {data.hex()}) raised {e!r}") from e
        else:
            assert out is not None, name


# --- MAVLink bytes into the FC link -----------------------------------------------------------

_F = st.floats(allow_nan=True, allow_infinity=True, width=32)
_U8, _U16 = st.integers(0, 255), st.integers(0, 65535)
_MSGS = st.one_of(
    st.builds(mav.MAVLink_heartbeat_message, _U8, _U8, _U8, st.integers(0, 2**32 - 1), _U8,
              _U8),
    st.builds(mav.MAVLink_command_long_message, st.just(1), st.sampled_from([0, 1]),
              st.sampled_from([11, 17, 20, 21, 22, 176, 183, 187, 400, 511, 512, 520, 0,
                               65535]), _U8, _F, _F, _F, _F, _F, _F, _F),
    st.builds(mav.MAVLink_set_position_target_local_ned_message, st.integers(0, 2**32 - 1),
              st.just(1), st.just(1), _U8, _U16, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F, _F),
    st.builds(mav.MAVLink_manual_control_message, st.just(1), st.integers(-32768, 32767),
              st.integers(-32768, 32767), st.integers(-32768, 32767),
              st.integers(-32768, 32767), _U16),
    st.builds(mav.MAVLink_param_set_message, st.just(1), st.just(1),
              st.binary(max_size=16), _F, _U8),
    st.builds(mav.MAVLink_param_request_read_message, st.just(1), st.just(1),
              st.binary(max_size=16), st.integers(-32768, 32767)),
    st.builds(mav.MAVLink_set_mode_message, st.just(1), _U8, st.integers(0, 2**32 - 1)),
    st.builds(mav.MAVLink_request_data_stream_message, st.just(1), st.just(1), _U8, _U16, _U8),
    st.builds(mav.MAVLink_vision_position_estimate_message, st.integers(0, 2**64 - 1), _F, _F,
              _F, _F, _F, _F))

_FC_FUZZ: dict[str, Any] = {}


def _fuzz_fc() -> tuple[FakeFC, Plant]:
    """One fake FC for several examples (``RQD_FUZZ_FC_REUSE``, default 200; 1 makes every
    example start from a fresh FC, which shrinks best), so sequences of messages are fuzzed."""
    n = _FC_FUZZ.get("n", 0) + 1
    if "fc" not in _FC_FUZZ or n > int(os.environ.get("RQD_FUZZ_FC_REUSE", "200")):
        plant = Plant(_SIM.vehicle, rate=_SIM.fakes.plant_rate, seed=3)
        plant.place_flat()
        _FC_FUZZ.update(plant=plant, fc=FakeFC(_SIM, plant))
        n = 1
    _FC_FUZZ["n"] = n
    return _FC_FUZZ["fc"], _FC_FUZZ["plant"]


@settings(max_examples=_n(200), **FUZZ_SETTINGS)
@given(msgs=st.lists(_MSGS, min_size=1, max_size=4),
       edits=st.lists(st.tuples(st.integers(0, 3), st.integers(0, 300), _U8), max_size=4),
       noise=st.binary(max_size=40))
def test_mavlink_into_the_fake_fc(msgs: list[Any], edits: list[tuple[int, int, int]],
                                  noise: bytes) -> None:
    fc, plant = _fuzz_fc()
    packer = mav.MAVLink(None, srcSystem=245, srcComponent=191)
    frames = []
    for m in msgs:
        try:
            frames.append(bytearray(m.pack(packer)))
        except Exception:  # pymavlink refuses some values (e.g. out of a field's range)
            continue
    for which, pos, val in edits:
        if frames:
            f = frames[which % len(frames)]
            f[pos % len(f)] = val
    codec = Codec()
    t = plant.t
    for m in codec.decode("fuzz", noise + b"".join(bytes(f) for f in frames)):
        for out in fc.handle(m, t, src=(245, 191)):
            out.pack(packer)  # what the FC answers can be sent
    for out in fc.tick(t):
        out.pack(packer)
    plant.step(1.0 / _SIM.fakes.plant_rate)


_FUZZ_KEY = bytes(range(32))


@settings(max_examples=_n(200), **FUZZ_SETTINGS)
@given(msgs=st.lists(_MSGS, min_size=1, max_size=3),
       edits=st.lists(st.tuples(st.integers(0, 2), st.integers(0, 400), st.integers(1, 255)),
                      max_size=3),
       noise=st.binary(max_size=60), cut=st.integers(0, 400))
def test_mavlink_into_the_signing_hop(msgs: list[Any], edits: list[tuple[int, int, int]],
                                      noise: bytes, cut: int) -> None:
    """Signed frames come through once each; any changed byte, replay or unsigned frame
    does not; nothing raises."""
    tx = Signing(_FUZZ_KEY, wall=lambda: 1.8e9)
    packer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    frames: list[bytes] = []
    for m in msgs:
        try:
            raw = bytes(m.pack(packer))
        except Exception:
            continue
        signed = tx.sign(raw)
        assert signed is not None
        frames.append(signed)
    mutated = [bytearray(f) for f in frames]
    for which, pos, xor in edits:
        if mutated:
            f = mutated[which % len(mutated)]
            f[pos % len(f)] ^= xor
    hop = SigningHop("udpout://127.0.0.1:9", Signing(_FUZZ_KEY, wall=lambda: 1.8e9))
    stream = noise + b"".join(bytes(f) for f in mutated) + b"".join(frames)
    passed = hop.feed(stream[:cut]) + hop.feed(stream[cut:])
    originals = {strip_signature(f) for f in frames}
    assert all(p in originals for p in passed), "a frame nobody signed came through"
    assert len(passed) <= len(frames), "a replayed frame came through twice"


@settings(max_examples=_n(400), **FUZZ_SETTINGS)
@given(text=st.one_of(_JSON_TEXT, st.text(max_size=60), st.builds(
    lambda a, b, c: json.dumps({"base_mode": a, "custom_mode": b, "system_status": c,
                                "command": a, "result": b, "rpm": [a, b, c, a],
                                "voltage": [b] * 4, "current": [c] * 4,
                                "temperature": [a] * 4}, allow_nan=True),
    _JSON_TEXT.map(json.loads), _JSON_TEXT.map(json.loads), _JSON_TEXT.map(json.loads))))
def test_fc_driver_decoders_only_raise_value_errors(text: str) -> None:
    for fn in (fcd.parse_heartbeat, fcd.parse_esc, fcd.parse_ack):
        try:
            fn(text)
        except ValueError as e:
            assert str(e)
