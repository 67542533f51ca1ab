"""Issue 9 against the live daemon with its real drivers (MAVSDK over UDP, python-can over
socketcand, Zenoh) and the fakes in this process (tests/support/fault_harness.py LiveRig): bad Zenoh
command payloads (item 8), a command flood (item 7), corrupted MAVLink bytes on the UDP link
and CAN error frames / bus-off (items 1, 2). One daemon for the module; the tests that move
the vehicle come last and put it back."""

from __future__ import annotations

import json
import math
import random
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.fault_harness import LiveRig

from rqd.config import Config
from rqd.core.requests import RequestError, parse_request
from rqd.net.session import cmd_key

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

VERBS = ["arm", "disarm", "takeoff", "land", "goto", "velocity", "transition", "roll", "stop",
         "status", "nope", "ARM", "roll_", "x" * 40]


@pytest.fixture(scope="module")
def rig(sim_config: Config, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveRig]:
    r = LiveRig(sim_config, tmp_path_factory.mktemp("rig"))
    try:
        r.ready()
        yield r
    finally:
        r.close()


def _raw(rig: LiveRig, verb: str, payload: bytes, timeout: float = 5.0) -> dict[str, Any]:
    """A command with an arbitrary payload, the reply decoded."""
    replies = rig.client.session.get(cmd_key(rig.cfg.zenoh.vehicle_id, verb), payload=payload,
                                     timeout=timeout)
    for r in replies:
        assert r.ok is not None, r.err.payload.to_string() if r.err is not None else "no ok"
        body: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
        return body
    raise AssertionError(f"no reply to {verb!r}")


def _refusal(body: dict[str, Any]) -> None:
    assert body["ok"] is False, body
    err = body["error"]
    assert isinstance(err["code"], str) and err["code"]
    assert isinstance(err["message"], str) and len(err["message"]) > 5


def _vehicle(s: dict[str, Any]) -> tuple[Any, ...]:
    return (s["mode"], s["substate"], s["armed"], tuple(s["failsafes"]), s["wheel"]["command"])


JSON = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(10**30), max_value=10**30)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(
        st.sampled_from(["x", "y", "z", "to", "path", "kind", "speed", "altitude", "vx", "vy",
                         "radius", "from", "center", "clockwise", "", "é"]) | st.text(max_size=6),
        c, max_size=4),
    max_leaves=12)


def _invalid(verb: str, args: Any, speed_max: float) -> bool:
    """The request is refused by the parser (JSON null counts as {}, as documented)."""
    try:
        parse_request(verb, args, speed_max=speed_max)
    except RequestError:
        return True
    except Exception as e:  # the parser itself must not blow up either
        raise AssertionError(f"parse_request({verb!r}, {args!r}) raised {e!r}") from e
    return False


@settings(max_examples=120, deadline=None, suppress_health_check=list(HealthCheck))
@given(verb=st.sampled_from(VERBS), args=JSON)
def test_random_json_commands_are_refused_and_change_nothing(rig: LiveRig, verb: str,
                                                             args: Any) -> None:
    speed_max = rig.cfg.controllers.mpc.speed_max
    if not _invalid(verb, args, speed_max):
        return  # a valid request (e.g. {} for arm): not this test's business
    before = rig.states.latest
    assert before is not None
    body = _raw(rig, verb, json.dumps(args, allow_nan=True).encode())
    _refusal(body)
    if body["error"]["code"] != "rate_limited":
        assert body["error"]["code"] in ("malformed", "unknown_verb", "invalid"), body
    after = rig.states.latest
    assert after is not None and _vehicle(after) == _vehicle(before)


@pytest.mark.parametrize("payload", [
    b"\xff\xfe\x00garbage", b"{", b"[1, 2", b'"arm"', b"1e999", b'{"to": NaN}',
    b'{"to": "rolling", "to": Infinity}', b'{"x": 1e308, "y": -1e308}',
    json.dumps({"x": "\u202e\U0001f4a5" * 1000, "y": 0}).encode(),
    b'{"a": ' * 5000 + b"1" + b"}" * 5000,  # nested too deeply for json: "malformed"
    b" " * 200_000 + b"{}",  # huge
], ids=["binary", "truncated", "unclosed", "string", "inf_literal", "nan", "dup_inf",
        "huge_numbers", "unicode", "deep", "huge"])
def test_bad_payloads_get_a_clear_refusal(rig: LiveRig, payload: bytes) -> None:
    before = rig.states.latest
    assert before is not None
    for verb in ("goto", "transition"):
        _refusal(_raw(rig, verb, payload))
    time.sleep(0.1)
    after = rig.states.latest
    assert after is not None and _vehicle(after) == _vehicle(before)
    assert after["loop"]["tick_errors"] == 0


def test_command_flood_is_refused_and_the_loop_keeps_time(rig: LiveRig,
                                                         tmp_path: Path) -> None:
    """1000 commands/s for 3 s from another process (``rqd.bench.loop flood``, a client on
    the network as a real flood would be): the excess is refused (rate_limited) on the Zenoh
    thread without reaching the control loop, every query gets a reply, and no tick is lost.
    The loop's lateness under the flood is printed; its target (within 20 % of idle) is
    measured side by side with a bare loop by ``rqd bench loop``, not asserted here: with two
    busy processes on this machine's 2 cores the flooder's own CPU alone moved the median from
    0.2-0.7 ms to 0.9-2.1 ms. The bound below only catches the flood stalling the loop (an
    in-process flooder holding the GIL cost it 4.5-18 ms under the same load)."""
    from rqd.runtime.procs import first_line, json_line, spawn, stop

    window = 3.0
    time.sleep(0.5)
    i0 = time.monotonic()
    time.sleep(window)
    idle = [lat for t, lat in rig.late if i0 <= t < time.monotonic()]
    vid = rig.cfg.zenoh.vehicle_id
    p = spawn(["flood", rig.cfg.zenoh.listen[0], vid, "1000", str(window)],
              tmp_path / "flood.log", module="rqd.bench.loop")
    api = rig.daemon.api
    assert api is not None
    reached: list[int] = [0]  # queries the Zenoh thread handed to the loop
    accept = api._accept

    def counted(query: Any) -> None:
        reached[0] += 1
        accept(query)

    try:
        assert first_line(p, 30).strip() == "connected", (tmp_path / "flood.log").read_text()
        api._accept = counted  # type: ignore[method-assign]
        rep = json_line(p, window + 30)
    finally:
        api._accept = accept  # type: ignore[method-assign]
        stop(p)
    accepted = reached[0]
    f0, f1 = rep["t0"], rep["t1"]
    busy = [lat for t, lat in rig.late if f0 <= t < f1]
    codes: dict[str, int] = rep["replies"]
    sent = rep["sent"]
    m_idle, m_busy = statistics.median(idle), statistics.median(busy)
    print(f"flood: {sent} commands at {rep['rate']:.0f}/s -> {codes}, {accepted} reached the "
          f"loop; loop lateness median idle {1e3 * m_idle:.3f} ms, flood {1e3 * m_busy:.3f} ms "
          f"(ticks {len(idle)}/{len(busy)})")
    assert rep["unanswered"] == 0, "a query without a reply"
    assert rep["rate"] > 500, "the flood did not reach 500/s on this machine"
    assert codes.get("rate_limited", 0) > sent / 2
    limit = rig.cfg.zenoh.command_rate_limit
    bound = limit * (f1 - f0) * 1.5 + limit  # bounded, not queued
    assert codes.get("ok", 0) <= bound
    assert accepted <= bound, "refused commands reached the loop"
    assert len(busy) >= 0.9 * len(idle)  # no ticks lost
    assert m_busy <= 1.2 * m_idle + 0.004
    # and afterwards commands work again
    time.sleep(1.0)
    assert rig.cmd("status")["ok"]


def test_corrupted_mavlink_bytes_are_survived(rig: LiveRig) -> None:
    """30 % of the fake FC's datagrams get a byte flipped for 4 s: no tick error, the link
    stays up (good messages still arrive), and a clean link afterwards."""
    rig.hw.udp.faults.corrupt = 0.3
    try:
        time.sleep(4.0)
        s = rig.states.latest
        assert s is not None and s["loop"]["tick_errors"] == 0
    finally:
        rig.hw.udp.faults.corrupt = 0.0
    s = rig.until(lambda s: s["health"]["fc"]["ok"], 5)
    assert s["mode"] == "disarmed" and s["loop"]["tick_errors"] == 0
    assert rig.cmd("status")["ok"]


def test_can_error_frames_and_bus_off_recover(rig: LiveRig) -> None:
    """Error frames are counted; a bus-off (class 0x040) drops the connection and the driver
    reconnects. That no stale command is sent after the reconnect is the servo driver's own
    test (tests/test_servo_driver.py::test_bus_off_error_frame_drops_and_recovers,
    ::test_server_restart_recovers_without_stale_commands)."""
    servo = rig.daemon.io.servo  # type: ignore[attr-defined]
    n0 = servo.bus_errors
    for _ in range(3):
        rig.hw.can_server.send_error_frame(0x004)  # controller problem: counted only
    time.sleep(0.3)
    assert servo.bus_errors >= n0 + 3
    assert rig.states.latest is not None and rig.states.latest["health"]["servo"]["ok"]
    link0 = servo._link
    assert link0 is not None
    rig.hw.can_server.send_error_frame(0x040)  # bus off
    end = time.monotonic() + 10
    while time.monotonic() < end and (servo._link is None or servo._link is link0):
        time.sleep(0.02)
    assert servo._link is not None and servo._link is not link0, "no reconnect after bus-off"
    s = rig.until(lambda s: s["health"]["servo"]["ok"] and s["health"]["servo"]["age_s"] < 0.1,
                  10)
    assert s is not None and s["loop"]["tick_errors"] == 0 and s["mode"] == "disarmed"
    assert math.isfinite(s["health"]["servo"]["age_s"] or math.inf)


def _mavlink_garbage(n: int, seed: int) -> list[bytes]:
    """Random datagrams, valid packets with bytes changed, and valid-CRC telemetry with
    NaN, inf and huge values (from the FC's system id)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav
    rng = random.Random(seed)
    packer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    nan, inf = float("nan"), float("inf")

    def weird() -> float:
        return rng.choice([nan, inf, -inf, 1e38, -1e38, 0.0, rng.uniform(-1e6, 1e6)])

    def telemetry() -> Any:
        k = rng.randrange(4)
        if k == 0:
            return mav.MAVLink_attitude_message(rng.randrange(2**32), weird(), weird(), weird(),
                                                weird(), weird(), weird())
        if k == 1:
            return mav.MAVLink_local_position_ned_message(rng.randrange(2**32), weird(),
                                                          weird(), weird(), weird(), weird(),
                                                          weird())
        if k == 2:
            return mav.MAVLink_battery_status_message(
                0, 0, 1, rng.randrange(-32768, 32768),
                [rng.randrange(65536) for _ in range(10)], rng.randrange(-32768, 32768),
                rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31),
                rng.randrange(-128, 128))
        return mav.MAVLink_statustext_message(rng.randrange(256),
                                              bytes(rng.randrange(256) for _ in range(50)))

    out = []
    for _ in range(n):
        k = rng.randrange(3)
        if k == 0:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280))))
            continue
        pk = bytearray(telemetry().pack(packer))
        if k == 1:
            for _ in range(rng.randrange(1, 4)):
                pk[rng.randrange(len(pk))] = rng.randrange(256)
        out.append(bytes(pk))
    return out


def test_mavlink_garbage_into_rqd_fc_driver(rig: LiveRig) -> None:
    """3000 bad datagrams from the FC's address into rqd's FC driver (MAVSDK) over 3 s:
    the daemon keeps ticking without an error, the link stays up, the vehicle state does not
    change, and once the garbage stops the pose is finite again."""
    before = rig.states.latest
    assert before is not None
    assert rig.hw.udp.peers, "rqd's FC driver is not a peer of the fake FC"
    data = _mavlink_garbage(3000, seed=9)
    seen: list[dict[str, Any]] = []
    rig.client.on_state(seen.append)
    for i, d in enumerate(data):
        rig.hw.udp._send_bytes(d)
        if i % 100 == 99:
            time.sleep(0.1)
    s = rig.states.latest
    assert s is not None and s["loop"]["tick_errors"] == 0
    assert (s["mode"], s["armed"]) == (before["mode"], before["armed"])
    bad = sum(1 for x in seen if x["position"] is not None
              and not all(math.isfinite(v) for v in x["position"]))
    print(f"mavlink garbage: {len(seen)} states during it, {bad} with a non-finite position")
    s = rig.until(lambda s: s["health"]["fc"]["ok"] and s["position"] is not None
                  and all(math.isfinite(v) for v in s["position"])
                  and s["attitude"] is not None
                  and all(math.isfinite(v) for v in s["attitude"]), 5)
    assert s["loop"]["tick_errors"] == 0 and s["mode"] == before["mode"]
    assert rig.cmd("status")["ok"]


def test_non_finite_pose_from_the_fc_is_rejected(rig: LiveRig) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mav
    packer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    seen: list[dict[str, Any]] = []
    rig.client.on_state(seen.append)
    nan = float("nan")
    for i in range(40):
        rig.hw.udp._send_bytes(mav.MAVLink_local_position_ned_message(
            i, nan, nan, nan, 0.0, 0.0, 0.0).pack(packer))
        time.sleep(0.025)
    time.sleep(0.2)
    rig.until(lambda s: s["position"] is not None
              and all(math.isfinite(v) for v in s["position"]), 5)
    assert all(x["position"] is None or all(math.isfinite(v) for v in x["position"])
               for x in seen)


def test_vehicle_still_flies_after_all_that(rig: LiveRig, tmp_path: Path) -> None:
    """Nothing above left the daemon in a bad state: arm, disarm."""
    assert rig.cmd("arm")["ok"]
    rig.until(lambda s: s["mode"] == "landed", 10)
    assert rig.cmd("disarm")["ok"]
    rig.until(lambda s: s["mode"] == "disarmed", 10)
    # every event the daemon published through all of the above reached the client
    assert len(rig.published) - rig.mark >= 2 and not rig.missing_events()
