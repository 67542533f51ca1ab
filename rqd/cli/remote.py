"""``rqd cmd`` and ``rqd watch``: a remote user's commands and live view over Zenoh."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

from rqd.config import ConfigError, load_config
from rqd.config.zenoh import Zenoh
from rqd.net.client import Client
from rqd.runtime.secrets import SecretFileError


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", metavar="ID", help="vehicle id (default: the config's)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint of the daemon or a router, e.g. tcp/127.0.0.1:7447 "
                        "(default: the config's listen endpoints)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="config whose [zenoh] section to use (default: the bundled sim.toml)")


def register(sub: Any) -> None:
    """Add ``cmd`` and ``watch``."""
    c = sub.add_parser("cmd", help="send one command to a vehicle; prints the reply as JSON")
    c.add_argument("verb", metavar="VERB",
                   help="arm, disarm, takeoff, land, goto, transition, roll, stop, status, ...")
    c.add_argument("args", nargs="*", metavar="ARG",
                   help="a JSON object, or KEY=VALUE pairs (VALUE parsed as JSON when it can be)")
    c.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the reply")
    add_common(c)
    c.set_defaults(func=cmd)
    w = sub.add_parser("watch", help="live state of a vehicle, human readable")
    w.add_argument("--json", action="store_true", help="one JSON state per line instead")
    w.add_argument("--events", action="store_true", help="print events too")
    w.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    w.add_argument("--rate", type=float, default=5.0, help="screen updates per second")
    add_common(w)
    w.set_defaults(func=watch)


def parse_args_payload(items: list[str]) -> dict[str, Any]:
    """A command's arguments from a JSON object or KEY=VALUE words."""
    if len(items) == 1 and items[0].lstrip().startswith("{"):
        obj = json.loads(items[0])
        if not isinstance(obj, dict):
            raise ValueError("the JSON arguments must be an object")
        return obj
    out: dict[str, Any] = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k:
            raise ValueError(f"argument {it!r}: expected KEY=VALUE or one JSON object")
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def zenoh_cfg(args: argparse.Namespace) -> Zenoh:
    if args.config is None:
        from rqd.config import bundled_config_dir
        args.config = str(bundled_config_dir() / "sim.toml")
    z = load_config(args.config).zenoh
    if args.vehicle:
        z = z.model_copy(update={"vehicle_id": args.vehicle})
    return z


def connect_arg(args: argparse.Namespace) -> tuple[str, ...] | None:
    return tuple(args.connect) if args.connect else None


def cmd(args: argparse.Namespace) -> int:
    """Send one command; exit 0 when ok, 1 when refused or unanswered, 2 on bad usage."""
    try:
        payload = parse_args_payload(args.args)
    except ValueError as e:
        print(f"rqd cmd: {e}", file=sys.stderr)
        return 2
    try:
        z = zenoh_cfg(args)
    except ConfigError as e:
        print(f"rqd cmd: {e}", file=sys.stderr)
        return 2
    try:
        c = Client(z, connect=connect_arg(args))
    except SecretFileError as e:
        print(f"rqd cmd: {e}", file=sys.stderr)
        return 2
    with c:
        reply = c.command(args.verb, payload, timeout=args.timeout)
    print(json.dumps(reply, indent=None))
    return 0 if reply.get("ok") is True else 1


def format_state(s: dict[str, Any]) -> str:
    """One human-readable line of a state message."""
    def f(v: Any, nd: int = 2) -> str:
        if isinstance(v, int | float):
            return f"{v:.{nd}f}"
        if isinstance(v, list):
            return "[" + " ".join(f(x, nd) for x in v) + "]"
        return str(v)

    bat = s.get("battery", {})
    health = s.get("health", {})
    links = " ".join(f"{k}:{'ok' if h.get('ok') else 'LOST'}" for k, h in health.items()
                     if isinstance(h, dict))
    mode = s.get("mode", "?") + ("/" + s["substate"] if s.get("substate") else "")
    return (f"t={f(s.get('t'), 1)} {mode:<24} pos={f(s.get('position'))} "
            f"att={f(s.get('attitude'))} bat={f(bat.get('voltage'), 1)}V "
            f"{f(bat.get('remaining'), 2)} {links}")


def watch(args: argparse.Namespace) -> int:
    """Follow a vehicle's state until interrupted or --duration passes."""
    try:
        z = zenoh_cfg(args)
    except ConfigError as e:
        print(f"rqd watch: {e}", file=sys.stderr)
        return 2
    latest: list[dict[str, Any]] = []
    lock = threading.Lock()
    seen = [0]

    def on_state(s: dict[str, Any]) -> None:
        with lock:
            seen[0] += 1
            if args.json:
                print(json.dumps(s), flush=True)
            latest[:] = [s]

    def on_event(e: dict[str, Any]) -> None:
        print(f"\n[{e.get('level', '?')}] {e.get('kind', '?')}: {e.get('message', '')}",
              flush=True)

    end = None if args.duration is None else time.monotonic() + args.duration
    tty = sys.stdout.isatty()
    try:
        client = Client(z, connect=connect_arg(args))
    except SecretFileError as e:
        print(f"rqd watch: {e}", file=sys.stderr)
        return 2
    with client as c:
        c.on_state(on_state)
        if args.events:
            c.on_event(on_event)
        try:
            while end is None or time.monotonic() < end:
                time.sleep(1.0 / args.rate)
                if args.json:
                    continue
                with lock:
                    s = latest[0] if latest else None
                if s is None:
                    line = f"waiting for rqd/{z.vehicle_id}/state ..."
                else:
                    line = format_state(s)
                print(("\r\x1b[K" + line) if tty else line, end="" if tty else "\n", flush=True)
        except KeyboardInterrupt:
            pass
    if tty:
        print()
    if seen[0] == 0:
        print(f"rqd watch: no state from vehicle {z.vehicle_id!r}", file=sys.stderr)
        return 1
    return 0
