"""A real-time ``rqd sim`` stopped from outside leaves nothing behind: SIGTERM ends its
``rqd run`` and ``rqd fakes`` as SIGINT does, and when it is SIGKILLed they follow it by
themselves (rqd.runtime.procs: PR_SET_PDEATHSIG and a pidfd watch). Checked from the outside:
no process whose command line names the run's folder or one of its ports, and the ports free."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from rqd.runtime.procs import spawn, stop_all

pytestmark = [pytest.mark.realtime, pytest.mark.slow]

START_TIMEOUT = 90.0  # s until the script runs (fakes, daemons, links) on a loaded machine
GONE_TIMEOUT = 20.0  # s for every child to be gone after the kill


def _procs() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every running (not zombie) process."""
    out: dict[int, tuple[int, str]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        if fields[0] != "Z":
            out[int(d)] = (int(fields[1]), cmd)
    return out


def _descendants(pid: int) -> dict[int, str]:
    procs = _procs()
    found: dict[int, str] = {}
    todo = [pid]
    while todo:
        parent = todo.pop()
        for p, (pp, cmd) in procs.items():
            if pp == parent and p not in found:
                found[p] = cmd
                todo.append(p)
    return found


def _left(out: Path, ports: list[int]) -> dict[int, str]:
    """Processes (not this one) whose command line names ``out`` or one of ``ports``."""
    pat = re.compile(re.escape(str(out)) + "|" + "|".join(rf":{p}\b" for p in ports))
    return {p: cmd for p, (_, cmd) in _procs().items()
            if p != os.getpid() and pat.search(cmd)}


def _bindable(port: int, kind: int) -> bool:
    """Whether a new server could take ``port`` now. TCP with SO_REUSEADDR, as servers set it
    (a connection left in TIME_WAIT does not hold the port, a listener does); UDP without (with
    it Linux lets two sockets share a port)."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _wait_for(log: Path, pattern: str, timeout: float, proc: subprocess.Popen[str]) -> re.Match[str]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(pattern, log.read_text(errors="replace"))
        if m:
            return m
        assert proc.poll() is None, f"rqd sim exited ({proc.returncode}): {log.read_text()[-2000:]}"
        time.sleep(0.1)
    raise AssertionError(f"{pattern!r} not in {log} within {timeout:g} s: "
                         f"{log.read_text()[-2000:]}")


def _ports(out: Path, cmds: list[str]) -> tuple[list[int], list[int]]:
    """(TCP, UDP) ports of a run: those its configs give the fakes and the daemon, and those
    its processes' command lines name (the truth endpoint, the router)."""
    text = " ".join(f.read_text() for f in out.rglob("run-config.toml"))
    tcp = {int(x) for x in re.findall(r"servo_port = (\d+)", text)}
    tcp |= {int(x) for x in re.findall(r"(?:tcp|tls)/127\.0\.0\.1:(\d+)", text + " ".join(cmds))}
    udp = {int(x) for x in re.findall(r"fc_port = (\d+)", text)}
    return sorted(tcp), sorted(udp)


RUNS = {  # what to start, and the stderr line that says its script runs
    "sim": (["sim", "--scenario", "smoke", "--realtime", "--free-ports"], r"smoke t=\s*[0-9.]+s "),
    "fleet": (["sim", "--vehicles", "2"], r"rq2 t=\s*[0-9.]+s "),
}


@pytest.mark.parametrize(("run", "sig"), [("sim", signal.SIGTERM), ("sim", signal.SIGKILL),
                                          ("fleet", signal.SIGTERM)],
                         ids=["sim-SIGTERM", "sim-SIGKILL", "fleet-SIGTERM"])
def test_a_killed_realtime_sim_leaves_no_child_and_frees_its_ports(tmp_path: Path, run: str,
                                                                   sig: int) -> None:
    out = tmp_path / "run"
    log = tmp_path / "sim.log"
    args, running = RUNS[run]
    sim = spawn([*args, "--out", str(out)], log)
    tcp: list[int] = []
    udp: list[int] = []
    try:
        _wait_for(log, running, START_TIMEOUT, sim)  # the script is running
        kids = _descendants(sim.pid)
        tcp, udp = _ports(out, list(kids.values()))
        n = 1 if run == "sim" else 2
        assert sum(" fakes " in c for c in kids.values()) == n, kids
        assert sum(" run " in c for c in kids.values()) == n, kids
        assert len(tcp) >= n + 1 and len(udp) == n, (tcp, udp)  # servo, zenoh; fc
        assert not all(_bindable(p, socket.SOCK_STREAM) for p in tcp)  # held while it runs
        t_kill = time.monotonic()
        sim.send_signal(sig)
        rc = sim.wait(GONE_TIMEOUT)
        stopped = time.monotonic() - t_kill
        if sig == signal.SIGTERM:
            assert rc == 128 + signal.SIGTERM, log.read_text()[-2000:]
            assert "stopped by SIGTERM" in log.read_text()
        else:
            assert rc == -signal.SIGKILL
        left: dict[int, str] = {}
        while time.monotonic() - t_kill < GONE_TIMEOUT:
            left = {p: c for p, c in kids.items() if p in _procs()} | _left(out, tcp + udp)
            if not left:
                break
            time.sleep(0.1)
        gone = time.monotonic() - t_kill
        assert not left, f"left running {gone:.1f} s after {sig!r}: {left}"
        held = [p for p in tcp if not _bindable(p, socket.SOCK_STREAM)]
        held += [p for p in udp if not _bindable(p, socket.SOCK_DGRAM)]
        assert not held, f"ports still held: {held}"
        print(f"{run} {signal.Signals(sig).name}: exited {rc} after {stopped:.2f} s, "
              f"{len(kids)} children gone {gone:.2f} s after the signal")
    finally:
        stop_all([sim], 5.0)
        for p in _left(out, tcp + udp):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(p, signal.SIGKILL)
