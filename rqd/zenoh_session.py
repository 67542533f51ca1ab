"""Building Zenoh sessions from rqd's config: loopback-friendly, never multicast.

The key expressions of the contract (../shared/spec/interfaces.md) are named here once.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from rqd.config.zenoh import Zenoh

KEY_PREFIX = "rqd"


def key(vehicle_id: str, *parts: str) -> str:
    """``rqd/<vid>/<parts...>``."""
    return "/".join((KEY_PREFIX, vehicle_id, *parts))


def state_key(vid: str) -> str:
    """Where the state is published."""
    return key(vid, "state")


def event_key(vid: str) -> str:
    """Where events are published."""
    return key(vid, "event")


def cmd_key(vid: str, verb: str) -> str:
    """The queryable of one command verb."""
    return key(vid, "cmd", verb)


def alive_key(vid: str) -> str:
    """The liveliness token held while the daemon runs."""
    return key(vid, "alive")


def mocap_key(vid: str) -> str:
    """External motion-capture pose input."""
    return key(vid, "mocap")


def config_dict(z: Zenoh, *, mode: str | None = None, connect: tuple[str, ...] | None = None,
                listen: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The Zenoh settings for ``z`` as a dict of json5 paths -> values (scouting always off)."""
    out: dict[str, Any] = {
        "mode": mode or z.mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "connect/endpoints": list(z.connect if connect is None else connect),
        "listen/endpoints": list(z.listen if listen is None else listen),
    }
    if z.usrpwd is not None:
        out["transport/auth/usrpwd/user"] = z.usrpwd.user
        out["transport/auth/usrpwd/password"] = z.usrpwd.password
        if z.usrpwd.dictionary_file is not None:
            out["transport/auth/usrpwd/dictionary_file"] = str(z.usrpwd.dictionary_file)
    if z.tls is not None:
        t = z.tls
        out["transport/link/tls/root_ca_certificate"] = str(t.root_ca_certificate)
        for name in ("listen_certificate", "listen_private_key", "connect_certificate",
                     "connect_private_key"):
            v = getattr(t, name)
            if v is not None:
                out[f"transport/link/tls/{name}"] = str(v)
        out["transport/link/tls/enable_mtls"] = t.enable_mtls
    return out


def build_config(z: Zenoh, **overrides: Any) -> zenoh.Config:
    """A zenoh.Config for ``z`` (see :func:`config_dict` for the overrides)."""
    c = zenoh.Config()
    for path, value in config_dict(z, **overrides).items():
        c.insert_json5(path, json.dumps(value))
    return c


def open_session(z: Zenoh, **overrides: Any) -> zenoh.Session:
    """Open a session (blocking: call it off the control loop)."""
    return zenoh.open(build_config(z, **overrides))
