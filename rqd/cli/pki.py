"""``rqd pki``: the fleet's certificates and the MAVLink signing key (rqd.net.pki).

    rqd pki init DIR                                 a fleet CA: DIR/ca.pem, DIR/ca-key.pem (0600)
    rqd pki issue DIR NAME --role vehicle|operator|router [--san HOST]... [--days N] [--out D]
    rqd pki show FILE [--json]                       subject, role, expiry, issuer, fingerprint
    rqd pki mavlink-key DIR                          DIR/mavlink-signing.key (0600)
    rqd pki mavlink-setup KEY_FILE --connect /dev/ttyACM0   the key onto the FC (SETUP_SIGNING)

Exit 0 on success, 1 when the operation failed (the reason on stderr), 2 on bad usage.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    """Add ``pki``."""
    p = sub.add_parser("pki", help="fleet CA, node certificates, MAVLink signing key")
    ps = p.add_subparsers(dest="pki_command", metavar="ACTION")
    i = ps.add_parser("init", help="make a fleet CA in DIR (ca.pem, ca-key.pem mode 0600)")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--name", default="rqd fleet CA", help="the CA's common name")
    i.add_argument("--days", type=int, default=3650, help="validity [days] (default 3650)")
    i.set_defaults(func=init)
    s = ps.add_parser("issue", help="a key and certificate for NAME signed by DIR's CA")
    s.add_argument("dir", metavar="DIR")
    s.add_argument("name", metavar="NAME", help="the common name (a vehicle id, a user, a host)")
    s.add_argument("--role", required=True, choices=("vehicle", "operator", "router"))
    s.add_argument("--san", action="append", default=[], metavar="HOST",
                   help="another DNS name or IP address a listener is reached by (repeatable; "
                        "NAME and NAME.local are always in)")
    s.add_argument("--days", type=int, default=397, help="validity [days] (default 397)")
    s.add_argument("--out", default=None, metavar="DIR", help="write the files here (default DIR)")
    s.set_defaults(func=issue)
    w = ps.add_parser("show", help="what a certificate is: subject, role, expiry, issuer")
    w.add_argument("file", metavar="FILE")
    w.add_argument("--ca", default=None, metavar="CA.pem", help="also say whether this CA issued it")
    w.add_argument("--json", action="store_true")
    w.set_defaults(func=show)
    m = ps.add_parser("mavlink-key", help="a new MAVLink 2 signing key in DIR (mode 0600)")
    m.add_argument("dir", metavar="DIR")
    m.set_defaults(func=mavlink)
    u = ps.add_parser("mavlink-setup", help="put a signing key on the flight controller "
                                            "(SETUP_SIGNING over its USB port)")
    u.add_argument("key_file", metavar="KEY_FILE", help="the key rqd pki mavlink-key made")
    u.add_argument("--connect", required=True, metavar="ADDRESS",
                   help="the FC's USB port, e.g. /dev/ttyACM0 (or tcp:127.0.0.1:5760 for SITL)")
    u.add_argument("--baud", type=int, default=115200)
    u.add_argument("--timeout", type=float, default=15.0, help="[s]")
    u.set_defaults(func=mavlink_setup)
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])


def _fail(e: Exception) -> int:
    print(f"rqd pki: {e}", file=sys.stderr)
    return 1


def init(args: argparse.Namespace) -> int:
    """Make the CA."""
    from rqd.net.pki import CA_CERT, CA_KEY, PkiError, init_ca
    try:
        info = init_ca(Path(args.dir), name=args.name, days=args.days)
    except PkiError as e:
        return _fail(e)
    d = Path(args.dir).expanduser()
    print(f"fleet CA {info.subject}, valid until {info.not_after:%Y-%m-%d} UTC")
    print(f"  {d / CA_CERT}   the CA certificate: copy it to every vehicle, router and operator")
    print(f"  {d / CA_KEY}   its private key (0600): keep it here, offline; it signs every node")
    print(f"  fingerprint SHA-256 {info.fingerprint_sha256}")
    return 0


def issue(args: argparse.Namespace) -> int:
    """Issue one node's key and certificate, print the config to paste."""
    from rqd.net.pki import PkiError, config_snippet
    from rqd.net.pki import issue as do_issue
    try:
        out = do_issue(Path(args.dir), args.name, args.role, sans=args.san, days=args.days,
                       out=Path(args.out) if args.out else None)
    except PkiError as e:
        return _fail(e)
    i = out.info
    print(f"# {args.role} {i.common_name}: {out.certificate} and {out.private_key} (0600), "
          f"valid until {i.not_after:%Y-%m-%d} UTC")
    print(config_snippet(out, Path(args.dir).expanduser()), end="")
    return 0


def show(args: argparse.Namespace) -> int:
    """Print what a certificate is."""
    from rqd.net.pki import PkiError, issued_by, load_info
    try:
        info = load_info(Path(args.file))
        issued = None if args.ca is None else issued_by(Path(args.file), Path(args.ca))
    except PkiError as e:
        return _fail(e)
    now = dt.datetime.now(dt.UTC)
    left = (info.not_after - now).total_seconds() / 86400
    if args.json:
        d = info.as_json()
        d["expires_in_days"] = left
        if issued is not None:
            d["issued_by_ca"] = issued
        print(json.dumps(d))
        return 0
    print(f"subject      {info.subject}")
    print(f"role         {info.role or '-'}{' (a CA)' if info.is_ca else ''}")
    print(f"issuer       {info.issuer}")
    print(f"valid        {info.not_before:%Y-%m-%d %H:%M} .. {info.not_after:%Y-%m-%d %H:%M} UTC "
          + (f"(expired {-left:.1f} days ago)" if left < 0 else f"({left:.1f} days left)"))
    print(f"names        {', '.join(info.sans) or '-'}")
    print(f"fingerprint  SHA-256 {info.fingerprint_sha256}")
    if issued is not None:
        print(f"issued by    {args.ca}: {'yes' if issued else 'NO (another CA)'}")
    return 0


def mavlink(args: argparse.Namespace) -> int:
    """Make a signing key."""
    from rqd.net.pki import PkiError, mavlink_key
    try:
        path = mavlink_key(Path(args.dir))
    except PkiError as e:
        return _fail(e)
    print(f"MAVLink signing key: {path} (0600, 64 hex digits)")
    print("[links.fc.signing]")
    print('key_file = "/etc/rqd/mavlink-signing.key"   # install -o rqd -g rqd -m 600 it there')
    print("# then put the same key on the flight controller once: drivers/ardupilot/INSTALL.md,"
          " 'MAVLink signing'")
    return 0


def mavlink_setup(args: argparse.Namespace) -> int:
    """Send SETUP_SIGNING and confirm the FC signs with the key."""
    from rqd.drivers.mavlink_signing import setup_signing_on_fc
    from rqd.runtime.secrets import SecretFileError, read_signing_key
    try:
        key = read_signing_key(args.key_file)
        sysid, compid = setup_signing_on_fc(args.connect, key, baud=args.baud,
                                            timeout=args.timeout)
    except (SecretFileError, TimeoutError, OSError) as e:
        return _fail(e)
    print(f"flight controller {sysid}/{compid} at {args.connect} signs with {args.key_file} now;"
          " it refuses unsigned and wrongly signed messages on every port but USB")
    return 0
