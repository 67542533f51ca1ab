"""``rqd sim``: the whole stack on this machine against hardware-in-the-loop fakes.

``--fast`` runs in one process in virtual time; ``--realtime`` (the default) runs the daemon
against the fakes over the real protocols on loopback and serves Zenoh, so ``rqd cmd status``
and ``rqd watch`` work from a second terminal. Exit 0 when the scenario passes, 1 when not,
2 on bad usage.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from rqd.config import ConfigError, bundled_config_dir, load_config, parse_config
from rqd.report import all_table, report_dict, summary_table, write_report
from rqd.scenario import list_scenarios, load_scenario, parse_sets


def register(sub: Any) -> None:
    """Add ``sim``."""
    p = sub.add_parser("sim", help="run a scenario on fake hardware (default: hybrid)")
    p.add_argument("--scenario", default="hybrid", metavar="NAME",
                   help="a bundled scenario (see --list), a scenario file, or 'all'")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", action="store_true",
                   help="daemon and fakes over real protocols on loopback (default)")
    g.add_argument("--fast", action="store_true", help="one process, virtual time")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default out/sim/NAME)")
    p.add_argument("--seed", type=int, default=None, help="noise seed of the fakes")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="config (default: the bundled sim.toml)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--free-ports", action="store_true",
                   help="realtime: pick free loopback ports instead of the config's")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set a scenario variable, e.g. exp6's duration=2880 (the paper's 48 "
                        "min); with 'all', only scenarios that have the variable take it")
    p.set_defaults(func=run)


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base`` table by table (a scenario's config_overrides)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def scenario_config(path: str | None, overrides: dict[str, Any],
                    seed: int | None = None) -> tuple[Any, str]:
    """The run's config: ``path`` (default the bundled sim.toml) with a scenario's
    ``config_overrides`` merged in and the seed set; ConfigError names a bad override."""
    path = path or str(bundled_config_dir() / "sim.toml")
    cfg = load_config(path)
    data = merge(cfg.model_dump(mode="json"), overrides)
    if seed is not None:
        data["fakes"]["seed"] = seed
    return parse_config(data, path), path


def _config(args: argparse.Namespace, overrides: dict[str, Any]) -> Any:
    return scenario_config(args.config, overrides, args.seed)


class _Progress:
    def __init__(self, name: str, n_steps: int, quiet: bool) -> None:
        self.name, self.n, self.quiet = name, n_steps, quiet
        self.tty = sys.stderr.isatty()
        self.last = 0.0
        self.mode = ""

    def __call__(self, t: float, s: dict[str, Any]) -> None:
        if self.quiet:
            return
        mode = f"{s.get('mode')}/{s.get('substate')}".rstrip("/")
        now = time.monotonic()
        if self.tty:
            if now - self.last > 0.2:
                self.last = now
                pos = s.get("position") or [0, 0, 0]
                print(f"\r\x1b[K{self.name} t={t:6.1f}s {mode:<26} "
                      f"x={pos[0]:+.2f} y={pos[1]:+.2f} z={pos[2]:+.2f}", end="",
                      file=sys.stderr, flush=True)
        elif mode != self.mode:
            print(f"{self.name} t={t:6.2f}s {mode}", file=sys.stderr, flush=True)
        self.mode = mode

    def done(self) -> None:
        if self.tty and not self.quiet:
            print(file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run one scenario or all of them."""
    if args.list:
        for name in list_scenarios():
            sc = load_scenario(name)
            exp = f"exp. {sc.experiment}" if sc.experiment else "-"
            print(f"{name:<8} {exp:<9} {sc.description}")
        return 0
    try:
        sets = parse_sets(args.set)
    except ValueError as e:
        print(f"rqd sim: {e}", file=sys.stderr)
        return 2
    names = list_scenarios() if args.scenario == "all" else [args.scenario]
    mode = "fast" if args.fast else "realtime"
    results = []
    for name in names:
        try:
            over = sets
            if len(names) > 1:
                known = load_scenario(name).vars
                over = {k: v for k, v in sets.items() if k in known}
            sc = load_scenario(name, over)
            cfg, cfg_path = _config(args, sc.config_overrides)
        except ConfigError as e:
            for p in e.problems:
                print(f"rqd sim: {e.source}: {p}", file=sys.stderr)
            return 2
        out = (Path(args.out) if args.out and len(names) == 1
               else Path(args.out or "out/sim") / sc.name)
        out.mkdir(parents=True, exist_ok=True)
        prog = _Progress(sc.name, len(sc.steps), args.quiet)
        if mode == "fast":
            from rqd.sim_fast import run_fast
            res = run_fast(cfg, sc, out, progress=prog)
        else:
            from rqd.sim_realtime import run_realtime
            res = run_realtime(cfg, sc, out, progress=prog, free_ports=args.free_ports,
                               announce=lambda m: print(m, file=sys.stderr, flush=True))
        prog.done()
        rep = report_dict(res, mode, cfg_path, cfg.fakes.seed, sc.experiment, sc.description)
        try:
            from rqd.plots import write_plots
            rep["plots"] = [str(p) for p in write_plots(out, res)]
        except ImportError:
            rep["plots"] = []
        write_report(out, rep)
        results.append(rep)
        if args.json:
            print(json.dumps(rep, default=str))
        else:
            print(summary_table(rep))
            print(f"  report: {out / 'report.json'}")
    if len(results) > 1 and not args.json:
        print()
        print(all_table(results))
    return 0 if all(r["passed"] for r in results) else 1
