"""``rqd fakes``: the hardware-in-the-loop fakes and the plant alone, in real time, for any
client. The first line on stdout is one JSON object naming the endpoints. ``--fc sitl`` puts
ArduCopter SITL in the fake flight controller's place, flying the same plant (its MAVLink
port is then the ``fc`` endpoint, ``tcpout://127.0.0.1:PORT``)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from rqd.config import Config, ConfigError, bundled_config_dir, load_config, parse_config
from rqd.drivers.fake.sitl import SitlError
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
    p.add_argument("--fc", choices=("fake", "sitl"), default=None,
                   help="the flight controller: rqd's fake ArduCopter, or ArduCopter SITL "
                        "(fakes.sitl.binary or $RQD_SITL) flying the plant (default: the "
                        "config's fakes.fc)")
    p.add_argument("--speedup", type=float, default=None, metavar="X",
                   help="with --fc sitl: run at most X times real time (fakes.sitl.speedup)")
    p.set_defaults(func=run)


def with_fc(cfg: Config, fc: str | None, speedup: float | None = None) -> Config:
    """``cfg`` with ``fakes.fc`` (and ``fakes.sitl.speedup``) set from the command line;
    ConfigError names a bad value."""
    if fc is None and speedup is None:
        return cfg
    data = cfg.model_dump(mode="json")
    if fc is not None:
        data["fakes"]["fc"] = fc
    if speedup is not None:
        data["fakes"]["sitl"]["speedup"] = speedup
    return parse_config(data, "the command line")


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; exit 1 if the plant thread fails, 2 on a bad config."""
    from rqd.sim.rig import FakeHardware

    path = args.config or str(bundled_config_dir() / "sim.toml")
    try:
        cfg = with_fc(load_config(path), args.fc, args.speedup)
        sc = load_scenario(args.scenario) if args.scenario else None
    except ConfigError as e:
        for p in e.problems:
            print(f"rqd fakes: {e.source}: {p}", file=sys.stderr)
        return 2
    try:
        hw = FakeHardware(cfg, world=sc.world if sc else World(),
                          start=sc.start if sc else Start(), truth_listen=args.truth)
    except SitlError as e:
        print(f"rqd fakes: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"rqd fakes: cannot open the fakes' ports (fc udp {cfg.fakes.fc_port}, servo tcp "
              f"{cfg.fakes.servo_port}): {e}", file=sys.stderr)
        return 1
    try:
        hw.start_all()
    except (OSError, SitlError) as e:
        hw.stop_all()
        print(f"rqd fakes: cannot start the fakes (fc {cfg.fakes.fc} port "
              f"{cfg.fakes.fc_port}, servo tcp {cfg.fakes.servo_port}): {e}", file=sys.stderr)
        return 1
    print(json.dumps(hw.endpoints()), flush=True)
    if hw.sitl is not None and hw.sitl.params_unknown:
        print("rqd fakes: parameters of the parameter files that this SITL does not have: "
              + ", ".join(hw.sitl.params_unknown), file=sys.stderr, flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    runner, seen = hw.runner, 0
    try:
        while not stop.wait(0.2):
            if hw.error is not None:
                print(f"rqd fakes: plant thread failed: {hw.error}", file=sys.stderr)
                return 1
            if runner.stalls > seen:  # the host starved the plant: say so where logs go
                seen = runner.stalls
                t, behind = runner.last_stall
                print(f"rqd fakes: the plant fell {behind:.3f} s behind real time at plant "
                      f"t = {t:.2f} s and skipped ahead (stall {seen}); the vehicle stood "
                      "still meanwhile", file=sys.stderr, flush=True)
    finally:
        if hw.sitl is not None:
            sim, wall = hw.sitl.bridge.speed()
            if wall > 0.0:
                print(f"rqd fakes: SITL ran at {sim / wall:.3f} of real time ({sim:.1f} s "
                      f"simulated in {wall:.1f} s)", file=sys.stderr)
        hw.stop_all()
        if runner.stalls:
            print(f"rqd fakes: {runner.stalls} stalls, the longest {runner.longest_stall:.3f} "
                  "s", file=sys.stderr)
    return 0
