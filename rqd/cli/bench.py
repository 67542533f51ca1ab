"""``rqd bench``: the performance benchmark. Prints a table per section and writes JSON.

Every figure is a median or p99 over many runs, or a ratio measured side by side in one run;
host stalls are counted apart. Nothing here asserts a timing.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

# section name -> module with run(quick) -> dict and render(dict) -> str
SECTIONS: dict[str, str] = {
    "mpc": "rqd.bench.mpc",
    "plant": "rqd.bench.plant",
    "tick": "rqd.bench.tick",
    "estimator": "rqd.bench.estimator",
    "sim": "rqd.bench.sim",
    "loop": "rqd.bench.loop",
    "zenoh": "rqd.bench.zenoh",
    "footprint": "rqd.bench.footprint",
    "fleet": "rqd.bench.fleet",
    "campaign": "rqd.bench.campaign",
}
# run only when named (rqd bench soak): 30 min (--quick: 60 s)
EXTRA_SECTIONS: dict[str, str] = {"soak": "rqd.bench.soak"}


def register(sub: Any) -> None:
    """Add ``bench``."""
    p = sub.add_parser("bench", help="performance benchmark: prints tables, writes JSON")
    p.add_argument("sections", nargs="*", metavar="SECTION",
                   help=f"which to run (default all but {', '.join(EXTRA_SECTIONS)}): "
                        f"{', '.join({**SECTIONS, **EXTRA_SECTIONS})}")
    p.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    p.add_argument("--out", default="bench.json", metavar="FILE", help="JSON results file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the chosen sections."""
    known = {**SECTIONS, **EXTRA_SECTIONS}
    everything = not args.sections
    chosen = args.sections or list(SECTIONS)
    unknown = [s for s in chosen if s not in known]
    if unknown:
        print(f"rqd bench: unknown section(s) {', '.join(unknown)}; known: "
              f"{', '.join(known)}", file=sys.stderr)
        return 2
    results: dict[str, Any] = {"machine": {"python": platform.python_version(),
                                           "machine": platform.machine(),
                                           "processor": platform.processor()},
                               "quick": bool(args.quick), "sections": {}}
    failed = False
    for name in chosen:
        try:
            mod = importlib.import_module(known[name])
        except ImportError as e:
            print(f"[{name}] not available: {e}", file=sys.stderr)
            results["sections"][name] = {"error": f"not available: {e}"}
            continue
        t0 = time.monotonic()
        try:
            if name == "footprint" and everything and not args.quick:
                # the 10-minute hold when named; a minute in the full run (under 10 minutes)
                res = mod.run(quick=False, hold=mod.HOLD_IN_ALL_S)
            else:
                res = mod.run(quick=args.quick)
        except Exception as e:  # a broken section must not hide the others
            print(f"[{name}] failed: {type(e).__name__}: {e}", file=sys.stderr)
            results["sections"][name] = {"error": f"{type(e).__name__}: {e}"}
            failed = True
            continue
        res["wall_s"] = time.monotonic() - t0
        results["sections"][name] = res
        render = getattr(mod, "render", None)
        print(render(res) if render else json.dumps(res, indent=1, default=str))
        print()
    Path(args.out).write_text(json.dumps(results, indent=1, default=str))
    print(f"results written to {args.out}")
    return 1 if failed else 0
