"""MAVLink 2 signing on the FC link (issue 9, item 10): the signing rules against pymavlink's
own implementation, the fake FC verifying and dropping what it must, and rqd's FC driver (MAVSDK
behind the signing hop) working over a signed link, refused with a wrong key, saying why."""

from __future__ import annotations

import asyncio
import hashlib
import itertools
import os
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav
from support.fakeplant_stub import make_plant

from rqd.config import Config, load_config, parse_config
from rqd.config.links import FlightControllerLink, MavlinkSigning
from rqd.drivers.base import DriverTimeout, LinkState
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.fc_link import Codec, FcPtyServer, FcUdpServer, RealTimeRunner
from rqd.drivers.fc import FcDriver
from rqd.drivers.mavlink_signing import (
    EPOCH_2015,
    NEW_STREAM_WINDOW,
    Framer,
    Signing,
    SigningHop,
    strip_signature,
    timestamp_at,
)
from rqd.runtime.secrets import SecretFileError, read_signing_key

KEY = hashlib.sha256(b"rqd test key").digest()
OTHER = hashlib.sha256(b"not the key").digest()
WALL = EPOCH_2015 + 3.0e8  # a fixed wall clock for the pure tests


def _clock(t: float = WALL) -> Any:
    now = [t]

    def wall() -> float:
        return now[0]
    wall.now = now  # type: ignore[attr-defined]
    return wall


def _hb(sysid: int = 245, compid: int = 191, seq: int = 0) -> bytes:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    return bytes(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3).pack(m))


def _pymav_signer(key: bytes, ts: int, link: int = 3) -> Any:
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    m.signing.secret_key = key
    m.signing.link_id = link
    m.signing.timestamp = ts
    m.signing.sign_outgoing = True
    return m


# ---- the rules, pure -------------------------------------------------------------------------

def test_our_signature_is_what_pymavlink_accepts() -> None:
    s = Signing(KEY, link_id=7, wall=_clock())
    signed = s.sign(_hb())
    assert signed is not None and signed[2] & 1 and len(signed) == len(_hb()) + 13
    assert signed[-13] == 7 and int.from_bytes(signed[-12:-6], "little") == timestamp_at(WALL)
    rx = mav.MAVLink(None)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = timestamp_at(WALL)
    msgs = rx.parse_buffer(signed)
    assert msgs is not None and msgs[0].get_type() == "HEARTBEAT" and msgs[0]._signed
    assert rx.signing.goodsig_count == 1
    # the same bytes under another key: pymavlink refuses them
    wrong = mav.MAVLink(None)
    wrong.signing.secret_key = OTHER
    wrong.robust_parsing = True
    assert wrong.parse_buffer(signed)[0].get_type() == "BAD_DATA"  # type: ignore[index]


def test_pymavlink_signatures_verify_and_the_rest_is_dropped() -> None:
    wall = _clock()
    ts = timestamp_at(WALL)
    tx = _pymav_signer(KEY, ts)
    frame = bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(tx))
    s = Signing(KEY, wall=wall)
    assert s.verify(frame) and s.stats.accepted == 1
    assert not s.verify(frame) and s.stats.replayed == 1  # the same packet again: a replay
    assert not Signing(OTHER, wall=wall).verify(frame)  # wrong key
    unsigned = _hb(1, 1)
    assert not s.verify(unsigned) and s.stats.unsigned == 1
    radio = bytes(mav.MAVLink_radio_status_message(200, 190, 100, 40, 30, 0, 0).pack(
        mav.MAVLink(None, srcSystem=51, srcComponent=68)))
    assert s.verify(radio) and s.stats.accepted_unsigned == 1  # the spec's exception
    v1 = bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(
        mav.MAVLink(None, srcSystem=1, srcComponent=1), force_mavlink1=True))
    assert not s.verify(v1)
    # a bad signature moves no timestamp: the genuine next packet still passes
    forged = bytearray(bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(
        _pymav_signer(OTHER, ts + 10**9))))
    assert not s.verify(bytes(forged)) and s.stats.bad_signature == 1
    nxt = bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(tx))
    assert s.verify(nxt)


def test_timestamps_increase_and_follow_the_highest_seen() -> None:
    wall = _clock()
    s = Signing(KEY, wall=wall)
    stamps = [int.from_bytes(s.sign(_hb()) or b"", "little") for _ in range(3)]
    got = [int.from_bytes((s.sign(_hb()) or b"")[-12:-6], "little") for _ in range(50)]
    assert all(b > a for a, b in itertools.pairwise(got)) and stamps
    wall.now[0] -= 3600  # the wall clock steps back an hour: still increasing
    back = int.from_bytes((s.sign(_hb()) or b"")[-12:-6], "little")
    assert back > got[-1]
    # a new stream more than a minute behind ours is refused, one within a minute accepted
    old = bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(
        _pymav_signer(KEY, s.timestamp - NEW_STREAM_WINDOW - 5, link=1)))
    assert not s.verify(old) and s.stats.replayed == 1
    recent = bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(
        _pymav_signer(KEY, s.timestamp - NEW_STREAM_WINDOW + 5, link=2)))
    assert s.verify(recent)
    assert timestamp_at(0.0) == 0  # a clock before 2015 (no RTC) stamps 0, then counts up


def test_unsignable_frames_are_not_sent() -> None:
    s = Signing(KEY, wall=_clock())
    v1 = bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(
        mav.MAVLink(None), force_mavlink1=True))
    signed = s.sign(_hb())
    assert s.sign(v1) is None and signed is not None and s.sign(signed) is None
    assert s.sign(b"\xfd\x01") is None and s.stats.unsignable == 3
    with pytest.raises(ValueError, match="32 bytes"):
        Signing(b"short")
    assert "redacted" in repr(s) and KEY.hex() not in repr(s)


def test_strip_signature_gives_the_plain_frame() -> None:
    s = Signing(KEY, wall=_clock())
    plain = _hb(seq=9)
    signed = s.sign(plain)
    assert signed is not None and strip_signature(signed) == plain


def test_framer_finds_frames_in_noise_and_split_reads() -> None:
    s = Signing(KEY, wall=_clock())
    frames = [s.sign(_hb(seq=i)) or b"" for i in range(5)]
    stream = b"\x00\xfd\x07junk" + frames[0] + b"\xfe\x01junkjunk" + b"".join(frames[1:])
    f = Framer()
    got: list[bytes] = []
    for i in range(0, len(stream), 7):
        got += f.feed(stream[i:i + 7])
    assert got == frames and f.stats.bad_bytes > 0


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=5))
def test_random_bytes_into_the_hop_never_raise_nor_pass(data: bytes, cuts: list[int]) -> None:
    hop = SigningHop("udpout://127.0.0.1:9", Signing(KEY, wall=_clock()))
    out: list[bytes] = []
    last = 0
    for c in [*sorted(cuts), len(data)]:
        out += hop.feed(data[last:c])
        last = max(last, c)
    assert out == []  # random bytes are never a good signature under our key


def test_key_files(tmp_path: Path) -> None:
    hexkey = tmp_path / "hex.key"
    hexkey.write_text(KEY.hex() + "\n")
    os.chmod(hexkey, 0o600)
    assert read_signing_key(hexkey) == KEY
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple\n")
    os.chmod(phrase, 0o600)
    assert read_signing_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    os.chmod(phrase, 0o640)
    with pytest.raises(SecretFileError, match=f"key_file: secret file {phrase} .*chmod 600"):
        read_signing_key(phrase)
    with pytest.raises(SecretFileError, match="does not exist"):
        read_signing_key(tmp_path / "none.key")


def test_config_fields() -> None:
    fc = FlightControllerLink(signing=MavlinkSigning(key_file=Path("/etc/rqd/mav.key"),
                                                     link_id=2))
    assert fc.signing is not None and fc.signing.link_id == 2
    with pytest.raises(ValueError, match="signing: supported on udpin"):
        FlightControllerLink(url="tcpout://127.0.0.1:5760",
                             signing=MavlinkSigning(key_file=Path("/k")))
    assert "key_file" in FlightControllerLink(signing=MavlinkSigning(
        key_file=Path("/k"))).model_dump_json()  # the path, never a key


# ---- the fake FC -----------------------------------------------------------------------------

def test_fake_codec_signs_and_drops_unsigned_and_bad() -> None:
    fake = Codec(Signing(KEY))
    out = fake.encode(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3))
    assert out[2] & 1 and Signing(KEY).verify(out)
    good = Signing(KEY).sign(_hb()) or b""
    wrong = Signing(OTHER).sign(_hb()) or b""
    unsigned = _hb()
    assert [m.get_type() for m in fake.decode("p", good)] == ["HEARTBEAT"]
    assert fake.decode("p", wrong) == [] and fake.decode("p", unsigned) == []
    st_ = fake.signing.stats  # type: ignore[union-attr]
    assert (st_.accepted, st_.bad_signature, st_.unsigned) == (1, 1, 1)
    assert fake.rx_dropped_unsigned_or_bad == 2
    assert Codec().decode("p", unsigned)[0].get_type() == "HEARTBEAT"  # no signing: as before


# ---- rqd's FC driver over a signed link ------------------------------------------------------

def _key_file(tmp: Path, key: bytes, name: str = "mav.key") -> Path:
    p = tmp / name
    p.write_text(key.hex() + "\n")
    os.chmod(p, 0o600)
    return p


def _signed_config(key_file: Path) -> Config:
    d = load_config("configs/sim.toml").model_dump(mode="json")
    d["links"]["fc"]["signing"] = {"key_file": str(key_file), "link_id": 1}
    return parse_config(d)


async def _drive(cfg: Config, url: str, key_file: Path, connect_timeout: float = 4.0,
                 arm: bool = True) -> tuple[FcDriver, dict[str, Any]]:
    link = cfg.links.fc.model_copy(update={
        "url": url, "connect_timeout": connect_timeout,
        "signing": MavlinkSigning(key_file=key_file, link_id=1)})
    d = FcDriver(link, time.monotonic, signing_key=read_signing_key(key_file))
    await d.start()
    out: dict[str, Any] = {}
    hop = None
    try:
        try:
            out["state"] = await d.wait_state(LinkState.OK, timeout=connect_timeout + 2.0)
        except DriverTimeout:
            out["state"] = d.state
        if out["state"] is LinkState.OK and arm:
            await asyncio.sleep(1.0)  # telemetry flows
            await d.arm()
            end = time.monotonic() + 3.0  # HEARTBEAT (1 Hz) tells the armed state
            while d.armed is not True and time.monotonic() < end:
                await asyncio.sleep(0.05)
            out["armed"] = d.armed
            await d.disarm()
        out["stats"] = d.signing_stats
        out["health"] = d.health()
        out["counts"] = dict(d.telemetry.counts)
        hop = d._hop
    finally:
        await d.stop()
    if out.get("stats") is not None and hop is not None:
        # final counts once nothing more can be sent (the driver's own fire-and-forget
        # requests may still be on their way when the figures above were read)
        out["stats"] = hop.stats.as_dict()
    return d, out


@pytest.mark.realtime
async def test_signed_link_works_with_the_driver(tmp_path: Path) -> None:
    kf = _key_file(tmp_path, KEY)
    cfg = _signed_config(kf)
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)  # its signing from links.fc.signing: the same key file
    assert srv.codec.signing is not None
    with RealTimeRunner(plant, fc, [srv]):
        _, out = await _drive(cfg, srv.url, kf)
    assert out["state"] is LinkState.OK, out
    assert out["armed"] is True and not fc.armed, out
    assert out["counts"].get("heartbeat", 0) >= 1 and out["counts"].get("attitude", 0) > 10
    fake = srv.codec.signing.stats
    assert fake.accepted >= 4 and fake.dropped == 0, fake  # every rqd message was signed
    rq = out["stats"]
    assert rq["accepted"] > 20 and rq["bad_signature"] == 0 and rq["unsigned"] == 0
    assert rq["signed"] >= fake.accepted


@pytest.mark.realtime
async def test_a_wrong_key_is_refused_and_the_link_says_so(tmp_path: Path) -> None:
    cfg = _signed_config(_key_file(tmp_path, KEY))  # the FC's key
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)
    wrong = _key_file(tmp_path, OTHER, "wrong.key")
    with RealTimeRunner(plant, fc, [srv]):
        _, out = await _drive(cfg, srv.url, wrong, connect_timeout=2.0)
    assert out["state"] in (LinkState.CONNECTING, LinkState.LOST), out
    err = out["health"].last_error or ""
    assert "bad MAVLink signature" in err or "bad signature" in err, err
    assert "wrong" in err, err
    fake = srv.codec.signing.stats  # type: ignore[union-attr]
    assert fake.bad_signature > 0 and fake.accepted == 0  # the FC took nothing from rqd
    assert not fc.armed


@pytest.mark.realtime
async def test_unsigned_rqd_is_ignored_by_a_signing_fc(tmp_path: Path) -> None:
    cfg = _signed_config(_key_file(tmp_path, KEY))
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    srv = FcUdpServer(fc)
    link = cfg.links.fc.model_copy(update={"url": srv.url, "signing": None,
                                           "connect_timeout": 2.0, "command_timeout": 0.8})
    with RealTimeRunner(plant, fc, [srv]):
        d = FcDriver(link, time.monotonic)
        await d.start()
        try:
            with pytest.raises(DriverTimeout):  # connected or not, the FC never obeys
                await d.wait_state(LinkState.OK, timeout=3.0)
                await d.arm()
        finally:
            await d.stop()
    fake = srv.codec.signing.stats  # type: ignore[union-attr]
    assert fake.unsigned > 0 and fake.accepted == 0
    assert not fc.armed


@pytest.mark.realtime
async def test_signed_serial_link(tmp_path: Path) -> None:
    kf = _key_file(tmp_path, KEY)
    cfg = _signed_config(kf)
    plant = make_plant(cfg)
    fc = FakeFC(cfg, plant)
    pty = FcPtyServer(fc)
    with RealTimeRunner(plant, fc, [pty]):
        _, out = await _drive(cfg, pty.url, kf)
    assert out["state"] is LinkState.OK and out["armed"] is True, out
    assert pty.codec.signing is not None and pty.codec.signing.stats.accepted >= 4


def test_a_missing_key_file_is_named(tmp_path: Path) -> None:
    """The runtime reads the key (the driver never opens a secret file): a missing one is
    named before any driver starts, and a driver given none refuses to sign blind."""
    from rqd.drivers.base import DriverError
    from rqd.runtime.hardware import DriverIO

    cfg = _signed_config(tmp_path / "absent.key")
    with pytest.raises(SecretFileError, match=r"absent\.key does not exist"):
        DriverIO(cfg, time.monotonic)
    with pytest.raises(DriverError, match="no signing key was given"):
        FcDriver(cfg.links.fc, time.monotonic)


def test_udpin_answers_only_a_peer_whose_frames_verified() -> None:
    import socket

    from rqd.runtime.procs import free_port
    port = free_port(socket.SOCK_DGRAM)
    hop = SigningHop(f"udpin://127.0.0.1:{port}", Signing(KEY))
    hop.open()
    fc_side, stranger = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s_ in (fc_side, stranger):
            s_.bind(("127.0.0.1", 0))
            s_.settimeout(1.0)

        class _Mav:  # what the hop needs of MAVSDK
            def __init__(self) -> None:
                self.got: list[bytes] = []
                self.send: Any = None

            def subscribe_raw_bytes_to_be_sent(self, cb: Any) -> int:
                self.send = cb
                return 1

            def unsubscribe_raw_bytes_to_be_sent(self, _h: Any) -> None:
                return None

            def pass_received_raw_bytes(self, data: bytes) -> None:
                self.got.append(data)

        m = _Mav()
        hop.attach(m)
        m.send(_hb())  # nobody heard yet: nowhere to send
        assert hop.stats.signed == 1 and hop.tx_failed == 1
        stranger.sendto(_hb(1, 1), ("127.0.0.1", port))  # unsigned: dropped, not a peer
        fc_side.sendto(Signing(KEY).sign(_hb(1, 1)) or b"", ("127.0.0.1", port))
        end = time.monotonic() + 2.0
        while not m.got and time.monotonic() < end:
            time.sleep(0.01)
        assert m.got == [_hb(1, 1)] and hop.stats.unsigned == 1
        m.send(_hb(seq=5))
        data, _ = fc_side.recvfrom(1000)
        assert Signing(KEY).verify(data) and strip_signature(data) == _hb(seq=5)
    finally:
        hop.close()
        fc_side.close()
        stranger.close()


def test_a_clock_behind_catches_up_with_the_fc() -> None:
    s = Signing(KEY, wall=_clock(0.0))  # a Jetson clock at 1970: timestamps from 0
    first = s.sign(_hb()) or b""
    assert int.from_bytes(first[-12:-6], "little") == 1
    fc_ts = timestamp_at(WALL)
    assert s.verify(bytes(mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(
        _pymav_signer(KEY, fc_ts))))  # the FC's stream is new: accepted, however far ahead
    nxt = s.sign(_hb()) or b""
    assert int.from_bytes(nxt[-12:-6], "little") > fc_ts  # what the FC will accept from us
