"""ArduCopter SITL with its own physics (``--model quad``) for the FC-side tests (marker sitl).

One SITL per test: a fresh temporary working directory holding ``scripts/rqd_rotors.lua`` and
ArduPilot's MAVLink Lua modules, free ports (``-I`` picks a block of ten TCP ports, checked
free; ``--sim-port-in/out`` free UDP ports), ``drivers/ardupilot/rqd.parm`` after ArduPilot's
``copter.parm`` as defaults, and the process group killed on every exit path.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PARM = ROOT / "drivers" / "ardupilot" / "rqd.parm"
SCRIPT = ROOT / "drivers" / "ardupilot" / "rqd_rotors.lua"
HOME = "-35.363261,149.165230,584,353"
TCP_BASE = 5760
"""SITL's first serial port is TCP 5760 + 10 * instance."""


def sitl_binary() -> Path:
    """The SITL binary from RQD_SITL, or skip the test saying why."""
    env = os.environ.get("RQD_SITL")
    if not env:
        pytest.skip("RQD_SITL is not set (path of an ArduCopter SITL binary, e.g. "
                    "../shared/sitl/arducopter)")
    path = Path(env)
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.skip(f"RQD_SITL={env} is not an executable file")
    return path


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_instance() -> int:
    for inst in range(20, 200):
        if all(_port_free(TCP_BASE + 10 * inst + k, socket.SOCK_STREAM) for k in range(4)):
            return inst
    raise RuntimeError("no free block of SITL TCP ports")


class Sitl:
    """A running SITL: its MAVLink TCP port and working directory."""

    def __init__(self, proc: subprocess.Popen[bytes], port: int, workdir: Path) -> None:
        self.proc = proc
        self.port = port
        self.workdir = workdir

    def log(self) -> str:
        """SITL's own output so far (for failure messages)."""
        return (self.workdir / "sitl.log").read_text(errors="replace")[-3000:]


@contextlib.contextmanager
def run_sitl(tmp: Path, *, speedup: float = 3.0, extra_defaults: str = "",
             with_script: bool = True, with_modules: bool = True) -> Iterator[Sitl]:
    """Start SITL in ``tmp`` and yield it; kill its process group on the way out."""
    binary = sitl_binary()
    scripts = tmp / "scripts"
    (scripts / "modules").mkdir(parents=True)
    if with_script:
        shutil.copy(SCRIPT, scripts / SCRIPT.name)
    if with_script and with_modules:
        shutil.copytree(binary.parent / "scripts" / "modules" / "MAVLink",
                        scripts / "modules" / "MAVLink")
    defaults = [str(binary.parent / "defaults" / "copter.parm"), str(PARM)]
    if extra_defaults:
        (tmp / "extra.parm").write_text(extra_defaults)
        defaults.append(str(tmp / "extra.parm"))
    inst = _free_instance()
    cmd = [str(binary), "--model", "quad", "--speedup", f"{speedup:g}", "-I", str(inst),
           "--defaults", ",".join(defaults), "--home", HOME, "--serial0", "tcp:0", "-w",
           "--sim-port-in", str(_free_udp()), "--sim-port-out", str(_free_udp())]
    with open(tmp / "sitl.log", "wb") as out:
        proc = subprocess.Popen(cmd, cwd=tmp, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        port = TCP_BASE + 10 * inst
        deadline = time.monotonic() + 15.0
        while True:
            if proc.poll() is not None:
                raise RuntimeError("SITL exited: " + (tmp / "sitl.log").read_text()[-2000:])
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError(f"SITL serves no TCP {port} after 15 s")
            time.sleep(0.1)
        yield Sitl(proc, port, tmp)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
