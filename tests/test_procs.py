"""rqd.runtime.procs: the child-process helpers every real-time run, bench and test uses."""

from __future__ import annotations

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
