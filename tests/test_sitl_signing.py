"""MAVLink signing against the real firmware: ArduCopter SITL (``RQD_SITL`` points at the
binary, /work/shared/sitl/arducopter; skipped without it).

`rqd pki mavlink-key` makes the key, `rqd pki mavlink-setup` puts it on the FC over SERIAL0
(SITL's TCP port, the FC's USB), then on SERIAL1 (a UDP link, as the Jetson's UART would be)
rqd's SigningHop, with a stand-in for MAVSDK's raw connection, gets a command acknowledged,
while the same command unsigned or signed with another key is ignored by the firmware.
"""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from support.sitl_fc import sitl_binary
from support.zenoh_util import free_port

from rqd.cli import main as rqd_main
from rqd.drivers.mavlink_signing import Signing, SigningHop
from rqd.runtime.secrets import read_signing_key

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.realtime]

GCS = (255, 190)
"""The command sender's (system, component) on SERIAL1."""


def _free_udp_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _sitl(tmp: Path, udp_port: int) -> Iterator[int]:
    """SITL (quad) in a fresh working directory; yields its SERIAL0 TCP port. Killed on every
    exit path."""
    exe = sitl_binary()
    defaults = exe.parent / "defaults" / "copter.parm"
    run = tmp / "sitl"
    run.mkdir()
    tcp = free_port()
    cmd = [str(exe), "--model", "quad", "--speedup", "1", "-I0", "--base-port", str(tcp),
           "--sim-port-in", str(_free_udp_port()), "--sim-port-out", str(_free_udp_port()),
           "--home", "-35.363261,149.165230,584,353", "--serial0", "tcp:0",
           "--serial1", f"udpclient:127.0.0.1:{udp_port}"]
    if defaults.is_file():
        cmd[1:1] = ["--defaults", str(defaults)]
    log = (tmp / "sitl.log").open("w")
    p = subprocess.Popen(cmd, cwd=run, stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)
    try:
        yield tcp
    finally:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        log.close()


class _FakeMavsdk:
    """What SigningHop needs of MAVSDK's raw connection: it hands us what the FC sent (plain
    MAVLink 2, checked) and takes what we send (to be signed)."""

    def __init__(self) -> None:
        self.send: Callable[[bytes], None] | None = None
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[Any] = []

    def subscribe_raw_bytes_to_be_sent(self, cb: Callable[[bytes], None]) -> object:
        self.send = cb
        return object()

    def unsubscribe_raw_bytes_to_be_sent(self, handle: object) -> None:
        self.send = None

    def pass_received_raw_bytes(self, frame: bytes) -> None:
        for m in self.parser.parse_buffer(frame) or []:
            self.received.append(m)


def _command(sysid: int, cmd: int, p1: float) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    msg = mavlink.MAVLink_command_long_message(sysid, 1, cmd, 0, p1, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def _acks(fake: _FakeMavsdk, since: int, cmd: int) -> list[Any]:
    return [m for m in fake.received[since:] if m.get_type() == "COMMAND_ACK"
            and m.command == cmd and m.target_system == GCS[0]]


def _until(pred: Callable[[], bool], timeout: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_the_firmware_accepts_only_what_rqds_hop_signs(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert rqd_main(["pki", "mavlink-key", str(tmp_path / "keys")]) == 0
    key_file = tmp_path / "keys" / "mavlink-signing.key"
    key = read_signing_key(key_file)
    udp = _free_udp_port()
    hop = SigningHop(f"udpin://127.0.0.1:{udp}", Signing(key))
    hop.open()
    fake = _FakeMavsdk()
    hop.attach(fake)
    try:
        with _sitl(tmp_path, udp) as tcp:
            # before the key: the FC's SERIAL1 traffic is unsigned, and the hop refuses it
            assert _until(lambda: hop.stats.unsigned > 0, 60.0), (tmp_path / "sitl.log").read_text()
            assert fake.received == []
            capsys.readouterr()
            rc = rqd_main(["pki", "mavlink-setup", str(key_file), "--connect", f"tcp:127.0.0.1:{tcp}",
                           "--timeout", "30"])
            out = capsys.readouterr()
            assert rc == 0, out.err
            assert "signs with" in out.out
            # now the FC signs on SERIAL1 with our key: the hop passes its frames on
            assert _until(lambda: any(m.get_type() == "HEARTBEAT" for m in fake.received), 10.0)
            assert hop.stats.bad_signature == 0
            sysid = next(m for m in fake.received if m.get_type() == "HEARTBEAT").get_srcSystem()
            cmd = mavlink.MAV_CMD_REQUEST_MESSAGE
            p1 = float(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            tr = hop._tr
            assert tr is not None and fake.send is not None
            results: dict[str, int] = {}
            other = Signing(bytes(range(32)))  # somebody else's key
            for how in ("signed", "unsigned", "wrong_key", "signed_again"):
                n = len(fake.received)
                frame = _command(sysid, cmd, p1)
                if how.startswith("signed"):
                    fake.send(frame)  # MAVSDK's side: the hop signs it
                elif how == "unsigned":
                    assert tr.write(frame)  # straight onto the link, past the hop
                else:
                    signed = other.sign(frame)
                    assert signed is not None and tr.write(signed)
                _until(lambda n=n: bool(_acks(fake, n, cmd)), 3.0)
                results[how] = len(_acks(fake, n, cmd))
    finally:
        hop.close()
    assert results["signed"] >= 1 and results["signed_again"] >= 1, results
    assert results["unsigned"] == 0 and results["wrong_key"] == 0, results
    assert hop.stats.signed >= 2


def test_sitl_skips_with_a_reason_when_unset(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without RQD_SITL the firmware test skips and says why (it never silently passes)."""
    monkeypatch.delenv("RQD_SITL", raising=False)
    with pytest.raises(pytest.skip.Exception, match="RQD_SITL is not set"):
        sitl_binary()
