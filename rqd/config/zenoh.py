"""Zenoh session settings: mode, endpoints, vehicle id, authentication. Never multicast."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from rqd.config.base import Model

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")
_VID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


class UserPassword(Model):
    """Zenoh usrpwd authentication."""

    user: str = Field(..., min_length=1)
    password: str = Field(..., min_length=1)
    dictionary_file: Path | None = Field(None, description="user:password lines (a listener)")


class Tls(Model):
    """Zenoh TLS files."""

    root_ca_certificate: Path
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    connect_certificate: Path | None = None
    connect_private_key: Path | None = None
    enable_mtls: bool = False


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
    multicast_scouting: Literal[False] = Field(
        False, description="Always false: rqd never uses multicast")

    @field_validator("vehicle_id")
    @classmethod
    def _vid(cls, v: str) -> str:
        if not _VID.match(v):
            raise ValueError("vehicle_id: 1-32 characters of letters, digits, '_' or '-'")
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
        return self
