"""A small fleet PKI for Zenoh TLS/mTLS and the MAVLink signing key, built on ``cryptography``.

A fleet has one certificate authority (``DIR/ca.pem``, its key ``DIR/ca-key.pem`` mode 0600,
kept on the ground station). :func:`issue` makes a key and a certificate per vehicle, operator
or router, signed by it: the subject's common name is the name (what Zenoh's access control
matches with ``cert_common_names``), its organisational unit the role, its extended key usage
what the role does on a TLS link (a vehicle and a router accept connections and make them: server
and client; an operator only connects: client), and its subject alternative names the names a
listener is reached by (``NAME``, ``NAME.local`` and any ``--san``), which Zenoh checks with
``verify_name_on_connect``. Keys are ECDSA P-256, written 0600 and never overwritten.

:func:`check_tls` is rqd's own check of a node's TLS files at load time, before Zenoh sees them:
a certificate from another CA, an expired one, one not yet valid or a key that does not belong
to its certificate is refused, naming the setting and the file. :class:`CertificateWatch` turns
expiry into a health item and events (pure: the wall clock is passed in).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from rqd.runtime.secrets import SecretFileError, read_secret

if TYPE_CHECKING:
    from rqd.config.zenoh import Tls

__all__ = ["CA_CERT", "CA_KEY", "ROLES", "CertInfo", "CertificateWatch", "Issued", "PkiError",
           "check_tls", "config_snippet", "init_ca", "issue", "issued_by", "load_info", "mavlink_key",
           "tls_certificates"]

Role = Literal["vehicle", "operator", "router"]
ROLES: tuple[Role, ...] = ("vehicle", "operator", "router")
CA_CERT = "ca.pem"
CA_KEY = "ca-key.pem"
MAVLINK_KEY = "mavlink-signing.key"
CA_DAYS = 3650
"""The CA's lifetime [days]."""
LEAF_DAYS = 397
"""A node certificate's lifetime [days] (about 13 months: renew yearly)."""
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")
_CLOCK_SKEW = dt.timedelta(minutes=5)
"""Certificates start this long before they are issued (a peer's clock a little behind)."""


class PkiError(SecretFileError):
    """A PKI operation or check that failed; the message says which file and why (a
    :class:`~rqd.runtime.secrets.SecretFileError`, so everything that refuses a bad secret file
    before starting refuses a bad certificate the same way)."""


@dataclass(frozen=True)
class CertInfo:
    """What :func:`load_info` reads from a certificate."""

    path: Path
    subject: str
    common_name: str | None
    role: str | None
    issuer: str
    not_before: dt.datetime
    not_after: dt.datetime
    fingerprint_sha256: str
    serial: int
    sans: tuple[str, ...]
    is_ca: bool

    def as_json(self) -> dict[str, Any]:
        """A JSON-able dict (times as ISO 8601 UTC)."""
        return {"path": str(self.path), "subject": self.subject, "common_name": self.common_name,
                "role": self.role, "issuer": self.issuer,
                "not_before": self.not_before.isoformat(), "not_after": self.not_after.isoformat(),
                "fingerprint_sha256": self.fingerprint_sha256, "serial": f"{self.serial:x}",
                "sans": list(self.sans), "is_ca": self.is_ca}


@dataclass(frozen=True)
class Issued:
    """The files :func:`issue` wrote."""

    certificate: Path
    private_key: Path
    info: CertInfo


# ---- files -----------------------------------------------------------------------------------

def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Write a file that must not exist yet, created with ``mode`` (no window with looser bits)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except FileExistsError:
        raise PkiError(f"{path} exists already: rqd pki never overwrites a key or certificate "
                       "(move it away first)") from None
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # the umask may have taken bits off a public file


def _read(path: Path, what: str) -> bytes:
    try:
        return Path(path).expanduser().read_bytes()
    except FileNotFoundError:
        raise PkiError(f"{what}: {path} does not exist") from None
    except OSError as e:
        raise PkiError(f"{what}: cannot read {path}: {e.strerror}") from None


def _load_cert(path: Path, what: str) -> x509.Certificate:
    raw = _read(path, what)
    try:
        return x509.load_pem_x509_certificate(raw)
    except ValueError:
        raise PkiError(f"{what}: {path} is not a PEM certificate") from None


def _load_key(path: Path, what: str) -> ec.EllipticCurvePrivateKey | Any:
    raw = read_secret(path, what)
    try:
        return serialization.load_pem_private_key(raw, password=None)
    except (ValueError, TypeError):
        raise PkiError(f"{what}: {path} is not an unencrypted PEM private key") from None


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name_str(n: x509.Name) -> str:
    return n.rfc4514_string()


def _attr(n: x509.Name, oid: x509.ObjectIdentifier) -> str | None:
    a = n.get_attributes_for_oid(oid)
    return str(a[0].value) if a else None


def _check_name(name: str) -> str:
    if not _NAME.match(name):
        raise PkiError(f"name {name!r}: 1-63 characters of letters, digits, '_', '.' or '-', "
                       "starting with a letter or digit")
    return name


def _now(now: dt.datetime | None) -> dt.datetime:
    return now if now is not None else dt.datetime.now(dt.UTC)


# ---- the CA ----------------------------------------------------------------------------------

def init_ca(folder: Path, *, name: str = "rqd fleet CA", days: int = CA_DAYS,
            now: dt.datetime | None = None) -> CertInfo:
    """Make a fleet CA in ``folder`` (created 0700 if missing): ``ca-key.pem`` (0600) and
    ``ca.pem`` (a self-signed CA certificate, valid ``days``). Refuses to overwrite."""
    if days < 1:
        raise PkiError(f"days must be at least 1 (got {days})")
    folder = Path(folder).expanduser()
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    for f in (CA_CERT, CA_KEY):
        if (folder / f).exists():
            raise PkiError(f"{folder / f} exists already: {folder} has a CA (rqd pki never "
                           "overwrites one)")
    t = _now(now)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rqd"),
                         x509.NameAttribute(NameOID.COMMON_NAME, name)])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(t - _CLOCK_SKEW).not_valid_after(t + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=True, crl_sign=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    _write_new(folder / CA_KEY, _key_pem(key), 0o600)
    _write_new(folder / CA_CERT, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return load_info(folder / CA_CERT)


def _sans(name: str, role: Role, extra: Iterable[str]) -> list[x509.GeneralName]:
    names: list[str] = [name]
    if role != "operator" and not name.endswith(".local"):
        names.append(f"{name}.local")
    names += [s for s in extra if s not in names]
    out: list[x509.GeneralName] = []
    for s in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(s)))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9*]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?$", s):
                raise PkiError(f"san {s!r}: neither an IP address nor a DNS name") from None
            out.append(x509.DNSName(s))
    return out


def issue(folder: Path, name: str, role: Role, *, sans: Iterable[str] = (), days: int = LEAF_DAYS,
          now: dt.datetime | None = None, out: Path | None = None) -> Issued:
    """Issue ``NAME.pem`` and ``NAME-key.pem`` (0600) signed by the CA in ``folder``.

    CN = ``name``, OU = ``role``; a vehicle or router certificate is for a listener too (server
    and client use, SANs ``name``, ``name.local`` and ``sans``), an operator's for connecting
    (client use). ``out`` is where the files go (default ``folder``). ``now`` backdates or
    postdates (tests: an expired certificate)."""
    if role not in ROLES:
        raise PkiError(f"role {role!r}: expected one of {', '.join(ROLES)}")
    if days < 1:
        raise PkiError(f"days must be at least 1 (got {days})")
    _check_name(name)
    folder = Path(folder).expanduser()
    ca = _load_cert(folder / CA_CERT, "CA certificate")
    ca_key = _load_key(folder / CA_KEY, "CA private key")
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise PkiError(f"{folder / CA_KEY}: expected an EC key (made by rqd pki init)")
    dest = Path(out).expanduser() if out is not None else folder
    dest.mkdir(mode=0o700, parents=True, exist_ok=True)
    cert_path, key_path = dest / f"{name}.pem", dest / f"{name}-key.pem"
    for p in (cert_path, key_path):
        if p.exists():
            raise PkiError(f"{p} exists already: rqd pki never overwrites a key or certificate "
                           "(move it away first)")
    t = _now(now)
    key = ec.generate_private_key(ec.SECP256R1())
    usage = ([ExtendedKeyUsageOID.CLIENT_AUTH] if role == "operator"
             else [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rqd"),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
                         x509.NameAttribute(NameOID.COMMON_NAME, name)])
    not_after = min(t + dt.timedelta(days=days), ca.not_valid_after_utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(t - _CLOCK_SKEW).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False, crl_sign=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
            .add_extension(x509.SubjectAlternativeName(_sans(name, role, sans)), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_new(key_path, _key_pem(key), 0o600)
    _write_new(cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return Issued(cert_path, key_path, load_info(cert_path))


def mavlink_key(folder: Path, *, name: str = MAVLINK_KEY) -> Path:
    """A new random 32-byte MAVLink 2 signing key, as 64 hex digits, in ``folder/name`` (0600):
    what ``links.fc.signing.key_file`` names (drivers/mavlink_signing.load_key reads it)."""
    folder = Path(folder).expanduser()
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = folder / name
    _write_new(path, (secrets.token_bytes(32).hex() + "\n").encode(), 0o600)
    return path


# ---- reading and checking --------------------------------------------------------------------

def _info(path: Path, cert: x509.Certificate) -> CertInfo:
    try:
        bc = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
        is_ca = bool(bc.ca)
    except x509.ExtensionNotFound:
        is_ca = False
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        sans = tuple(str(v) for v in (*san.get_values_for_type(x509.DNSName),
                                      *san.get_values_for_type(x509.IPAddress)))
    except x509.ExtensionNotFound:
        sans = ()
    fp = cert.fingerprint(hashes.SHA256()).hex()
    return CertInfo(path=path, subject=_name_str(cert.subject),
                    common_name=_attr(cert.subject, NameOID.COMMON_NAME),
                    role=_attr(cert.subject, NameOID.ORGANIZATIONAL_UNIT_NAME),
                    issuer=_name_str(cert.issuer), not_before=cert.not_valid_before_utc,
                    not_after=cert.not_valid_after_utc,
                    fingerprint_sha256=":".join(fp[i:i + 2] for i in range(0, len(fp), 2)),
                    serial=cert.serial_number, sans=sans, is_ca=is_ca)


def load_info(path: Path, what: str = "certificate") -> CertInfo:
    """Subject, role, validity, issuer, SANs and SHA-256 fingerprint of a PEM certificate."""
    return _info(Path(path), _load_cert(Path(path), what))


def _issued_by(cert: x509.Certificate, ca: x509.Certificate) -> bool:
    if cert.issuer != ca.subject:
        return False
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        return False
    return True


def issued_by(cert: Path, ca: Path) -> bool:
    """Whether the CA certificate ``ca`` signed the certificate ``cert``."""
    return _issued_by(_load_cert(Path(cert), "certificate"), _load_cert(Path(ca), "CA certificate"))


def check_tls(tls: Tls, now: dt.datetime | None = None) -> list[CertInfo]:
    """rqd's own check of a node's TLS files (before Zenoh opens them).

    The root CA must be a CA certificate; each own certificate (listen, connect) must be issued
    by it, be valid at ``now`` and belong to its private key. Raises :class:`PkiError` naming
    the setting, the file and the reason; returns what it read (the root first)."""
    t = _now(now)
    ca_path = Path(tls.root_ca_certificate).expanduser()
    ca = _load_cert(ca_path, "zenoh.tls.root_ca_certificate")
    ca_info = _info(ca_path, ca)
    if not ca_info.is_ca:
        raise PkiError(f"zenoh.tls.root_ca_certificate: {ca_path} ({ca_info.subject}) is not a "
                       "CA certificate (give the fleet's ca.pem from rqd pki init)")
    out = [ca_info]
    if t > ca_info.not_after:
        raise PkiError(f"zenoh.tls.root_ca_certificate: {ca_path} ({ca_info.subject}) expired "
                       f"on {ca_info.not_after:%Y-%m-%d %H:%M} UTC")
    seen: set[Path] = set()
    for side in ("listen", "connect"):
        cp: Path | None = getattr(tls, f"{side}_certificate")
        kp: Path | None = getattr(tls, f"{side}_private_key")
        if cp is None:
            continue
        what = f"zenoh.tls.{side}_certificate"
        cp = Path(cp).expanduser()
        cert = _load_cert(cp, what)
        info = _info(cp, cert)
        if not _issued_by(cert, ca):
            raise PkiError(
                f"{what}: {cp} ({info.subject}) is issued by {info.issuer}, not by the fleet CA "
                f"of zenoh.tls.root_ca_certificate {ca_path} ({ca_info.subject}): its peers "
                "would refuse it; issue one with `rqd pki issue` from that CA")
        if t > info.not_after:
            raise PkiError(f"{what}: {cp} ({info.subject}) expired on "
                           f"{info.not_after:%Y-%m-%d %H:%M} UTC; issue a new one with "
                           "`rqd pki issue`")
        if t < info.not_before:
            raise PkiError(f"{what}: {cp} ({info.subject}) is not valid before "
                           f"{info.not_before:%Y-%m-%d %H:%M} UTC (is this clock right?)")
        if kp is not None:
            key = _load_key(Path(kp), f"zenoh.tls.{side}_private_key")
            pub = serialization.PublicFormat.SubjectPublicKeyInfo
            enc = serialization.Encoding.DER
            if key.public_key().public_bytes(enc, pub) != cert.public_key().public_bytes(enc, pub):
                raise PkiError(f"zenoh.tls.{side}_private_key: {kp} is not the key of "
                               f"{what} {cp} ({info.subject})")
        if cp not in seen:
            seen.add(cp)
            out.append(info)
    return out


def tls_certificates(tls: Tls) -> list[tuple[str, CertInfo]]:
    """(setting, info) of every certificate a node's TLS section names (no validity checks)."""
    out: list[tuple[str, CertInfo]] = []
    for what in ("root_ca_certificate", "listen_certificate", "connect_certificate"):
        p = getattr(tls, what)
        if p is not None:
            out.append((f"zenoh.tls.{what}", load_info(Path(p).expanduser(), f"zenoh.tls.{what}")))
    return out


# ---- expiry as a health item -----------------------------------------------------------------

CertState = Literal["ok", "expiring", "expired"]


def expiry_state(not_after: dt.datetime, now: dt.datetime, warn: dt.timedelta) -> CertState:
    """``expired`` past ``not_after``, ``expiring`` within ``warn`` of it, else ``ok``."""
    if now >= not_after:
        return "expired"
    return "expiring" if now >= not_after - warn else "ok"


class CertificateWatch:
    """The node's certificates as one health item, and an event each time one changes state.

    ``update(now)`` is pure apart from remembering the last states: ``now`` is the wall clock
    (certificates expire in UTC, not on the daemon's monotonic clock)."""

    def __init__(self, certs: list[tuple[str, CertInfo]], warn_days: float) -> None:
        self.certs = certs
        self.warn = dt.timedelta(days=warn_days)
        self._last: dict[str, CertState] = {}

    def update(self, now: dt.datetime, t: float) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        """The health item (``ok``, ``state``, ``expires_in_s`` of the soonest, one entry per
        certificate) and the events of the state changes since the last call (``t`` their
        daemon time)."""
        worst: CertState = "ok"
        rank = {"ok": 0, "expiring": 1, "expired": 2}
        entries: list[dict[str, Any]] = []
        events: list[dict[str, Any]] = []
        soonest = float("inf")
        for what, info in self.certs:
            st = expiry_state(info.not_after, now, self.warn)
            left = (info.not_after - now).total_seconds()
            soonest = min(soonest, left)
            if rank[st] > rank[worst]:
                worst = st
            entries.append({"setting": what, "subject": info.subject, "state": st,
                            "not_after": info.not_after.isoformat(), "expires_in_s": left})
            if self._last.get(what, "ok") != st:
                level = {"ok": "info", "expiring": "warning", "expired": "error"}[st]
                msg = (f"{what} {info.path} ({info.subject}) "
                       + ({"expired": "has expired", "ok": "is valid again"}.get(st)
                          or f"expires in {left / 86400:.1f} days")
                       + f" (not after {info.not_after:%Y-%m-%d %H:%M} UTC); renew it with "
                         "`rqd pki issue`" * (st != "ok"))
                events.append({"t": t, "level": level, "kind": "certificate", "state": st,
                               "setting": what, "message": msg})
            self._last[what] = st
        health = {"ok": worst == "ok", "state": worst, "age_s": None,
                  "expires_in_s": soonest if soonest != float("inf") else None,
                  "certificates": entries}
        return health, events


# ---- the config to paste ---------------------------------------------------------------------

def config_snippet(issued: Issued, ca_folder: Path, *, install_dir: str = "/etc/rqd/tls",
                   port: int = 7447) -> str:
    """The ``[zenoh.tls]`` (and access) lines for the node ``issued`` is for, with the files where
    the README installs them (``install_dir``)."""
    role, name = issued.info.role, issued.info.common_name
    ca = f"{install_dir}/{CA_CERT}"
    cert = f"{install_dir}/{issued.certificate.name}"
    key = f"{install_dir}/{issued.private_key.name}"
    copy = (f"# copy {ca_folder / CA_CERT}, {issued.certificate} and {issued.private_key}\n"
            f"# to {install_dir}/ (the key mode 0600, owned by the user that runs rqd)\n")
    if role == "operator":
        return (copy + "[zenoh]\n"
                f'connect = ["tls/VEHICLE.local:{port}"]   # or the fleet router\n'
                "[zenoh.tls]\n"
                f'root_ca_certificate = "{ca}"\n'
                f'connect_certificate = "{cert}"\n'
                f'connect_private_key = "{key}"\n'
                "enable_mtls = true\n"
                f"# on the vehicle/router, this operator is cert_common_names = [\"{name}\"]\n")
    listen = "7448" if role == "router" else str(port)
    return (copy + "[zenoh]\n"
            f'listen = ["tls/0.0.0.0:{listen}"]\n'
            "[zenoh.tls]\n"
            f'root_ca_certificate = "{ca}"\n'
            f'listen_certificate = "{cert}"\n'
            f'listen_private_key = "{key}"\n'
            f'connect_certificate = "{cert}"     # the same identity when it connects out\n'
            f'connect_private_key = "{key}"\n'
            "enable_mtls = true\n"
            f"# peers reach it as one of: {', '.join(issued.info.sans)}\n")
