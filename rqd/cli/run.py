"""``rqd run --config FILE``: the daemon, with the real drivers the config names (what systemd
starts). Exit 0 on a clean stop (SIGTERM/SIGINT), 1 when it had to stop on a failure, 2 on a
bad config."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path
from typing import Any

from rqd.config import ConfigError, load_config
from rqd.runtime.secrets import SecretFileError, check_config_secrets


def register(sub: Any) -> None:
    """Add ``run``."""
    p = sub.add_parser("run", help="the daemon: real drivers as the config names them")
    p.add_argument("--config", required=True, metavar="FILE", help="e.g. configs/jetson.toml")
    p.add_argument("--log", default=None, metavar="FILE.mcap",
                   help="flight log path (default: logging.directory/rqd-DATE.mcap)")
    p.set_defaults(func=run)


def setup_logging(level: str) -> None:
    """Console logging (journald picks up stderr under systemd)."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)


async def _main(cfg: Any, log_path: Path | None) -> str:
    from rqd.runtime.clock import MonotonicClock, RelativeClock
    from rqd.runtime.daemon import Daemon
    from rqd.runtime.hardware import DriverIO

    clock = RelativeClock(MonotonicClock())
    io = DriverIO(cfg, clock.now)
    d = Daemon(cfg, io, clock=clock, log_path=log_path)
    return await d.run()


def run(args: argparse.Namespace) -> int:
    """Run until stopped."""
    try:
        cfg = load_config(args.config)
        check_config_secrets(cfg)  # before any driver starts
    except ConfigError as e:
        for p in e.problems:
            print(f"rqd run: {args.config}: {p}", file=sys.stderr)
        return 2
    except SecretFileError as e:
        print(f"rqd run: {args.config}: {e}", file=sys.stderr)
        return 2
    setup_logging(cfg.logging.level)
    reason = asyncio.run(_main(cfg, Path(args.log) if args.log else None))
    logging.getLogger("rqd").info("stopped: %s", reason)
    return 0 if reason.startswith("signal") or reason == "stop requested" else 1
