"""Supervisor: restarts with backoff, gives up on a critical task, clean shutdown hooks."""

from __future__ import annotations

import asyncio
import os
import signal

from rqd.runtime.supervisor import Supervisor


async def test_restarts_failing_task_and_runs_hooks_in_order() -> None:
    sup = Supervisor(backoff_initial=0.01, backoff_max=0.02)
    runs = []
    order = []

    async def flaky() -> None:
        runs.append(1)
        raise RuntimeError("boom")

    async def steady() -> None:
        await asyncio.sleep(3600)

    async def hook(name: str) -> None:
        order.append(name)

    sup.add("flaky", flaky)
    sup.add("steady", steady)
    sup.on_shutdown("servo", lambda: hook("servo"))
    sup.on_shutdown("log", lambda: hook("log"))
    task = asyncio.create_task(sup.run())
    await asyncio.sleep(0.2)
    st = sup.status()
    assert st["steady"]["running"] and st["flaky"]["restarts"] >= 3
    assert "boom" in str(st["flaky"]["last_error"])
    sup.stop("test")
    assert await task == "test"
    assert order == ["servo", "log"]


async def test_critical_task_stops_the_daemon() -> None:
    sup = Supervisor(backoff_initial=0.001, backoff_max=0.001, max_restarts=2)

    async def broken() -> None:
        raise OSError("no bus")

    sup.add("servo", broken, critical=True)
    reason = await asyncio.wait_for(sup.run(), 5)
    assert "servo failed 3 times" in reason and "no bus" in reason


async def test_hook_failure_does_not_block_the_next() -> None:
    sup = Supervisor(hook_timeout=0.05)
    done = []

    async def hangs() -> None:
        await asyncio.sleep(10)

    async def ok() -> None:
        done.append(True)

    sup.on_shutdown("hangs", hangs)
    sup.on_shutdown("ok", ok)
    sup.stop()
    await sup.run()
    assert done == [True]


async def test_sigterm_stops() -> None:
    sup = Supervisor()
    sup.install_signal_handlers()
    task = asyncio.create_task(sup.run())
    await asyncio.sleep(0.01)
    os.kill(os.getpid(), signal.SIGTERM)
    assert await asyncio.wait_for(task, 5) == "signal SIGTERM"
    asyncio.get_running_loop().remove_signal_handler(signal.SIGTERM)
    asyncio.get_running_loop().remove_signal_handler(signal.SIGINT)
