"""``rqd sim``: placeholder until the daemon lands (it says so and exits 1)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    """Add ``sim`` to the CLI."""
    p = sub.add_parser("sim", help="run a scenario on fake hardware")
    p.add_argument("--scenario", default="hybrid")
    p.add_argument("--config", default=None)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Not yet."""
    print("rqd sim: the daemon is not built yet", file=sys.stderr)
    return 1
