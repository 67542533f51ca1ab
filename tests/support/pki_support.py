"""Test certificates made at test time with rqd's own PKI (rqd.net.pki: EC P-256, fast)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

from rqd.config.zenoh import Tls
from rqd.net.pki import CA_CERT, Role, init_ca, issue


@dataclass
class FleetPki:
    """A fleet CA in ``folder`` and the nodes issued from it."""

    folder: Path

    @property
    def ca(self) -> Path:
        """The CA certificate."""
        return self.folder / CA_CERT

    def node(self, name: str, role: Role = "operator", *, sans: tuple[str, ...] = ("127.0.0.1",
             "localhost"), days: int = 90, now: dt.datetime | None = None) -> tuple[Path, Path]:
        """(certificate, key) for ``name``, made on first use."""
        cert, key = self.folder / f"{name}.pem", self.folder / f"{name}-key.pem"
        if not cert.exists():
            issue(self.folder, name, role, sans=sans, days=days, now=now)
        return cert, key

    def listener(self, name: str, role: Role = "vehicle") -> Tls:
        """A listening (and connecting) node's TLS section with mTLS."""
        cert, key = self.node(name, role)
        return Tls(root_ca_certificate=self.ca, listen_certificate=cert, listen_private_key=key,
                   connect_certificate=cert, connect_private_key=key, enable_mtls=True)

    def connector(self, name: str, role: Role = "operator", *, ca: Path | None = None) -> Tls:
        """A connecting node's TLS section with mTLS (``ca``: trust another root)."""
        cert, key = self.node(name, role)
        return Tls(root_ca_certificate=ca or self.ca, connect_certificate=cert,
                   connect_private_key=key, enable_mtls=True)


def make_pki(folder: Path, name: str = "rqd test CA") -> FleetPki:
    """A new CA in ``folder``."""
    init_ca(folder, name=name, days=365)
    return FleetPki(folder)
