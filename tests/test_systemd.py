"""systemd: the units verify, and the notify protocol works against a test socket."""

from __future__ import annotations

import configparser
import re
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


EXPOSURE_MAX = 2.0
"""`systemd-analyze security --offline=yes` of rqd.service must stay at or below this."""


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_service_exposure_is_low(tmp_path: Path) -> None:
    unit = tmp_path / "rqd.service"  # the unit alone (the fallback drop-in is not installed)
    unit.write_text((UNITS / "rqd.service").read_text())
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for rqd\.service: ([0-9.]+)", r.stdout)
    assert m is not None, r.stdout + r.stderr
    assert float(m.group(1)) <= EXPOSURE_MAX, r.stdout


def test_hardening_keeps_serial_can_realtime_and_watchdog() -> None:
    s = _ini(UNITS / "rqd.service")["Service"]
    # the flight controller's serial port: the device ACL and the group that owns it
    assert "/dev/ttyTHS0 rw" in s["DeviceAllow"] or "char-ttyTHS rw" in s["DeviceAllow"]
    assert s["DevicePolicy"] == "closed" and "dialout" in s["SupplementaryGroups"]
    assert s.get("PrivateDevices", "no") == "no"  # would hide /dev/ttyTHS0
    # the servo (SocketCAN raw sockets need no capability) and Zenoh
    fams = s["RestrictAddressFamilies"].split()
    assert {"AF_CAN", "AF_INET", "AF_INET6", "AF_UNIX", "AF_NETLINK"} <= set(fams)
    assert s.get("PrivateNetwork", "no") == "no"
    assert "127.0.0.0/8" in s["IPAddressAllow"] or "localhost" in s["IPAddressAllow"]
    # SCHED_FIFO set by systemd before rqd starts, kept by the RT rlimit
    assert s["CPUSchedulingPolicy"] == "fifo" and int(s["LimitRTPRIO"]) >= int(
        s["CPUSchedulingPriority"])
    assert s.get("RestrictRealtime", "no") == "no"
    # the watchdog: sd_notify over AF_UNIX from the main process
    assert s["WatchdogSec"] and s["NotifyAccess"] == "main"
    # a refused system call fails with EPERM; it never kills the flight stack
    assert s["SystemCallErrorNumber"] == "EPERM"
    assert s["UMask"] == "0077"


def test_rqd_never_changes_its_own_scheduling_or_limits() -> None:
    """The unit filters the @resources system calls (sched_setscheduler, setpriority,
    setrlimit, ...) and gives no capabilities: rqd's code must not need them (systemd sets
    SCHED_FIFO before rqd starts, every thread inherits it)."""
    calls = re.compile(r"\b(os\.sched_set\w+|os\.nice|os\.setpriority|resource\.setrlimit|"
                       r"os\.setuid|os\.setgid|os\.chown)\(")
    offline = {ROOT / "rqd" / "sim" / "campaign.py"}  # workers of a campaign niced, no daemon
    offenders = [f"{p.relative_to(ROOT)}:{i}" for d in ("rqd", "drivers", "controllers")
                 for p in (ROOT / d).rglob("*.py") if "bench" not in p.parts and p not in offline
                 for i, line in enumerate(p.read_text().splitlines(), 1) if calls.search(line)]
    assert offenders == []


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.skipif(shutil.which("strace") is None or shutil.which("systemd-analyze") is None,
                    reason="needs strace and systemd-analyze")
def test_the_daemons_system_calls_pass_the_units_filter(tmp_path: Path) -> None:
    """The daemon test (Zenoh session, commands, state, the notify socket and the watchdog)
    under strace: every system call it makes is in the unit's allow list and none in its deny
    list, except mbind (OpenBLAS's advisory NUMA hint, which gets EPERM and carries on)."""
    def group(name: str) -> set[str]:
        out = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True,
                             text=True, timeout=30).stdout
        names: set[str] = set()
        for raw in out.splitlines():  # the group's name, then its members indented
            ln = raw.strip()
            if not raw.startswith(" ") or not ln or ln.startswith("#"):
                continue
            names |= group(ln) if ln.startswith("@") else {ln}
        return names

    allowed = group("@system-service") | group("@default")
    denied = group("@privileged") | group("@resources")
    summary = tmp_path / "strace.txt"
    r = subprocess.run(["strace", "-f", "-qq", "-c", "-o", str(summary), sys.executable, "-m",
                        "pytest", "-q", "-p", "no:cacheprovider", "-k",
                        "commands_state_and_systemd", str(ROOT / "tests" / "test_daemon.py")],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    used = {ln.split()[-1] for ln in summary.read_text().splitlines()[2:]
            if ln.strip() and not ln.startswith("-") and ln.split()[-1] != "total"}
    assert len(used) > 30, used
    assert used - allowed == set()
    assert (used & denied) - {"mbind"} == set()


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
