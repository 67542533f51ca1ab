"""``rqd fleet`` and ``rqd fleet watch``: the vehicles alive, from Zenoh alone.

Discovery is only the vehicles' liveliness tokens (``rqd/*/alive``); mode, battery and link
health come from each one's latest state (``rqd/<vid>/state``). Through a router with access
control, an operator sees only the vehicles its policy lets it observe.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from rqd.cli.remote import add_common, connect_arg, zenoh_cfg
from rqd.config import ConfigError
from rqd.net.session import key

LINKS = ("fc", "servo", "rotors")


def vehicle_of(key_expr: str) -> str | None:
    """The vehicle id of a key ``rqd/<vid>/...`` (None for anything else)."""
    parts = key_expr.split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == "rqd" and parts[1] else None


def fleet_row(vid: str, state: dict[str, Any] | None, age: float | None) -> dict[str, Any]:
    """One vehicle's summary: mode, armed, battery, link health; ``age`` [s] since its last
    state arrived here (None: no state seen yet)."""
    row: dict[str, Any] = {"vehicle": vid, "mode": None, "armed": None, "battery_v": None,
                           "battery_remaining": None, "links": {}, "failsafes": [],
                           "state_age_s": None if age is None else round(age, 3)}
    if not state:
        return row
    mode = state.get("mode")
    sub = state.get("substate")
    row["mode"] = f"{mode}/{sub}" if mode and sub else mode
    row["armed"] = state.get("armed")
    bat = state.get("battery")
    if isinstance(bat, dict):
        row["battery_v"] = bat.get("voltage")
        row["battery_remaining"] = bat.get("remaining")
    health = state.get("health")
    if isinstance(health, dict):
        row["links"] = {n: bool(h.get("ok")) for n, h in health.items() if isinstance(h, dict)}
    fs = state.get("failsafes")
    row["failsafes"] = list(fs) if isinstance(fs, list) else []
    return row


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a fixed-width text table."""
    head = f"{'VEHICLE':<12} {'MODE':<24} {'ARMED':<5} {'BATTERY':<12} {'LINKS':<28} AGE"
    lines = [head]
    for r in rows:
        def num(v: Any, fmt: str) -> str:
            return format(v, fmt) if isinstance(v, int | float) else "-"

        bat = f"{num(r['battery_v'], '.1f')}V {num(r['battery_remaining'], '.0%')}"
        links = " ".join(f"{n}:{'ok' if ok else 'LOST'}" for n, ok in r["links"].items()) or "-"
        armed = "-" if r["armed"] is None else ("yes" if r["armed"] else "no")
        age = "no state" if r["state_age_s"] is None else f"{r['state_age_s']:.1f}s"
        lines.append(f"{r['vehicle']:<12} {r['mode'] or '-'!s:<24} {armed:<5} {bat:<12} "
                     f"{links:<28} {age}")
    if not rows:
        lines.append("(no vehicle alive)")
    return "\n".join(lines)


@dataclass
class FleetView:
    """What an operator knows of the fleet, fed from Zenoh threads (thread-safe)."""

    clock: Callable[[], float] = time.monotonic
    alive: set[str] = field(default_factory=set)
    states: dict[str, tuple[float, dict[str, Any]]] = field(default_factory=dict)
    changes: list[tuple[str, str]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _cv: threading.Condition = field(init=False)

    def __post_init__(self) -> None:
        self._cv = threading.Condition(self._lock)

    def on_alive(self, vid: str, up: bool) -> None:
        """A liveliness token appeared (``up``) or went away."""
        with self._cv:
            if up and vid not in self.alive:
                self.alive.add(vid)
                self.changes.append(("alive", vid))
            elif not up and vid in self.alive:
                self.alive.discard(vid)
                self.changes.append(("gone", vid))
            self._cv.notify_all()

    def on_state(self, vid: str, state: dict[str, Any]) -> None:
        """A state message of ``vid`` arrived."""
        with self._cv:
            self.states[vid] = (self.clock(), state)
            self._cv.notify_all()

    def take_changes(self) -> list[tuple[str, str]]:
        """Liveliness changes since the last call, oldest first: ("alive"|"gone", vid)."""
        with self._cv:
            out, self.changes = self.changes, []
            return out

    def rows(self) -> list[dict[str, Any]]:
        """One row per vehicle alive, sorted by id."""
        now = self.clock()
        with self._cv:
            out = []
            for vid in sorted(self.alive):
                seen = self.states.get(vid)
                out.append(fleet_row(vid, seen[1] if seen else None,
                                     now - seen[0] if seen else None))
            return out

    def wait(self, pred: Callable[[FleetView], bool], timeout: float) -> bool:
        """Wait until ``pred(self)`` holds (called with the lock held)."""
        with self._cv:
            return self._cv.wait_for(lambda: pred(self), timeout)


def follow(session: Any, view: FleetView) -> list[Any]:
    """Feed ``view`` from ``session``: liveliness of rqd/*/alive (current tokens included) and
    every state. Returns the subscribers (undeclare them when done)."""
    def on_token(sample: Any) -> None:
        vid = vehicle_of(str(sample.key_expr))
        if vid is not None:
            view.on_alive(vid, sample.kind == zenoh.SampleKind.PUT)

    def on_state(sample: Any) -> None:
        vid = vehicle_of(str(sample.key_expr))
        if vid is None:
            return
        with contextlib.suppress(ValueError):
            body = json.loads(sample.payload.to_bytes())
            if isinstance(body, dict):
                view.on_state(vid, body)

    return [session.liveliness().declare_subscriber(key("*", "alive"), on_token, history=True),
            session.declare_subscriber(key("*", "state"), on_state)]


def register(sub: Any) -> None:
    """Add ``fleet`` (``rqd fleet`` lists, ``rqd fleet watch`` follows)."""
    p = sub.add_parser("fleet", help="the vehicles alive with mode, battery and link health; "
                                     "`rqd fleet watch` follows them")
    p.add_argument("action", nargs="?", choices=("list", "watch"), default="list",
                   help="list (default) or watch")
    p.add_argument("--json", action="store_true",
                   help="list: one JSON array; watch: one JSON object per line")
    p.add_argument("--wait", type=float, default=1.0,
                   help="list: seconds to wait for the vehicles' tokens and states")
    p.add_argument("--duration", type=float, default=None,
                   help="watch: stop after this many seconds")
    p.add_argument("--rate", type=float, default=1.0, help="watch: updates per second")
    add_common(p)
    p.set_defaults(func=fleet)


def fleet(args: argparse.Namespace) -> int:
    """List or watch; exit 0 (1 for a list with no vehicle, 2 on bad usage)."""
    from rqd.net.client import Client

    try:
        z = zenoh_cfg(args)
    except ConfigError as e:
        print(f"rqd fleet: {e}", file=sys.stderr)
        return 2
    if args.rate <= 0 or args.wait < 0:
        print("rqd fleet: --rate must be > 0 and --wait >= 0", file=sys.stderr)
        return 2
    view = FleetView()
    with Client(z, connect=connect_arg(args)) as c:
        subs = follow(c.session, view)
        try:
            if args.action == "list":
                return _list(args, view)
            return _watch(args, view)
        except KeyboardInterrupt:
            return 0
        finally:
            for s in subs:
                with contextlib.suppress(Exception):
                    s.undeclare()


def _list(args: argparse.Namespace, view: FleetView) -> int:
    # tokens come at once; give each vehicle alive the time for one state
    view.wait(lambda v: bool(v.alive) and all(x in v.states for x in v.alive), args.wait)
    rows = view.rows()
    print(json.dumps(rows) if args.json else format_table(rows), flush=True)
    return 0 if rows else 1


def _watch(args: argparse.Namespace, view: FleetView) -> int:
    end = None if args.duration is None else time.monotonic() + args.duration
    while end is None or time.monotonic() < end:
        period = 1.0 / args.rate
        time.sleep(period if end is None else max(0.0, min(period, end - time.monotonic())))
        changes = view.take_changes()
        rows = view.rows()
        if args.json:
            for what, vid in changes:
                print(json.dumps({"event": what, "vehicle": vid}), flush=True)
            print(json.dumps({"t": time.time(), "vehicles": rows}), flush=True)
        else:
            for what, vid in changes:
                print(f"[{time.strftime('%H:%M:%S')}] {vid} {what}", flush=True)
            print(format_table(rows) + "\n", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m rqd.cli.fleet``: the same as ``rqd fleet``."""
    p = argparse.ArgumentParser(prog="rqd")
    sub = p.add_subparsers()
    register(sub)
    args = p.parse_args(["fleet", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
