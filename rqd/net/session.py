"""Building Zenoh sessions from rqd's config: loopback-friendly, never multicast.

The key expressions of the contract (../shared/spec/interfaces.md) are named here once.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from rqd.config.zenoh import Access, Identity, Zenoh
from rqd.runtime.secrets import check_secret_file, read_secret_text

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


OPERATOR_SEGMENT = "op"
"""``rqd/op/...`` holds the operators' tokens (so ``op`` is not a vehicle id)."""


def operator_key(name: str) -> str:
    """The liveliness token an operator (``rqd cmd``, ``rqd watch``, ``rqd fleet``) holds:
    ``rqd/op/<name>/alive``; ``*`` for all of them."""
    return "/".join((KEY_PREFIX, OPERATOR_SEGMENT, name, "alive"))


def mocap_key(vid: str) -> str:
    """External motion-capture pose input."""
    return key(vid, "mocap")


# Zenoh 1.x access_control message kinds (DEFAULT_CONFIG.json5 of eclipse-zenoh/zenoh)
_OBSERVE_IN = ("declare_subscriber", "liveliness_query", "declare_liveliness_subscriber")
_OBSERVE_OUT = ("put", "delete", "liveliness_token", "reply")
_ALL = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


# what a fleet view declares: allowed to every identity, the data itself is filtered per vehicle
_FLEET_KEYS = [key("*", part) for part in ("state", "event", "alive")]


def _observed_keys(vids: tuple[str, ...]) -> list[str]:
    return [key(v, part) for v in dict.fromkeys(vids) for part in ("state", "event", "alive")]


def _command_keys(vids: tuple[str, ...]) -> list[str]:
    return [k for v in dict.fromkeys(vids) for k in (key(v, "cmd", "**"), mocap_key(v))]


def _subjects(kind: str, who: Identity) -> list[dict[str, Any]]:
    # one subject per identity kind: inside one subject Zenoh ANDs the properties
    out: list[dict[str, Any]] = []
    if who.users():
        out.append({"id": f"{kind}:{who.name}:user", "usernames": list(who.users())})
    if who.cert_common_names:
        out.append({"id": f"{kind}:{who.name}:cn",
                    "cert_common_names": list(who.cert_common_names)})
    return out


def access_control(a: Access) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for ``a``: deny by default; a vehicle owns
    rqd/<vid>/** and sees the operators' tokens; an operator holds its token
    (rqd/op/<name>/alive, name its entry name, user name or certificate name), observes (state,
    event, alive) its ``observe`` vehicles and commands (cmd/**, mocap) its ``command`` ones,
    which it also observes.

    Flows are seen from the node enforcing it: ``ingress`` is what the subject sends here,
    ``egress`` what is forwarded to it.
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, messages: tuple[str, ...], flows: tuple[str, ...],
             keys: list[str]) -> str:
        rules.append({"id": rid, "messages": list(messages), "flows": list(flows),
                      "permission": "allow", "key_exprs": keys})
        return rid

    for v in a.vehicles:
        ids = [rule(f"vehicle:{v.name}:own", _ALL, ("ingress", "egress"),
                    [key(v.vehicle_id, "**")]),
               rule(f"vehicle:{v.name}:fleet-views", _OBSERVE_IN, ("egress",), _FLEET_KEYS),
               # the operators' tokens (the operator_lost failsafe watches them)
               rule(f"vehicle:{v.name}:operators-in",
                    ("declare_liveliness_subscriber", "liveliness_query"), ("ingress",),
                    [operator_key("*")]),
               rule(f"vehicle:{v.name}:operators-out", ("liveliness_token", "reply"),
                    ("egress",), [operator_key("*")])]
        if v.observe:
            ids.append(rule(f"vehicle:{v.name}:observe-in", _OBSERVE_IN, ("ingress",),
                            _observed_keys(v.observe)))
            ids.append(rule(f"vehicle:{v.name}:observe-out", _OBSERVE_OUT, ("egress",),
                            _observed_keys(v.observe)))
        subs = _subjects("vehicle", v)
        subjects += subs
        policies.append({"id": f"vehicle:{v.name}", "rules": ids,
                         "subjects": [s["id"] for s in subs]})
    for o in a.operators:
        seen = (*o.command, *o.observe)
        ids = [rule(f"operator:{o.name}:observe-in", _OBSERVE_IN, ("ingress",),
                    [*_FLEET_KEYS, *_observed_keys(seen)]),
               rule(f"operator:{o.name}:token", ("liveliness_token",), ("ingress",),
                    [operator_key(n) for n in dict.fromkeys(
                        (o.name, *o.users(), *o.cert_common_names))])]
        if seen:
            ids.append(rule(f"operator:{o.name}:observe-out", _OBSERVE_OUT, ("egress",),
                            _observed_keys(seen)))
        if o.command:
            ids.append(rule(f"operator:{o.name}:command-in", ("query", "put", "delete"),
                            ("ingress",), _command_keys(o.command)))
            ids.append(rule(f"operator:{o.name}:command-out",
                            ("reply", "declare_queryable", "declare_subscriber"), ("egress",),
                            _command_keys(o.command)))
        subs = _subjects("operator", o)
        subjects += subs
        policies.append({"id": f"operator:{o.name}", "rules": ids,
                         "subjects": [s["id"] for s in subs]})
    return {"enabled": a.enabled, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


REDACTED = "<redacted>"
"""What :func:`config_dict` shows instead of a secret when asked for a printable dict."""


def config_dict(z: Zenoh, *, mode: str | None = None, connect: tuple[str, ...] | None = None,
                listen: tuple[str, ...] | None = None,
                secrets: bool = True) -> dict[str, Any]:
    """The Zenoh settings for ``z`` as a dict of json5 paths -> values (scouting always off).

    With ``secrets`` (to open a session) the password is read from its file and every secret
    file (password, dictionary, TLS private keys) is checked first: a missing one, or one open
    to group or others, raises :class:`rqd.runtime.secrets.SecretFileError` naming it. Without
    (to print or log) nothing is read and the password shows as ``<redacted>``.
    """
    out: dict[str, Any] = {
        "mode": mode or z.mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "connect/endpoints": list(z.connect if connect is None else connect),
        "listen/endpoints": list(z.listen if listen is None else listen),
        "transport/link/tx/lease": z.lease_ms,
        "transport/link/tx/keep_alive": 4,
        # an endpoint that is not up yet (a daemon starting, a router across a cut link) is
        # tried again from 0.1 s, backing off to 1 s (Zenoh's default: 1 s to 4 s)
        "connect/retry": {"period_init_ms": 100, "period_max_ms": 1000,
                          "period_increase_factor": 2},
    }
    if z.usrpwd is not None:
        u = z.usrpwd
        if u.user is not None:
            out["transport/auth/usrpwd/user"] = u.user
            if not secrets:
                out["transport/auth/usrpwd/password"] = REDACTED
            elif u.password_file is not None:
                out["transport/auth/usrpwd/password"] = read_secret_text(
                    u.password_file, "zenoh.usrpwd.password_file")
            elif u.password is not None:
                out["transport/auth/usrpwd/password"] = u.password.get_secret_value()
        if u.dictionary_file is not None:
            if secrets:  # Zenoh reads it itself: check it is private first
                check_secret_file(u.dictionary_file, "zenoh.usrpwd.dictionary_file")
            out["transport/auth/usrpwd/dictionary_file"] = str(u.dictionary_file)
    if z.tls is not None:
        t = z.tls
        if secrets:  # rqd's own check first: another CA, expired, a key that is not its own
            from rqd.net.pki import check_tls
            check_tls(t)
        out["transport/link/tls/root_ca_certificate"] = str(t.root_ca_certificate.expanduser())
        for name in ("listen_certificate", "listen_private_key", "connect_certificate",
                     "connect_private_key"):
            v = getattr(t, name)
            if v is not None:
                if secrets and name.endswith("_private_key"):
                    check_secret_file(v, f"zenoh.tls.{name}")
                out[f"transport/link/tls/{name}"] = str(v.expanduser())
        out["transport/link/tls/enable_mtls"] = t.enable_mtls
        out["transport/link/tls/verify_name_on_connect"] = t.verify_name_on_connect
        out["transport/link/tls/close_link_on_expiration"] = t.close_link_on_expiration
    if z.access is not None and z.access.enabled:
        out["access_control"] = access_control(z.access)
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
