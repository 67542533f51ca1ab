"""The child processes of real-time runs, benches and tests (``rqd fakes``, ``rqd run``,
``rqd router``, bench workers) and the loopback ports they listen on: start one with its
stderr in a log, read the JSON line it announces itself with, stop it; find a free port;
read a process's resident memory. Every wait has a deadline.

Process lifetime, one way for every runner (:func:`spawn`):

- the runner owns each child's **process group** (the child leads a group of its own, so
  a terminal's Ctrl-C reaches the runner alone and :func:`stop_all` can SIGKILL a child with
  whatever it started);
- the runner ends its children on **SIGTERM and SIGHUP as on SIGINT**: its first
  :func:`spawn` makes those signals raise :class:`Terminated` (a KeyboardInterrupt) in its
  main thread, so every ``finally`` that stops children runs;
- a child **dies with its parent** even when the parent is SIGKILLed: it starts through
  :mod:`rqd.runtime.child`, which asks the kernel for SIGTERM when the parent dies
  (``PR_SET_PDEATHSIG``, Linux; the thread that forked must be the main thread, as it is
  for :func:`spawn` from the main thread) and watches the parent itself (a pidfd): a child
  still alive :data:`ORPHAN_GRACE` seconds after its parent's death is SIGKILLed with its
  group. No ``preexec_fn`` (not safe with threads, and Zenoh's are always running).
"""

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
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import FrameType
from typing import Any

CHILD_MODULE = "rqd.runtime.child"
"""The small wrapper every child starts through: ties it to its parent, then runs the module."""
PARENT_ENV = "RQD_PARENT_PID"
"""Environment variable: the pid of the runner the child must not outlive."""
DEATHSIG_ENV = "RQD_PDEATHSIG"
"""Environment variable: "1" when the child may use PR_SET_PDEATHSIG (forked from the
runner's main thread), "0" when only the pidfd watch applies."""
ORPHAN_GRACE = 10.0
"""s a child whose parent died has to stop cleanly (SIGTERM) before it and its process group
get SIGKILL."""
GRACE_ENV = "RQD_ORPHAN_GRACE"
"""Environment variable: another grace [s] than :data:`ORPHAN_GRACE` (e.g. for a test)."""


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
    """A short name for messages: the module and words after the interpreter (and after
    the :mod:`rqd.runtime.child` wrapper)."""
    args = [str(a) for a in (p.args if isinstance(p.args, list | tuple) else [p.args])]
    if CHILD_MODULE in args:
        return " ".join(args[args.index(CHILD_MODULE) + 1:][:3])
    return " ".join(args[1:4])


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived at a process that owns children: raised in its main thread
    as SIGINT raises KeyboardInterrupt (and caught wherever that is), so that the children are
    stopped on the way out. ``exit_code`` is the shell's 128 + signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _raise_terminated(signum: int, _frame: FrameType | None) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def exit_on_terminated(prog: str) -> Iterator[None]:
    """For a runner's ``__main__``: :class:`Terminated` ends the program with one line on
    stderr and the exit code 128 + signal, not a traceback (``rqd``'s own entry point does
    this for every sub-command)."""
    try:
        yield
    except Terminated as e:
        print(f"{prog}: {e}", file=sys.stderr)
        raise SystemExit(e.exit_code) from None


def stop_children_on_sigterm() -> bool:
    """From now on SIGTERM and SIGHUP raise :class:`Terminated` in the main thread, where
    they still have their default action (a process with handlers of its own, or run under
    ``nohup``, keeps them). Called by :func:`spawn`; idempotent. False when not called from
    the main thread (Python sets handlers only there)."""
    if threading.current_thread() is not threading.main_thread():
        return False
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) == signal.SIG_DFL:
            signal.signal(sig, _raise_terminated)
    return True


def child_command(args: list[str], module: str = "rqd",
                  wrapper: tuple[str, ...] = ()) -> list[str]:
    """The argv of ``python -m module *args`` started as a child tied to this process
    (through :mod:`rqd.runtime.child`), behind ``wrapper`` if given (e.g. ``chrt -f 50``)."""
    return [*wrapper, sys.executable, "-m", CHILD_MODULE, module, *args]


def child_env() -> dict[str, str]:
    """The environment of a child made by :func:`child_command`: this one, unbuffered, with
    the parent's pid (and whether PR_SET_PDEATHSIG applies: only when forked from the main
    thread, since the kernel fires it when the forking *thread* ends)."""
    main = threading.current_thread() is threading.main_thread()
    return dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid()),
                                                      DEATHSIG_ENV: "1" if main else "0"})


def spawn(args: list[str], log: Path | int | None, module: str = "rqd", stdin: bool = False,
          wrapper: tuple[str, ...] = (), cwd: Path | None = None,
          env: Mapping[str, str] | None = None) -> subprocess.Popen[str]:
    """``python -m module *args`` as a child of this runner (see the module's docstring: its
    own process group, dies with this process, stopped on SIGTERM as on SIGINT), stdout a
    pipe, stderr to the file ``log`` (or ``subprocess.PIPE``/``DEVNULL``; None: this
    process's), stdin a pipe if asked, else /dev/null (a child in a process group of its own
    must not read the terminal), behind ``wrapper`` if given (e.g. ``chrt -f 50``), in the
    folder ``cwd`` (None: this one's), with ``env`` added to its environment (the tie's own
    variables win). Call it from the main thread (then PR_SET_PDEATHSIG applies)."""
    stop_children_on_sigterm()
    extra = {k: v for k, v in (env or {}).items() if k not in (PARENT_ENV, DEATHSIG_ENV)}
    cmd, env_ = child_command(args, module, wrapper), {**child_env(), **extra}
    stdin_ = subprocess.PIPE if stdin else subprocess.DEVNULL  # never the terminal's
    if isinstance(log, Path):
        with open(log, "w") as err:
            return subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=stdin_, stderr=err,
                                    text=True, env=env_, process_group=0, cwd=cwd)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=stdin_, stderr=log, text=True,
                            env=env_, process_group=0, cwd=cwd)


def _set_pdeathsig(sig: int) -> bool:
    """PR_SET_PDEATHSIG: the kernel sends ``sig`` to this process when its parent (thread)
    ends. Linux only (False elsewhere, or when prctl refuses)."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _watch_parent(ppid: int, fd: int | None, send_term: bool, grace: float) -> None:
    """Block until the parent ``ppid`` has gone (its pidfd readable, else polling
    getppid()), then SIGTERM this process (unless the kernel does, by PR_SET_PDEATHSIG) and,
    should it still run ``grace`` seconds later, SIGKILL its process group (itself alone if
    it leads none)."""
    if fd is not None:
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while not sel.select():
                pass
        os.close(fd)
    else:
        while os.getppid() == ppid:
            time.sleep(0.5)
    if send_term:
        os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace)
    if os.getpgid(0) == os.getpid():
        os.killpg(os.getpid(), signal.SIGKILL)
    os.kill(os.getpid(), signal.SIGKILL)


def tie_to_parent() -> bool:
    """In a child made by :func:`spawn` (:mod:`rqd.runtime.child` calls it before the
    module runs): end this process when its parent ends, at once if it already has. False
    when this process was not started so (nothing to tie to). The parent's variables are
    removed from the environment, so this process's own children are not tied to it."""
    parent = os.environ.pop(PARENT_ENV, None)
    deathsig = os.environ.pop(DEATHSIG_ENV, "0") == "1"
    if parent is None:
        return False
    try:
        ppid = int(parent)
        grace = float(os.environ.get(GRACE_ENV, ORPHAN_GRACE))
    except ValueError as e:
        raise ProcessError(f"bad {PARENT_ENV} or {GRACE_ENV} in the environment: {e}") from None
    kernel = deathsig and _set_pdeathsig(signal.SIGTERM)
    fd: int | None = None
    with contextlib.suppress(AttributeError, OSError):
        fd = os.pidfd_open(ppid)
    if os.getppid() != ppid:  # the parent died before the tie held: follow it now
        if fd is not None:
            os.close(fd)
        print(f"rqd: parent {ppid} gone before start-up; exiting", file=sys.stderr)
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(ppid, fd, not kernel, grace),
                     name="rqd-parent-watch", daemon=True).start()
    return True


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
    process group, and what a child left in its group when it exited gets SIGKILL too.
    Their pipes are closed; the exit codes in order."""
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
        else:  # a group it led outlives it only with leftovers in it (ESRCH otherwise)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
        for f in (p.stdin, p.stdout):
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()
    return [p.returncode for p in procs]
