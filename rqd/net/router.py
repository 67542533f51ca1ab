"""The fleet's Zenoh router: a Zenoh session in router mode, nothing home-made on top.

Vehicles and operators connect to it as clients (or peers); it carries their traffic and
enforces the config's authentication (usrpwd dictionary, TLS) and access control
(``zenoh.access``, translated by :func:`rqd.net.session.access_control`). Scouting is off:
everybody names the router's endpoints. Where a user has ``zenohd``, the same settings
(``rqd.net.session.config_dict``) make an equivalent zenohd config.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from rqd.config.zenoh import Zenoh
from rqd.net.session import build_config, config_dict

ADMIN_TIMEOUT = 2.0  # s, deadline on reading our own admin space


class Router:
    """One running router (blocking calls: use it from a plain thread or a CLI)."""

    def __init__(self, z: Zenoh) -> None:
        if not z.listen:
            raise ValueError("a router needs at least one listen endpoint (zenoh.listen)")
        self.z = z
        conf = build_config(z, mode="router")
        # read-only admin space, so the router can tell the endpoints it really bound
        # (port 0 resolved); remote access to it is denied by access control when enabled
        conf.insert_json5("adminspace/enabled", "true")
        conf.insert_json5("adminspace/permissions", json.dumps({"read": True, "write": False}))
        self.session: zenoh.Session = zenoh.open(conf)
        self.zid = str(self.session.info.zid())

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def admin(self) -> dict[str, Any]:
        """This router's admin record (locators, sessions, version)."""
        for r in self.session.get(f"@/{self.zid}/router", timeout=ADMIN_TIMEOUT):
            if r.ok is not None:
                body: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
                return body
        return {}

    def endpoints(self) -> list[str]:
        """The endpoints it listens on, ports resolved (the configured ones if unknown)."""
        loc = self.admin().get("locators")
        return [str(x) for x in loc] if isinstance(loc, list) and loc else list(self.z.listen)

    def sessions(self) -> int:
        """How many Zenoh sessions are connected to it."""
        return len(self.session.info.transports())

    def banner(self) -> dict[str, Any]:
        """What ``rqd router`` prints on start: one JSON object."""
        z = self.z
        auth = [n for n, on in (("usrpwd", z.usrpwd is not None), ("tls", z.tls is not None))
                if on]
        return {"router": self.zid, "listen": self.endpoints(), "connect": list(z.connect),
                "auth": auth, "access_control": bool(z.access is not None and z.access.enabled),
                "vehicles": [v.vehicle_id for v in z.access.vehicles] if z.access else [],
                "operators": [o.name for o in z.access.operators] if z.access else []}

    def close(self) -> None:
        """Close the session (disconnects everybody)."""
        self.session.close()


def zenohd_config(z: Zenoh) -> dict[str, Any]:
    """The same router as a zenohd config (nested JSON, for ``zenohd -c FILE``)."""
    out: dict[str, Any] = {}
    for path, value in config_dict(z, mode="router", secrets=False).items():
        node = out
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out
