"""The child processes of real-time runs, benches and tests (``rqd fakes``, ``rqd run``,
``rqd router``, bench workers) and the loopback ports they listen on: start one with its
stderr in a log, read the JSON line it announces itself with, stop it; find a free port;
read a process's resident memory. Every wait has a deadline."""

from __future__ import annotations

import contextlib
import json
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port free a moment ago (TCP or UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    """Whether ``port`` on 127.0.0.1 can be bound now."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_mib(pid: int | str = "self") -> float:
    """Resident memory of process ``pid`` [MiB] (/proc/<pid>/statm: one short read, cheap
    enough for the daemon's loop); nan when the process is gone or there is no /proc."""
    try:
        with open(f"/proc/{pid}/statm", "rb") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return math.nan
    return pages * _PAGE / 2**20


class ProcessError(RuntimeError):
    """A child did not say what it should have in time, or exited first."""


def name(p: subprocess.Popen[str]) -> str:
    """A short name for messages: the words after the interpreter."""
    args = p.args if isinstance(p.args, list | tuple) else [p.args]
    return " ".join(str(a) for a in args[1:4])


def spawn(args: list[str], log: Path, module: str = "rqd", stdin: bool = False,
          wrapper: tuple[str, ...] = ()) -> subprocess.Popen[str]:
    """``python -m module *args`` in a session of its own, stdout a pipe, stderr to ``log``
    (``stdin`` a pipe too if asked), behind ``wrapper`` if given (e.g. ``chrt -f 50``)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log, "w") as err:
        return subprocess.Popen([*wrapper, sys.executable, "-m", module, *args],
                                stdout=subprocess.PIPE,
                                stdin=subprocess.PIPE if stdin else None, stderr=err,
                                text=True, env=env, start_new_session=True)


def _line(p: subprocess.Popen[str], timeout: float) -> bytes | None:
    """The next stdout line of ``p`` as bytes (b"" at end of file), None if none within
    ``timeout`` [s]. Reads the pipe a byte at a time so that nothing past the newline is
    taken from it: a buffered reader would swallow the next lines into its buffer, where
    select() cannot see them, and whoever reads the pipe later keeps what follows."""
    if p.stdout is None:
        return b""
    fd = p.stdout.fileno()
    end = time.monotonic() + timeout
    buf = bytearray()
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while True:
            left = end - time.monotonic()
            if left <= 0 or not sel.select(left):
                return None
            b = os.read(fd, 1)
            buf += b
            if not b or b == b"\n":
                return bytes(buf)


def first_line(p: subprocess.Popen[str], timeout: float) -> str:
    """The next line ``p`` writes to stdout within ``timeout`` [s] ("" if none: it said
    nothing in time or exited)."""
    line = _line(p, timeout)
    return "" if line is None else line.decode("utf-8", errors="replace")


def json_line(p: subprocess.Popen[str], timeout: float) -> dict[str, Any]:
    """The first stdout line of ``p`` that is a JSON object, within ``timeout`` [s]; other
    lines are skipped. ProcessError names the process when it exits or stays silent."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        raw = _line(p, left)
        if raw is None:
            break
        if not raw:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(1.0)
            raise ProcessError(f"{name(p)} exited ({p.poll()}) before saying anything")
        line = raw.decode("utf-8", errors="replace")
        if line.lstrip().startswith("{"):
            try:
                out: dict[str, Any] = json.loads(line)
            except ValueError as e:
                raise ProcessError(f"{name(p)} said {line[:200]!r}: not JSON ({e})") from None
            return out
    raise ProcessError(f"no JSON line from {name(p)} within {timeout:g} s")


def stop(p: subprocess.Popen[str] | None, timeout: float = 10.0) -> int | None:
    """:func:`stop_all` of one; None for no process."""
    return None if p is None else stop_all([p], timeout)[0]


def stop_all(procs: list[subprocess.Popen[str]], timeout: float = 10.0) -> list[int | None]:
    """SIGTERM to all at once; whichever still runs after ``timeout`` [s] gets SIGKILL to its
    process group. Their pipes are closed; the exit codes in order."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    end = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                p.kill()
            p.wait(5)
        for f in (p.stdin, p.stdout):
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()
    return [p.returncode for p in procs]
