"""``rqd router --config FILE``: the fleet's Zenoh router (see rqd.net.router).

Prints one JSON line when it listens (its id, the endpoints with ports resolved, auth and
access control), runs until SIGINT/SIGTERM, closes cleanly. Exit 0 on a clean stop, 1 when
Zenoh cannot start (e.g. a port in use), 2 on a bad config.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from rqd.config import ConfigError, load_config


def register(sub: Any) -> None:
    """Add ``router``."""
    p = sub.add_parser("router", help="the fleet's Zenoh router (auth and access control "
                                      "from the config's [zenoh] section)")
    p.add_argument("--config", required=True, metavar="FILE", help="e.g. configs/router.toml")
    p.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="listen here instead of the config's zenoh.listen (repeatable)")
    p.add_argument("--zenohd-config", action="store_true",
                   help="print the equivalent zenohd config (JSON) and exit")
    p.set_defaults(func=router)


def router(args: argparse.Namespace) -> int:
    """Run the router until a signal."""
    from rqd.net.router import Router, zenohd_config

    try:
        z = load_config(args.config).zenoh
        if args.listen:
            z = z.model_validate({**z.model_dump(), "listen": tuple(args.listen)})
    except ConfigError as e:
        for p in e.problems:
            print(f"rqd router: {args.config}: {p}", file=sys.stderr)
        return 2
    except ValueError as e:  # a bad --listen
        print(f"rqd router: {e}", file=sys.stderr)
        return 2
    if args.zenohd_config:
        print(json.dumps(zenohd_config(z), indent=2))
        return 0
    stop = threading.Event()
    got: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        got.append(signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            r = Router(z)
        except ValueError as e:
            print(f"rqd router: {e}", file=sys.stderr)
            return 2
        except Exception as e:  # zenoh.ZError: bad endpoint, port in use, unreadable TLS file
            print(f"rqd router: zenoh could not start: {e}", file=sys.stderr)
            return 1
        try:
            print(json.dumps(r.banner()), flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            r.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print(f"rqd router: stopped ({got[0] if got else 'done'})", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rqd.cli.router``: the same as ``rqd router``."""
    p = argparse.ArgumentParser(prog="rqd")
    sub = p.add_subparsers()
    register(sub)
    args = p.parse_args(["router", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
