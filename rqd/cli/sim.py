"""``rqd sim``: the whole stack on this machine against hardware-in-the-loop fakes.

``--fast`` runs in one process in virtual time; ``--realtime`` (the default) runs the daemon
against the fakes over the real protocols on loopback and serves Zenoh, so ``rqd cmd status``
and ``rqd watch`` work from a second terminal. ``--vehicles N`` runs N vehicles in one world
(:mod:`rqd.sim.fleet`; default scenario ``fleet``), real time through one ``rqd router`` so
that ``rqd fleet watch --connect ROUTER`` follows them. Exit 0 when the scenario passes (every
vehicle), 1 when not, 2 on bad usage.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rqd.config import ConfigError, bundled_config_dir, load_config, parse_config
from rqd.sim.report import all_table, report_dict, summary_table, write_report
from rqd.sim.scenario import list_scenarios, load_scenario, parse_sets

if TYPE_CHECKING:
    from rqd.sim.fast import SimResult


def register(sub: Any) -> None:
    """Add ``sim``."""
    p = sub.add_parser("sim", help="run a scenario on fake hardware (default: hybrid)")
    p.add_argument("--scenario", default=None, metavar="NAME",
                   help="a bundled scenario (see --list), a scenario file, or 'all' (default: "
                        "hybrid; with --vehicles: fleet)")
    p.add_argument("--vehicles", type=int, default=None, metavar="N",
                   help="N vehicles (rq1..rqN) in one world, each its own daemon and fakes, "
                        "each an obstacle to the others; placed by the scenario's [fleet] table")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", action="store_true",
                   help="daemon and fakes over real protocols on loopback (default)")
    g.add_argument("--fast", action="store_true", help="one process, virtual time")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default out/sim/NAME)")
    p.add_argument("--seed", type=int, default=None, help="noise seed of the fakes")
    p.add_argument("--profile", default=None, metavar="NAME",
                   help="uncertainty profile the plant's truth is drawn from: none, default, "
                        "harsh (default: none; with --truth-seed: default)")
    p.add_argument("--truth-seed", type=int, default=None, metavar="S",
                   help="seed of the truth drawn from --profile (a campaign's run: also the "
                        "noise seed unless --seed is given)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="config (default: the bundled sim.toml)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--free-ports", action="store_true",
                   help="realtime: pick free loopback ports instead of the config's")
    p.add_argument("--fc", choices=("fake", "sitl"), default=None,
                   help="realtime: the fakes' flight controller, rqd's fake ArduCopter or "
                        "ArduCopter SITL ($RQD_SITL or fakes.sitl.binary) flying the plant "
                        "(default: the config's fakes.fc)")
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


COST_FIGURES = ("circle_radial_rms_cm", "circle_radial_max_cm", "roll_rms_error_cm",
                "rolling_yaw_jerk_rms")


def cost_comparison(cfg: Any, sc: Any, ours: dict[str, Any]) -> dict[str, Any]:
    """The scenario again in virtual time with the paper's MPC cost (Eq. 16 as printed):
    the circle figures of both forms (``ours`` from the run just made)."""
    from rqd.sim.fast import run_fast

    mpc = cfg.controllers.mpc.model_copy(update={"cost": "paper"})
    pcfg = cfg.model_copy(update={
        "controllers": cfg.controllers.model_copy(update={"mpc": mpc}),
        "logging": cfg.logging.model_copy(update={"enabled": False})})
    res = run_fast(pcfg, sc)
    return {"ours": {k: ours.get(k) for k in COST_FIGURES},
            "paper": {k: res.figures.get(k) for k in COST_FIGURES},
            "paper_run_passed": res.passed,
            "note": "paper: Eq. 16 as printed (R on u itself, Q and S on position only), "
                    "same scenario, seed and truth, virtual time"}


def cost_table(cmp: dict[str, Any]) -> str:
    """The cost comparison as text."""
    def f(x: Any) -> str:
        return f"{x:.4g}" if isinstance(x, int | float) else "-"
    rows = [f"  {'MPC cost':<24} {'ours':>10} {'paper (Eq. 16)':>15}"]
    rows += [f"  {k:<24} {f(cmp['ours'][k]):>10} {f(cmp['paper'][k]):>15}"
             for k in COST_FIGURES]
    return "\n".join(rows)


def _config(args: argparse.Namespace, overrides: dict[str, Any]) -> Any:
    seed = args.seed if args.seed is not None else args.truth_seed
    cfg, path = scenario_config(args.config, overrides, seed)
    if getattr(args, "fc", None) is not None:
        from rqd.cli.fakes import with_fc
        cfg = with_fc(cfg, args.fc)
    profile = args.profile or ("default" if args.truth_seed is not None else None)
    if profile is not None:
        from rqd.drivers.fake.profiles import sample, with_truth
        cfg = with_truth(cfg, sample(profile, args.truth_seed or 0))
    return cfg, path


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
    if args.vehicles is not None:
        return run_fleet(args)
    if args.scenario is None:
        args.scenario = "hybrid"
    if args.list:
        _list()
        return 0
    try:
        sets = parse_sets(args.set)
    except ValueError as e:
        print(f"rqd sim: {e}", file=sys.stderr)
        return 2
    mode = "fast" if args.fast else "realtime"
    bad = _bad_usage(args, mode)
    if bad is not None:
        print(f"rqd sim: {bad}", file=sys.stderr)
        return 2
    names = list_scenarios() if args.scenario == "all" else [args.scenario]
    results = []
    for name in names:
        rep = _run_one(args, name, len(names) > 1, sets, mode)
        if rep is None:
            return 2
        results.append(rep)
    if len(results) > 1 and not args.json:
        print()
        print(all_table(results))
    return 0 if all(r["passed"] for r in results) else 1


def _list() -> None:
    """One line per bundled scenario: name, experiment, description."""
    for name in list_scenarios():
        sc = load_scenario(name)
        exp = f"exp. {sc.experiment}" if sc.experiment else "-"
        print(f"{name:<8} {exp:<9} {sc.description}")


def _bad_usage(args: argparse.Namespace, mode: str) -> str | None:
    """What is wrong with ``--truth-seed``, ``--profile`` or ``--fc`` for ``mode``, if
    anything."""
    if args.truth_seed is not None and args.truth_seed < 0:
        return "--truth-seed must be >= 0"
    if args.profile is not None:
        from rqd.drivers.fake.profiles import PROFILES
        if args.profile not in PROFILES:
            return f"no profile {args.profile!r} (known: {', '.join(PROFILES)})"
    if args.fc == "sitl" and mode == "fast":
        return "--fc sitl runs in real time (SITL is a process of its own): drop --fast"
    return None


def _config_error(e: ConfigError) -> None:
    for p in e.problems:
        print(f"rqd sim: {e.source}: {p}", file=sys.stderr)


def _run_one(args: argparse.Namespace, name: str, many: bool, sets: dict[str, Any],
             mode: str) -> dict[str, Any] | None:
    """Scenario ``name`` run, reported (``out``'s files, stdout) and its report returned;
    None on a bad scenario or config (said on stderr). ``many``: one of several (then only
    the variables it has are set, and its report goes to ``--out``/NAME)."""
    try:
        over = sets
        if many:
            known = load_scenario(name).vars
            over = {k: v for k, v in sets.items() if k in known}
        sc = load_scenario(name, over)
        cfg, cfg_path = _config(args, sc.config_overrides)
    except ConfigError as e:
        _config_error(e)
        return None
    out = (Path(args.out) if args.out and not many
           else Path(args.out or "out/sim") / sc.name)
    out.mkdir(parents=True, exist_ok=True)
    prog = _Progress(sc.name, len(sc.steps), args.quiet)
    if mode == "fast":
        from rqd.sim.fast import run_fast
        res = run_fast(cfg, sc, out, progress=prog, live=cfg.foxglove.enabled,
                       announce=_say)
    else:
        from rqd.sim.realtime import run_realtime
        res = run_realtime(cfg, sc, out, progress=prog, free_ports=args.free_ports,
                           announce=_say)
    prog.done()
    rep = report_dict(res, mode, cfg_path, cfg.fakes.seed, sc.experiment, sc.description)
    if not cfg.fakes.truth.nominal:
        rep["truth"] = cfg.fakes.truth.model_dump(mode="json")
    if sc.paper.get("compare_mpc_cost") and cfg.controllers.mpc.cost == "ours":
        rep["mpc_cost"] = cost_comparison(cfg, sc, res.figures)
    _write(out, rep, res)
    if args.json:
        print(json.dumps(rep, default=str))
    else:
        print(summary_table(rep))
        if "mpc_cost" in rep:
            print(cost_table(rep["mpc_cost"]))
        print(f"  report: {out / 'report.json'}")
    return rep


def _say(message: str) -> None:
    """A runner's announcement, on stderr."""
    print(message, file=sys.stderr, flush=True)


def _write(out: Path, rep: dict[str, Any], res: SimResult) -> None:
    """The plots (none without the plots extra) and ``report.json`` in ``out``."""
    try:
        from rqd.sim.plots import write_plots
        rep["plots"] = [str(p) for p in write_plots(out, res)]
    except ImportError:
        rep["plots"] = []
    write_report(out, rep)


class _FleetProgress:
    """Mode changes per vehicle (a terminal: one line with every vehicle's mode)."""

    def __init__(self, vids: list[str], quiet: bool) -> None:
        self.quiet, self.tty = quiet, sys.stderr.isatty()
        self.modes = dict.fromkeys(vids, "")
        self.t = dict.fromkeys(vids, 0.0)
        self.last = 0.0
        self.lock = threading.Lock()

    def __call__(self, vid: str, t: float, s: dict[str, Any]) -> None:
        if self.quiet:
            return
        mode = f"{s.get('mode')}/{s.get('substate')}".rstrip("/")
        with self.lock:
            changed = mode != self.modes[vid]
            self.modes[vid], self.t[vid] = mode, t
            now = time.monotonic()
            if self.tty:
                if now - self.last > 0.2:
                    self.last = now
                    line = "  ".join(f"{v} {self.t[v]:5.1f}s {m}" for v, m in self.modes.items())
                    print(f"\r\x1b[K{line}"[:200], end="", file=sys.stderr, flush=True)
            elif changed:
                print(f"{vid} t={t:6.2f}s {mode}", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.tty and not self.quiet:
            print(file=sys.stderr)


def run_fleet(args: argparse.Namespace) -> int:
    """``rqd sim --vehicles N``: one report per vehicle, a fleet table, exit 0 if all pass."""
    from rqd.sim.fleet import fleet_table, plan, run_fleet_fast, run_fleet_realtime

    if args.list or args.scenario == "all":
        print("rqd sim: --vehicles runs one scenario (not --list or 'all')", file=sys.stderr)
        return 2
    if args.fc == "sitl":
        print("rqd sim: --vehicles runs on the fake flight controller (not --fc sitl)",
              file=sys.stderr)
        return 2
    try:
        sets = parse_sets(args.set)
        sc = load_scenario(args.scenario or "fleet", sets)
        base, cfg_path = _config(args, sc.config_overrides)
        seed0 = base.fakes.seed

        def config_of(sc_i: Any, i: int) -> Any:
            return scenario_config(args.config, sc_i.config_overrides, seed0 + i)[0]

        members = plan(args.vehicles, sc, config_of)
    except ConfigError as e:
        _config_error(e)
        return 2
    except ValueError as e:
        print(f"rqd sim: {e}", file=sys.stderr)
        return 2
    mode = "fast" if args.fast else "realtime"
    out = Path(args.out or f"out/sim/fleet-{sc.name}-{args.vehicles}")
    out.mkdir(parents=True, exist_ok=True)
    prog = _FleetProgress([m.vid for m in members], args.quiet)
    if mode == "fast":
        res = run_fleet_fast(sc, members, out, progress=prog)
    else:
        res = run_fleet_realtime(sc, members, out, progress=prog, announce=_say)
    prog.done()
    reps = []
    for m, r in zip(members, res.results, strict=True):
        rep = report_dict(r, mode, cfg_path, m.cfg.fakes.seed, m.sc.experiment,
                          m.sc.description)
        rep["vehicle"] = m.vid
        _write(out / m.vid, rep, r)
        reps.append(rep)
    fleet = {"scenario": sc.name, "mode": mode, "vehicles": len(members),
             "passed": res.passed, "failure": res.failure, "wall_time_s": res.wall_time,
             "pairs": res.pairs,
             "members": [{"vehicle": m.vid, "scenario": m.sc.name, "offset": list(m.offset),
                          "start_yaw": m.sc.start.yaw, "passed": r.passed,
                          "report": str(out / m.vid / "report.json")}
                         for m, r in zip(members, res.results, strict=True)]}
    (out / "fleet.json").write_text(json.dumps(fleet, indent=1, default=str))
    if args.json:
        print(json.dumps({**fleet, "reports": reps}, default=str))
    else:
        for m, rep in zip(members, reps, strict=True):
            print(f"[{m.vid}] " + summary_table(rep))
            print()
        print(fleet_table(res))
        print(f"  reports: {out}/rq*/report.json, {out / 'fleet.json'}")
    return 0 if res.passed else 1
