"""rqd.runtime.procs: the child-process helpers every real-time run, bench and test uses."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rqd.runtime.procs import ProcessError, free_port, json_line, port_free, spawn, stop, stop_all


def _py(code: str, tmp: Path) -> subprocess.Popen[str]:
    """A child running ``code``, stdout piped, in a session of its own (as spawn makes)."""
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)


def test_json_line_skips_chatter_and_names_a_silent_or_dead_child(tmp_path: Path) -> None:
    # three lines in one write: a reader that buffers would take them all off the pipe and
    # then wait in select() for more (what a CI run caught)
    p = _py("import sys, time; sys.stdout.write('starting\\n{\"port\": 7}\\nafter\\n');"
            " sys.stdout.flush(); time.sleep(30)", tmp_path)
    try:
        assert json_line(p, 10.0) == {"port": 7}
        assert p.stdout is not None and p.stdout.readline() == "after\n"  # left in the pipe
    finally:
        assert stop(p, 5.0) is not None
    quiet = _py("import time; time.sleep(30)", tmp_path)
    t0 = time.monotonic()
    with pytest.raises(ProcessError, match=r"no JSON line from .* within 0\.3 s"):
        json_line(quiet, 0.3)
    assert time.monotonic() - t0 < 2.0
    stop(quiet, 5.0)
    dead = _py("import sys; print('oops', flush=True); sys.exit(3)", tmp_path)
    with pytest.raises(ProcessError, match=r"exited \(3\)"):
        json_line(dead, 10.0)
    garbled = _py("print('{not json', flush=True)", tmp_path)
    with pytest.raises(ProcessError, match="not JSON"):
        json_line(garbled, 10.0)
    stop(garbled)


def test_spawn_logs_stderr_and_stop_all_kills_what_ignores_sigterm(tmp_path: Path) -> None:
    log = tmp_path / "child.log"
    ok = spawn(["--version"], log)  # rqd --version: prints and exits
    deaf = _py("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
               "print('up', flush=True); time.sleep(60)", tmp_path)
    assert deaf.stdout is not None and deaf.stdout.readline() == "up\n"
    t0 = time.monotonic()
    codes = stop_all([ok, deaf], timeout=0.5)
    assert time.monotonic() - t0 < 5.0
    assert codes[1] == -9 and deaf.stdout.closed
    assert codes[0] is not None and log.exists()
    assert stop(None) is None


def test_spawn_runs_in_the_folder_with_the_variables_asked_but_keeps_its_tie(
        tmp_path: Path) -> None:
    (tmp_path / "probe_child.py").write_text(
        "import json, os\n"
        "print(json.dumps({'cwd': os.getcwd(), 'x': os.environ.get('RQD_TEST_X')}), "
        "flush=True)\n")
    work = tmp_path / "work"
    work.mkdir()
    # a parent pid of 1 would make the child exit at once ("parent gone"): the tie's wins
    p = spawn([], subprocess.PIPE, module="probe_child", cwd=work,
              env={"PYTHONPATH": str(tmp_path), "RQD_TEST_X": "42", "RQD_PARENT_PID": "1"})
    try:
        assert json_line(p, 20.0) == {"cwd": str(work), "x": "42"}
        assert p.wait(20.0) == 0
    finally:
        stop(p, 5.0)


def test_free_port_is_free_and_port_free_sees_a_bound_one() -> None:
    port = free_port()
    assert port_free(port)
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        assert not port_free(port)
    udp = free_port(socket.SOCK_DGRAM)
    assert port_free(udp, socket.SOCK_DGRAM)


def test_rss_mib_reads_this_process_and_a_child_and_nan_for_none() -> None:
    import math
    import os

    from rqd.runtime.procs import rss_mib

    me = rss_mib()
    assert 5.0 < me < 4096.0 and rss_mib(os.getpid()) == pytest.approx(me, rel=0.2)
    with subprocess.Popen([sys.executable, "-c", "import time; b = bytearray(64 << 20); "
                           "print(1, flush=True); time.sleep(5)"], stdout=subprocess.PIPE) as p:
        assert p.stdout is not None and p.stdout.readline()
        child = rss_mib(p.pid)
        p.kill()
    assert child > 64.0  # the 64 MiB it allocated are resident
    assert math.isnan(rss_mib(2**22 + 12345))  # no such process


# -- process lifetime: children end with their runner, however it ends ----------------------

_CHILD = '''
import json, os, signal, sys, time
if sys.argv[1] == "deaf":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
else:
    def bye(*_):
        print("SIGTERM", file=sys.stderr, flush=True)
        sys.exit(0)
    signal.signal(signal.SIGTERM, bye)
print(json.dumps({"pid": os.getpid(), "pgid": os.getpgid(0)}), flush=True)
time.sleep(60)
'''

_PARENT = '''
import json, sys, threading, time
from pathlib import Path
from rqd.runtime.procs import exit_on_terminated, json_line, spawn, stop
how, log = sys.argv[1], Path(sys.argv[2])
box = []
def start():
    box.append(spawn([how], log, module="lifetime_child"))
if "thread" in sys.argv[3:]:
    th = threading.Thread(target=start)
    th.start(); th.join()
else:
    start()
c = box[0]
with exit_on_terminated("lifetime_parent"):
    try:
        print(json.dumps(json_line(c, 20.0)), flush=True)
        time.sleep(60)
    finally:
        stop(c, 5.0)
'''


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _gone_within(pid: int, seconds: float) -> float | None:
    """How long [s] until ``pid`` stopped running; None if it still runs after ``seconds``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if not _alive(pid):
            return time.monotonic() - t0
        time.sleep(0.02)
    return None


@pytest.fixture
def lifetime(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A child module and a runner script on the children's PYTHONPATH."""
    (tmp_path / "lifetime_child.py").write_text(_CHILD)
    (tmp_path / "lifetime_parent.py").write_text(_PARENT)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    monkeypatch.setenv("RQD_ORPHAN_GRACE", "0.5")
    return tmp_path


def _runner(tmp: Path, how: str, *extra: str) -> tuple[subprocess.Popen[str], int, Path]:
    log = tmp / f"child-{how}-{'-'.join(extra)}.log"
    parent = spawn([how, str(log), *extra], tmp / "parent.log", module="lifetime_parent")
    got = json_line(parent, 30.0)
    pid = int(got["pid"])
    assert got["pgid"] == pid  # the child leads a process group of its own
    assert _alive(pid)
    return parent, pid, log


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_to_a_runner_stops_its_children_as_sigint_would(lifetime: Path, sig: int) -> None:
    parent, child, log = _runner(lifetime, "polite")
    try:
        parent.send_signal(sig)
        assert parent.wait(10.0) == 128 + sig  # its finally ran, then it exited by the signal
        assert not _alive(child)
        assert "SIGTERM" in log.read_text()  # stopped cleanly, not killed
        name = signal.Signals(sig).name
        assert f"lifetime_parent: stopped by {name}" in (lifetime / "parent.log").read_text()
    finally:
        stop_all([parent], 5.0)


@pytest.mark.parametrize("where", ["main", "thread"])
def test_a_child_dies_with_its_sigkilled_runner(lifetime: Path, where: str) -> None:
    # forked from the main thread the kernel's PR_SET_PDEATHSIG sends the SIGTERM; forked
    # from another thread (whose end would fire it early) the child's pidfd watch does
    parent, child, log = _runner(lifetime, "polite", where)
    try:
        parent.kill()
        parent.wait(5.0)
        took = _gone_within(child, 5.0)
        assert took is not None and took < 2.0, took
        assert "SIGTERM" in log.read_text()  # a clean stop
    finally:
        stop_all([parent], 5.0)


def test_a_child_deaf_to_sigterm_is_killed_after_the_grace(lifetime: Path) -> None:
    parent, child, _ = _runner(lifetime, "deaf")
    try:
        parent.kill()
        parent.wait(5.0)
        took = _gone_within(child, 5.0)
        assert took is not None and 0.4 < took < 3.0, took  # RQD_ORPHAN_GRACE = 0.5 s
    finally:
        stop_all([parent], 5.0)


def test_tie_to_parent_needs_the_spawn_environment_and_names_a_bad_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from rqd.runtime.procs import tie_to_parent

    monkeypatch.delenv("RQD_PARENT_PID", raising=False)
    assert tie_to_parent() is False
    monkeypatch.setenv("RQD_PARENT_PID", "not-a-pid")
    with pytest.raises(ProcessError, match="RQD_PARENT_PID"):
        tie_to_parent()
    r = subprocess.run([sys.executable, "-m", "rqd.runtime.child"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "usage" in r.stderr
