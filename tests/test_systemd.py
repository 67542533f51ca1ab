"""systemd: the units verify, and the notify protocol works against a test socket."""

from __future__ import annotations

import configparser
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rqd.runtime.sdnotify import Notifier

ROOT = Path(__file__).resolve().parent.parent
UNITS = ROOT / "systemd"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_service_unit_verifies(tmp_path: Path) -> None:
    text = (UNITS / "rqd.service").read_text()
    # verify checks that ExecStart exists: point it at this venv's rqd
    exe = Path(sys.executable).with_name("rqd")
    unit = tmp_path / "rqd.service"
    unit.write_text(text.replace("/opt/rqd/venv/bin/rqd", str(exe)))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert "rqd.service" not in r.stderr, r.stderr  # no warnings about our unit


def _ini(path: Path) -> configparser.ConfigParser:
    c = configparser.ConfigParser(strict=False, interpolation=None)
    c.optionxform = str  # type: ignore[assignment,method-assign]
    c.read(path)
    return c


def test_service_contract() -> None:
    s = _ini(UNITS / "rqd.service")["Service"]
    assert s["Type"] == "notify"
    assert s["Restart"] == "on-failure"
    assert s["WatchdogSec"]
    assert "AF_CAN" in s["RestrictAddressFamilies"]
    assert "rqd run --config" in s["ExecStart"]
    fallback = _ini(UNITS / "rqd.service.d" / "no-realtime.conf")["Service"]
    assert fallback["CPUSchedulingPolicy"] == "other"


def test_can_network_file() -> None:
    # networkd has no offline verifier: check the keys against its documented [CAN] options
    c = _ini(UNITS / "80-can0.network")
    assert c["Match"]["Name"] == "can0"
    can = c["CAN"]
    assert set(can) <= {"BitRate", "SamplePoint", "RestartSec", "BusErrorReporting",
                        "Termination", "TripleSampling", "ListenOnly", "DataBitRate", "FDMode"}
    assert can["BitRate"] in ("1M", "1000000")
    assert can["RestartSec"].endswith("ms")


def test_notifier_without_systemd_is_noop() -> None:
    n = Notifier(env={})
    assert not n.enabled
    assert n.ready("x") is False and n.watchdog() is False
    assert n.watchdog_interval is None


@pytest.mark.parametrize("abstract", [False, True])
def test_notify_protocol(tmp_path: Path, abstract: bool) -> None:
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"rqd-test-{tmp_path.name}"
        srv.bind("\0" + name)
        addr = "@" + name
    else:
        addr = str(tmp_path / "notify.sock")
        srv.bind(addr)
    srv.settimeout(2)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "2000000"})
        assert n.enabled and n.watchdog_interval == 2.0
        assert n.ready("links up")
        assert srv.recv(4096) == b"READY=1\nSTATUS=links up"
        assert n.watchdog()
        assert srv.recv(4096) == b"WATCHDOG=1"
        assert n.status("mode rolling\nsecond line")
        assert srv.recv(4096) == b"STATUS=mode rolling second line"
        assert n.stopping()
        assert srv.recv(4096) == b"STOPPING=1"
        n.close()
    finally:
        srv.close()


def test_watchdog_for_another_pid_is_ignored() -> None:
    n = Notifier(env={"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert n.watchdog_interval is None


def test_notify_to_missing_socket_counts_error(tmp_path: Path) -> None:
    n = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "absent.sock")})
    assert n.ready() is False
    assert n.errors == 1
