"""``rqd fakes``: the hardware-in-the-loop fakes and the plant alone, in real time, for any
client. The first line on stdout is one JSON object naming the endpoints."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from rqd.config import ConfigError, bundled_config_dir, load_config
from rqd.drivers.fake.world import World
from rqd.sim.scenario import Start, load_scenario


def register(sub: Any) -> None:
    """Add ``fakes``."""
    p = sub.add_parser("fakes", help="the fake flight controller, servo and plant, real time")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="config (default: the bundled sim.toml)")
    p.add_argument("--scenario", default=None, metavar="NAME",
                   help="take the world and starting pose from this scenario")
    p.add_argument("--truth", metavar="ENDPOINT", default=None,
                   help="publish the plant's ground truth on rqd/<vid>/sim/truth from a Zenoh "
                        "peer listening on ENDPOINT (e.g. tcp/127.0.0.1:7450)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; exit 1 if the plant thread fails, 2 on a bad config."""
    from rqd.sim.rig import FakeHardware

    path = args.config or str(bundled_config_dir() / "sim.toml")
    try:
        cfg = load_config(path)
        sc = load_scenario(args.scenario) if args.scenario else None
    except ConfigError as e:
        for p in e.problems:
            print(f"rqd fakes: {e.source}: {p}", file=sys.stderr)
        return 2
    try:
        hw = FakeHardware(cfg, world=sc.world if sc else World(),
                          start=sc.start if sc else Start(), truth_listen=args.truth)
        hw.start_all()
    except OSError as e:
        print(f"rqd fakes: cannot open the fakes' ports (fc udp {cfg.fakes.fc_port}, servo tcp "
              f"{cfg.fakes.servo_port}): {e}", file=sys.stderr)
        return 1
    print(json.dumps(hw.endpoints()), flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    runner, seen = hw.runner, 0
    try:
        while not stop.wait(0.2):
            if hw.error is not None:
                print(f"rqd fakes: plant thread failed: {hw.error!r}", file=sys.stderr)
                return 1
            if runner.stalls > seen:  # the host starved the plant: say so where logs go
                seen = runner.stalls
                t, behind = runner.last_stall
                print(f"rqd fakes: the plant fell {behind:.3f} s behind real time at plant "
                      f"t = {t:.2f} s and skipped ahead (stall {seen}); the vehicle stood "
                      "still meanwhile", file=sys.stderr, flush=True)
    finally:
        hw.stop_all()
        if runner.stalls:
            print(f"rqd fakes: {runner.stalls} stalls, the longest {runner.longest_stall:.3f} "
                  "s", file=sys.stderr)
    return 0
