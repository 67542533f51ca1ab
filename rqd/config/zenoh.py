"""Zenoh session settings: mode, endpoints, vehicle id, authentication, access control.

Never multicast. ``access`` (on a router, or a listening daemon) names who may command and
who may only observe which vehicle; rqd.net.session turns it into Zenoh's own
``access_control`` rules, so Zenoh enforces it and rqd adds nothing home-made.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator

from rqd.config.base import Model

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")
_VID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_IDENT = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")


class UserPassword(Model):
    """Zenoh usrpwd authentication.

    Connecting: ``user`` with its password, read from ``password_file`` (a file of its own,
    mode 0600, owned by the service user: the deployed way) or given inline as ``password``
    (tests and scripts only; never in a committed config). Listening: ``dictionary_file``, one
    ``user:password`` a line, admits those users and nobody else. Secrets are read when the
    session opens; a missing file, or one open to group or others, is refused by name.
    ``rqd config show`` prints the paths, never the secrets (an inline password as ``**********``).
    """

    user: str | None = Field(None, min_length=1, description="Our user name (connecting)")
    password: SecretStr | None = Field(None, description="Inline password: tests only; use "
                                                         "password_file")
    password_file: Path | None = Field(None, description="File holding our password (mode 0600)")
    dictionary_file: Path | None = Field(None, description="user:password lines (a listener; "
                                                           "mode 0600)")

    @model_validator(mode="after")
    def _complete(self) -> UserPassword:
        if self.password is not None and self.password_file is not None:
            raise ValueError("give password_file or password, not both")
        has_pw = self.password is not None or self.password_file is not None
        if self.user is not None and not has_pw:
            raise ValueError(f"user {self.user!r} needs password_file (or password)")
        if has_pw and self.user is None:
            raise ValueError("a password needs its user")
        if self.user is None and self.dictionary_file is None:
            raise ValueError("usrpwd needs user + password_file (to connect) and/or "
                             "dictionary_file (to admit others)")
        if self.password is not None and not self.password.get_secret_value():
            raise ValueError("password must not be empty")
        return self


class Tls(Model):
    """Zenoh TLS files (``transport/link/tls`` of Zenoh's config): PEM files, the private keys
    secret files (mode 0600). Make them with ``rqd pki`` (README, "Authentication and access
    control"); rqd checks them before Zenoh opens them (rqd.net.pki.check_tls)."""

    root_ca_certificate: Path = Field(..., description="The fleet CA (rqd pki init's ca.pem)")
    listen_certificate: Path | None = Field(None, description="Our certificate on a listener")
    listen_private_key: Path | None = Field(None, description="Its key (mode 0600)")
    connect_certificate: Path | None = Field(None, description="Our certificate when connecting "
                                                               "(mTLS)")
    connect_private_key: Path | None = Field(None, description="Its key (mode 0600)")
    enable_mtls: bool = Field(True, description="Mutual authentication (the default): a listener "
                                                "admits only peers with a certificate from the "
                                                "CA, and we present ours when connecting")
    verify_name_on_connect: bool = Field(True, description="Check that the listener's certificate "
                                                           "names the host we connect to")
    close_link_on_expiration: bool = Field(True, description="Close a link when the peer's "
                                                             "certificate expires")
    expiry_warning_days: float = Field(30.0, gt=0, le=3650,
                                       description="A certificate this close to its expiry is a "
                                                   "health warning and an event [days]")

    @model_validator(mode="after")
    def _pairs(self) -> Tls:
        for side in ("listen", "connect"):
            c, k = getattr(self, f"{side}_certificate"), getattr(self, f"{side}_private_key")
            if (c is None) != (k is None):
                raise ValueError(f"{side}_certificate and {side}_private_key go together "
                                 f"(one is missing)")
        return self


def _check_vids(v: tuple[str, ...]) -> tuple[str, ...]:
    for x in v:
        if x != "*" and not _VID.match(x):
            raise ValueError(f"vehicle {x!r}: expected a vehicle id (letters, digits, '_', '-') "
                             "or '*' for every vehicle")
    return v


class Identity(Model):
    """Who a policy is for: usrpwd user names and/or TLS certificate common names (any of them
    matches). With neither given, the user name is the entry's ``name``."""

    name: str = Field(..., description="Unique name of this entry (also the default user name)")
    usernames: tuple[str, ...] = Field((), description="usrpwd user names")
    cert_common_names: tuple[str, ...] = Field((), description="TLS client certificate CNs "
                                                              "(needs tls.enable_mtls)")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not _IDENT.match(v):
            raise ValueError("name: 1-64 characters of letters, digits, '_', '.', '@' or '-'")
        return v

    @field_validator("usernames", "cert_common_names")
    @classmethod
    def _nonempty(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if any(not x.strip() for x in v):
            raise ValueError("identities must not be empty strings")
        return v

    def users(self) -> tuple[str, ...]:
        """The user names this entry matches (its name when nothing else is given)."""
        if not self.usernames and not self.cert_common_names:
            return (self.name,)
        return self.usernames


class OperatorPolicy(Identity):
    """An operator: the vehicles it may command, and those it may only observe."""

    command: tuple[str, ...] = Field((), description="Vehicle ids it may command ('*': all)")
    observe: tuple[str, ...] = Field(("*",), description="Vehicle ids whose state, events and "
                                                         "liveliness it may see ('*': all)")

    @field_validator("command", "observe")
    @classmethod
    def _vids(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return _check_vids(v)


class VehiclePolicy(Identity):
    """A vehicle: owns its namespace rqd/<vehicle_id>/** and nothing else."""

    vehicle_id: str = Field(..., description="The namespace it owns")
    observe: tuple[str, ...] = Field((), description="Other vehicles it may observe")

    @field_validator("vehicle_id")
    @classmethod
    def _vid(cls, v: str) -> str:
        if not _VID.match(v):
            raise ValueError("vehicle_id: 1-32 characters of letters, digits, '_' or '-'")
        return v

    @field_validator("observe")
    @classmethod
    def _vids(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return _check_vids(v)


class Access(Model):
    """Access control enforced by the node that has it (the router): deny by default."""

    enabled: bool = Field(True, description="Enforce the policies (false: everything allowed)")
    vehicles: tuple[VehiclePolicy, ...] = ()
    operators: tuple[OperatorPolicy, ...] = ()

    @model_validator(mode="after")
    def _unique(self) -> Access:
        names = [e.name for e in (*self.vehicles, *self.operators)]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"access: names must be unique, repeated: {', '.join(dup)}")
        return self


class Zenoh(Model):
    """The Zenoh session of the daemon or of a CLI client."""

    mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode")
    vehicle_id: str = Field("rq1", description="Namespaces every key: rqd/<vehicle_id>/...")
    connect: tuple[str, ...] = Field((), description="Endpoints to connect to, e.g. tcp/127.0.0.1:7447")
    listen: tuple[str, ...] = Field((), description="Endpoints to listen on")
    state_rate: float = Field(50.0, ge=1, le=1000, description="State publication rate [Hz]")
    command_rate_limit: float = Field(100.0, gt=0, le=100000,
                                      description="Commands accepted per second; more refused [1/s]")
    usrpwd: UserPassword | None = None
    tls: Tls | None = None
    access: Access | None = Field(None, description="Who may command / observe which vehicle")
    allow_plaintext: bool = Field(
        False, description="Allow a plain (unencrypted) tcp/udp listener on a non-loopback "
                           "address; off, such a listener is refused (use tls/...)")
    multicast_scouting: Literal[False] = Field(
        False, description="Always false: rqd never uses multicast")
    lease_ms: int = Field(10000, ge=500, le=600000,
                          description="Zenoh's link lease: a peer silent this long is gone "
                                      "(its liveliness tokens with it); keep-alives go out "
                                      "four times per lease [ms]")

    @field_validator("vehicle_id")
    @classmethod
    def _vid(cls, v: str) -> str:
        if not _VID.match(v):
            raise ValueError("vehicle_id: 1-32 characters of letters, digits, '_' or '-'")
        if v == "op":
            raise ValueError("vehicle_id: 'op' is reserved (rqd/op/<name>/alive are the "
                             "operators' tokens)")
        return v

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for e in v:
            if not _ENDPOINT.match(e):
                raise ValueError(f"endpoint {e!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
        return v

    @model_validator(mode="after")
    def _reachable(self) -> Zenoh:
        if self.mode == "client" and not self.connect:
            raise ValueError("mode 'client' needs at least one connect endpoint")
        plain = [e for e in self.listen if is_plaintext(e) and not is_loopback(e)]
        if plain and not self.allow_plaintext:
            raise ValueError(
                f"listen {', '.join(plain)}: a plain {plain[0].split('/')[0]} listener on a "
                "non-loopback address carries commands and state unencrypted; listen on "
                "tls/... (README, Authentication and access control) or set "
                "zenoh.allow_plaintext = true to accept that")
        tls_eps = [e for e in (*self.listen, *self.connect) if e.split("/", 1)[0] in _SECURE]
        if tls_eps and self.tls is None:
            raise ValueError(f"{tls_eps[0]}: a tls/quic endpoint needs [zenoh.tls] "
                             "(root_ca_certificate, and the node's certificate)")
        if self.tls is not None:
            t = self.tls
            if any(e.split("/", 1)[0] in _SECURE for e in self.listen) and t.listen_certificate is None:
                raise ValueError("a tls/quic listener needs zenoh.tls.listen_certificate and "
                                 "listen_private_key")
            if (t.enable_mtls and t.connect_certificate is None
                    and any(e.split("/", 1)[0] in _SECURE for e in self.connect)):
                raise ValueError("zenoh.tls: connecting to a tls/quic endpoint with mutual TLS "
                                 "(enable_mtls, the default: vehicles and fleet routers admit "
                                 "only holders of a fleet certificate) needs "
                                 "connect_certificate and connect_private_key; make them with "
                                 "`rqd pki issue DIR NAME --role operator`")
        return self

    def plaintext_warnings(self) -> list[str]:
        """What ``rqd config check`` warns about: plain listeners allowed by
        ``allow_plaintext`` and plain connections to other hosts."""
        out = [f"zenoh.listen: {e} is a plain (unencrypted) listener on a non-loopback address "
               "(zenoh.allow_plaintext = true): anyone on that network can read and alter "
               "commands and state" for e in self.listen
               if is_plaintext(e) and not is_loopback(e)]
        out += [f"zenoh.connect: {e} is a plain (unencrypted) connection to another host: "
                "use tls/..." for e in self.connect if is_plaintext(e) and not is_loopback(e)]
        return out


_SECURE = ("tls", "quic")
_PLAIN = ("tcp", "udp", "ws")


def _host(endpoint: str) -> str:
    addr = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        return addr[1:addr.find("]")] if "]" in addr else addr
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


def is_plaintext(endpoint: str) -> bool:
    """An endpoint whose bytes cross the network unencrypted (tcp, udp, ws)."""
    return endpoint.split("/", 1)[0] in _PLAIN


def is_loopback(endpoint: str) -> bool:
    """An endpoint on this machine only (127.0.0.0/8, ::1, localhost)."""
    import ipaddress
    host = _host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
