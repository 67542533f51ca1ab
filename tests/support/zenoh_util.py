"""Test helpers for Zenoh: free loopback ports and configs that never use multicast."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

from rqd.config.zenoh import Zenoh
from rqd.runtime.procs import (
    ProcessError,
    free_port,  # noqa: F401 (re-exported for the tests)
    json_line,
    spawn,
    stop,
)


def daemon_zenoh(port: int, vid: str = "rq1", **kw: object) -> Zenoh:
    """A daemon-side Zenoh config listening on loopback ``port``."""
    return Zenoh(mode="peer", vehicle_id=vid, listen=(f"tcp/127.0.0.1:{port}",), **kw)


# -- fleet helpers: a router subprocess, a stand-in vehicle subprocess --------------------
# Both start through rqd.runtime.procs.spawn, as every runner's children do: a process group
# of their own, SIGTERM when the test process dies however it dies (PR_SET_PDEATHSIG from the
# main thread, a pidfd watch from any), SIGKILL with their group ORPHAN_GRACE later.

ROOT = Path(__file__).resolve().parents[2]
TESTS = ROOT / "tests"


def read_json_line(proc: subprocess.Popen[str], timeout: float) -> dict[str, object]:
    """The first stdout line of ``proc`` that is a JSON object, within ``timeout`` seconds
    (:func:`rqd.runtime.procs.json_line`); fails the test with the process's stderr otherwise."""
    try:
        return json_line(proc, timeout)
    except ProcessError as e:
        err = ""
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(1.0)
        if proc.poll() is not None and proc.stderr is not None:
            err = proc.stderr.read()
        raise AssertionError(f"{e}; stderr: {err}") from None


def start_router(config: str | os.PathLike[str], listen: str = "tcp/127.0.0.1:0",
                 prefix: tuple[str, ...] = ()) -> tuple[subprocess.Popen[str], dict[str, object]]:
    """``rqd router`` as a child of the test (optionally under ``prefix``, e.g. ip netns exec
    NS, which execs it: the test stays its parent); returns it and its start banner."""
    p = spawn(["--config", str(config), "--listen", listen], subprocess.PIPE,
              module="rqd.cli.router", wrapper=prefix, cwd=ROOT)
    try:
        return p, read_json_line(p, 15.0)
    except BaseException:
        stop_process(p)
        raise


def stop_process(p: subprocess.Popen[str], timeout: float = 5.0) -> int:
    """SIGTERM, then SIGKILL to its process group after ``timeout``
    (:func:`rqd.runtime.procs.stop`); its exit code."""
    stop(p, timeout)
    if p.stderr is not None:
        p.stderr.close()
    return int(p.returncode)


def start_vehicle(config: str | os.PathLike[str], prefix: tuple[str, ...] = (),
                  wait: bool = True) -> subprocess.Popen[str]:
    """A stand-in vehicle (the daemon with test_daemon's StandInIO) as a child of the test
    (this module's ``vehicle`` command, tests/ on its path); returns once its Zenoh API is up
    (``wait``), else at once (then read_json_line it)."""
    path = os.pathsep.join(x for x in (str(TESTS), os.environ.get("PYTHONPATH")) if x)
    p = spawn(["vehicle", str(config)], subprocess.PIPE, module="support.zenoh_util", wrapper=prefix,
              cwd=ROOT, env={"PYTHONPATH": path})
    if not wait:
        return p
    try:
        read_json_line(p, 15.0)
    except BaseException:
        stop_process(p)
        raise
    return p


def _vehicle_main(config: str) -> int:
    import asyncio

    from test_daemon import StandInIO

    from rqd.config import load_config
    from rqd.runtime.daemon import Daemon

    cfg = load_config(config)
    import logging
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(created).3f %(name)s %(message)s")

    async def run() -> str:
        d = Daemon(cfg, StandInIO())
        task = asyncio.create_task(d.run())
        while d.api is None or d.api.session is None:
            if task.done():
                return await task
            await asyncio.sleep(0.01)
        print(json.dumps({"vehicle": cfg.zenoh.vehicle_id, "ready": True}), flush=True)
        return await task

    print(json.dumps({"stopped": asyncio.run(run())}), flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "vehicle":
        sys.exit(_vehicle_main(sys.argv[2]))
    print("usage: python -m support.zenoh_util vehicle CONFIG (tests/ on the path)", file=sys.stderr)
    sys.exit(2)
