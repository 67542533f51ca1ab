"""The ``rqd`` command line. Each sub-command lives in its own module with ``register(sub)``.

Exit codes: 0 success, 1 the thing asked for failed (bad config, refused command, scenario
failed), 2 bad usage.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from rqd import __version__

# sub-command name -> module that registers it (a module may register several)
COMMANDS: dict[str, str] = {
    "run": "rqd.cli.run",
    "config": "rqd.cli.config",
    "sim": "rqd.cli.sim",
    "cmd": "rqd.cli.remote",
    "watch": "rqd.cli.remote",
    "bench": "rqd.cli.bench",
    "calibrate": "rqd.cli.calibrate",
    "fakes": "rqd.cli.fakes",
    "router": "rqd.cli.router",
    "fleet": "rqd.cli.fleet",
    "pki": "rqd.cli.pki",
    "campaign": "rqd.cli.campaign",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser: every sub-command, or only ``command``'s module (so that
    ``rqd run`` loads nothing of the simulation, the benches or the fakes)."""
    p = _Parser(prog="rqd", description="The Roller-Quadrotor's flight stack.")
    p.add_argument("--version", action="version", version=f"rqd {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    modules = [COMMANDS[command]] if command in COMMANDS else dict.fromkeys(COMMANDS.values())
    for module in modules:
        importlib.import_module(module).register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args))
    except KeyboardInterrupt as e:  # SIGINT; SIGTERM/SIGHUP in a runner (procs.Terminated)
        code = int(getattr(e, "exit_code", 130))
        if code != 130:
            print(f"rqd: {e}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
