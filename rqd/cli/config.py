"""``rqd config check FILE``: validate a config, one problem a line with its dotted key path."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from rqd.config import ConfigError, load_config


def register(sub: Any) -> None:
    """Add ``config`` to the CLI."""
    p = sub.add_parser("config", help="inspect and validate configuration files")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION")
    c = csub.add_parser("check", help="validate FILE; exit 0 if good, 1 if not")
    c.add_argument("file", metavar="FILE")
    c.add_argument("--json", action="store_true", help="print the problems as JSON")
    c.add_argument("--files", action="store_true",
                   help="also check the files it names as rqd run does (secret files, TLS "
                        "certificates against their CA, the signing key) and warn about "
                        "certificates near their expiry")
    c.set_defaults(func=check)
    s = csub.add_parser("show", help="print the fully merged, validated config as JSON")
    s.add_argument("file", metavar="FILE")
    s.set_defaults(func=show)
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])


def check(args: argparse.Namespace) -> int:
    """Validate and report."""
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        if args.json:
            print(json.dumps({"ok": False, "file": args.file,
                              "problems": [{"path": p.path, "message": p.message} for p in e]}))
        else:
            print(f"{args.file}: {len(e.problems)} problem(s)", file=sys.stderr)
            for p in e:
                print(f"{args.file}: {p}")
        return 1
    warnings = cfg.zenoh.plaintext_warnings()
    if args.files:
        problem = _check_files(cfg, warnings)
        if problem is not None:
            if args.json:
                print(json.dumps({"ok": False, "file": args.file, "problems": [
                    {"path": "", "message": problem}], "warnings": warnings}))
            else:
                print(f"{args.file}: {problem}")
            return 1
    if args.json:
        print(json.dumps({"ok": True, "file": args.file, "problems": [],
                          "warnings": warnings}))
    else:
        for w in warnings:
            print(f"{args.file}: warning: {w}")
        print(f"{args.file}: ok" + (f" ({len(warnings)} warning(s))" if warnings else ""))
    return 0


def _check_files(cfg: Any, warnings: list[str]) -> str | None:
    """The first problem with the files ``cfg`` names (None: all good); certificates that
    expire within ``zenoh.tls.expiry_warning_days`` are added to ``warnings``."""
    import datetime as dt

    from rqd.net.pki import CertificateWatch, tls_certificates
    from rqd.runtime.secrets import SecretFileError, check_config_secrets
    try:
        check_config_secrets(cfg)
    except SecretFileError as e:
        return str(e)
    if cfg.zenoh.tls is not None:
        watch = CertificateWatch(tls_certificates(cfg.zenoh.tls),
                                 cfg.zenoh.tls.expiry_warning_days)
        _, events = watch.update(dt.datetime.now(dt.UTC), 0.0)
        warnings += [e["message"] for e in events]
    return None


def show(args: argparse.Namespace) -> int:
    """Print the merged config."""
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        for p in e:
            print(f"{args.file}: {p}", file=sys.stderr)
        return 1
    print(cfg.model_dump_json(indent=2))
    return 0
