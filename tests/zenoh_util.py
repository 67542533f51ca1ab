"""Test helpers for Zenoh: free loopback ports and configs that never use multicast."""

from __future__ import annotations

import socket

from rqd.config.zenoh import Zenoh


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def daemon_zenoh(port: int, vid: str = "rq1", **kw: object) -> Zenoh:
    """A daemon-side Zenoh config listening on loopback ``port``."""
    return Zenoh(mode="peer", vehicle_id=vid, listen=(f"tcp/127.0.0.1:{port}",), **kw)  # type: ignore[arg-type]
