"""The daemon's stop signals (rqd.runtime.supervisor): SIGHUP stops it as SIGTERM does (a
terminal closed on ``rqd run``), unless SIGHUP is ignored, as under ``nohup``."""

from __future__ import annotations

import asyncio
import os
import signal

from rqd.runtime.supervisor import Supervisor


def _remove_handlers() -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        loop.remove_signal_handler(sig)


async def test_sighup_stops_the_daemon_cleanly() -> None:
    sup = Supervisor()
    hooks: list[str] = []

    async def hook() -> None:
        hooks.append("servo off")

    sup.on_shutdown("servo", hook)
    sup.install_signal_handlers()
    try:
        task = asyncio.create_task(sup.run())
        await asyncio.sleep(0.01)
        os.kill(os.getpid(), signal.SIGHUP)
        assert await asyncio.wait_for(task, 5) == "signal SIGHUP"
        assert hooks == ["servo off"]
    finally:
        _remove_handlers()


async def test_an_ignored_sighup_stays_ignored() -> None:
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        sup = Supervisor()
        sup.install_signal_handlers()
        try:
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)
            await asyncio.sleep(0.05)
            assert not sup.stop_event.is_set()
        finally:
            _remove_handlers()
    finally:
        signal.signal(signal.SIGHUP, old)
