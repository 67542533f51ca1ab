"""``rqd campaign``: a scenario (or all) run N times in virtual time on plants drawn from an
uncertainty profile; a report with success rates, percentiles, the worst runs and plots.
Exit 0 when every run passed, 1 when some failed, 2 on bad usage."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from rqd.config import ConfigError


def register(sub: Any) -> None:
    """Add ``campaign``."""
    p = sub.add_parser("campaign", help="robustness campaign: a scenario N times on perturbed "
                                        "plants (uncertainty profiles)")
    p.add_argument("--scenario", required=True, metavar="NAME",
                   help="a bundled scenario, a scenario file, or 'all' (every scenario but "
                        "the fleet's)")
    p.add_argument("--runs", type=int, default=20, metavar="N", help="runs per scenario")
    p.add_argument("--profile", default="default", metavar="P",
                   help="uncertainty profile: none, default, harsh (default: default)")
    p.add_argument("--workers", type=int, default=None, metavar="K",
                   help="local worker processes (default: the CPUs; 1 runs in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a Dask scheduler (tcp://host:8786) instead of local workers; "
                        "'local': a Dask LocalCluster of --workers processes on 127.0.0.1")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default out/campaign/SCENARIO-PROFILE)")
    p.add_argument("--seed", type=int, default=0, metavar="S0",
                   help="first truth seed (runs use S0 .. S0+N-1)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="base config (default: the bundled sim.toml)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print campaign.json's summary")
    p.set_defaults(func=run)


def local_cluster(workers: int) -> Any:
    """A Dask LocalCluster on loopback: ``workers`` worker processes, one thread each."""
    try:
        from distributed import LocalCluster
    except ImportError:
        raise RuntimeError("--scheduler needs dask.distributed: pip install 'rqd[campaign]'") \
            from None
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,  # type: ignore[no-untyped-call]
                        host="127.0.0.1", dashboard_address=None)


def run(args: argparse.Namespace) -> int:
    """Run the campaign and write its report."""
    from rqd.sim.campaign import Progress, run_campaign, specs, summarise

    bad = _bad_usage(args)
    if bad is not None:
        print(f"rqd campaign: {bad}", file=sys.stderr)
        return 2
    try:
        names = _scenarios(args.scenario)
    except ConfigError as e:
        for pr in e.problems:
            print(f"rqd campaign: {e.source}: {pr}", file=sys.stderr)
        return 2
    todo = specs(names, args.runs, args.profile, seed0=args.seed, config=args.config)
    workers = args.workers or max(1, os.cpu_count() or 1)
    out = Path(args.out or f"out/campaign/{args.scenario}-{args.profile}")
    out.mkdir(parents=True, exist_ok=True)
    where = args.scheduler or f"{workers} local worker{'s' if workers > 1 else ''}"
    if not args.quiet:
        print(f"rqd campaign: {len(todo)} runs ({', '.join(names)} x {args.runs}), profile "
              f"{args.profile}, on {where}", file=sys.stderr)
    cluster = None
    try:
        scheduler = args.scheduler
        if scheduler == "local":
            cluster = local_cluster(workers)
            scheduler = cluster.scheduler_address
        records = run_campaign(todo, workers=workers, scheduler=scheduler,
                               progress=Progress(len(todo), args.quiet))
    except RuntimeError as e:
        print(f"rqd campaign: {e}", file=sys.stderr)
        return 2
    finally:
        if cluster is not None:
            cluster.close()
    summary = summarise(records, args.profile)
    summary["command"] = " ".join(["rqd", "campaign", *sys.argv[2:]]) \
        if sys.argv[1:2] == ["campaign"] else ""
    _report(args, out, summary, records)
    return 0 if all(r["passed"] for r in records) else 1


def _bad_usage(args: argparse.Namespace) -> str | None:
    """What is wrong with ``--profile``, ``--runs``, ``--workers`` or ``--seed``, if
    anything."""
    from rqd.drivers.fake.profiles import PROFILES

    if args.profile not in PROFILES:
        return f"no profile {args.profile!r} (known: {', '.join(PROFILES)})"
    if args.runs < 1 or (args.workers is not None and args.workers < 1) or args.seed < 0:
        return "--runs and --workers must be >= 1, --seed >= 0"
    return None


def _scenarios(scenario: str) -> list[str]:
    """The campaign's scenario names (a file's by its name; 'all': every bundled one but the
    fleet's), each loaded once; ConfigError names a bad one."""
    from rqd.sim.scenario import list_scenarios, load_scenario

    names = ([n for n in list_scenarios() if n != "fleet"] if scenario == "all"
             else [scenario])
    names = [load_scenario(n).name if n.endswith(".toml") else n for n in names]
    for n in names:
        load_scenario(n)
    return names


def _report(args: argparse.Namespace, out: Path, summary: dict[str, Any],
            records: list[dict[str, Any]]) -> None:
    """The plots (unless ``--no-plots``), ``campaign.json`` and the table or JSON on
    stdout."""
    from rqd.sim.campaign import table, write_plots

    plots: list[str] = []
    if not args.no_plots:
        try:
            plots = [str(p) for p in write_plots(out / "plots", records)]
        except ImportError:
            print("rqd campaign: no plots (matplotlib missing: the plots extra)",
                  file=sys.stderr)
    summary["plots"] = plots
    (out / "campaign.json").write_text(json.dumps({**summary, "records": records}, indent=1))
    if args.json:
        print(json.dumps(summary))
    else:
        print(table(summary))
        print(f"\n  report: {out / 'campaign.json'}" + (f", plots: {out / 'plots'}"
                                                         if plots else ""))
