"""Authenticated commands (issue 9, item 9): configs/jetson.toml's Zenoh section admits only
users of its dictionary, and its access control lets only the operator command (and put
mocap) while an observer reads state. Secrets live in files of their own (mode 0600), are
refused by name when missing or open to group/others, and never show in ``rqd config show``,
in a printable Zenoh config or in the logs.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from support.zenoh_util import free_port

from rqd.cli import main as rqd_main
from rqd.config import bundled_config_dir, load_config
from rqd.config.zenoh import UserPassword, Zenoh
from rqd.net.api import ZenohApi
from rqd.net.client import Client
from rqd.net.session import REDACTED, config_dict, mocap_key
from rqd.runtime.secrets import SecretFileError

OPERATOR_PW = "op-Pa55-\u00e9-long-enough"
OBSERVER_PW = "obs-Pa55-also-long"


def _secret(path: Path, text: str, mode: int = 0o600) -> Path:
    path.write_text(text)
    os.chmod(path, mode)
    return path


def _client_z(port: int, user: str | None, pw_file: Path | None) -> Zenoh:
    up = None if user is None else UserPassword(user=user, password_file=pw_file)
    return Zenoh(mode="peer", vehicle_id="rq1", connect=(f"tcp/127.0.0.1:{port}",), usrpwd=up)


def _jetson_zenoh(tmp: Path, port: int) -> Zenoh:
    """jetson.toml's zenoh section as shipped, but its dictionary a temporary file and its
    endpoint plain TCP on loopback (scouting is always off): usrpwd and access control on
    their own; the same over mutual TLS is tests/test_tls.py."""
    z = load_config(bundled_config_dir() / "jetson.toml").zenoh
    assert z.usrpwd is not None and z.access is not None and z.access.enabled
    assert z.usrpwd.password is None  # no secret in the shipped config
    dic = _secret(tmp / "zenoh-users.txt",
                  f"operator:{OPERATOR_PW}\nobserver:{OBSERVER_PW}\n")
    return z.model_copy(update={
        "listen": (f"tcp/127.0.0.1:{port}",), "tls": None,
        "usrpwd": z.usrpwd.model_copy(update={"dictionary_file": dic})})


def test_jetson_requires_authentication_and_access_control() -> None:
    z = load_config(bundled_config_dir() / "jetson.toml").zenoh
    assert z.usrpwd is not None and z.usrpwd.dictionary_file is not None
    assert z.access is not None and z.access.enabled
    ops = {o.name: o for o in z.access.operators}
    assert ops["operator"].command == (z.vehicle_id,)
    assert ops["observer"].command == () and z.vehicle_id in ops["observer"].observe
    d = config_dict(z, secrets=False)
    assert d["access_control"]["default_permission"] == "deny"
    assert d["scouting/multicast/enabled"] is False


@pytest.mark.realtime
async def test_only_the_operator_commands_while_state_flows(tmp_path: Path) -> None:
    port = free_port()
    dz = _jetson_zenoh(tmp_path, port)
    api = ZenohApi(dz, ("status",), time.monotonic)
    await api.start()
    stop = asyncio.Event()
    answered: list[int] = []

    async def serve() -> None:
        n = 0
        while not stop.is_set():
            for r in api.take_commands():
                answered.append(n)
                r.reply({"ok": True, "mode": "disarmed"})
            api.publish_state({"seq": n, "mode": "disarmed"})
            n += 1
            await asyncio.sleep(0.01)

    task = asyncio.create_task(serve())
    op_pw = _secret(tmp_path / "op.pw", OPERATOR_PW + "\n")
    obs_pw = _secret(tmp_path / "obs.pw", OBSERVER_PW + "\n")
    bad_pw = _secret(tmp_path / "bad.pw", "guess\n")

    def peer(user: str | None, pw: Path | None) -> dict[str, Any]:
        """Connect, follow state for a while, send a command and put a mocap pose."""
        states: list[dict[str, Any]] = []
        got = threading.Event()

        def on_state(s: dict[str, Any]) -> None:
            states.append(s)
            if len(states) >= 5:
                got.set()

        with Client(_client_z(port, user, pw)) as c:
            c.on_state(on_state)
            got.wait(3.0)
            reply = c.command("status", timeout=1.5)
            c.session.put(mocap_key("rq1"), json.dumps({"t": 0.0, "position": [0, 0, 0]}))
            time.sleep(0.3)
        return {"reply": reply, "states": len(states)}

    try:
        results = {}
        for who, user, pw in (("nobody", None, None), ("wrong_password", "operator", bad_pw),
                              ("observer", "observer", obs_pw),
                              ("operator", "operator", op_pw)):
            before = len(api.take_mocap())
            assert before == 0
            results[who] = await asyncio.to_thread(peer, user, pw)
            results[who]["mocap"] = len(api.take_mocap())
    finally:
        stop.set()
        await task
        await api.close()
    for who in ("nobody", "wrong_password"):  # not admitted at all: nothing either way
        r = results[who]
        assert r["reply"]["ok"] is False and r["reply"]["error"]["code"] == "no_reply", r
        assert r["states"] == 0 and r["mocap"] == 0, r
    obs = results["observer"]
    assert obs["states"] >= 5, obs  # state flows to the observer...
    assert obs["reply"]["ok"] is False and obs["reply"]["error"]["code"] == "no_reply", obs
    assert obs["mocap"] == 0, obs  # ...but its command and its mocap do not reach the daemon
    op = results["operator"]
    assert op["reply"] == {"ok": True, "mode": "disarmed"}, op
    assert op["states"] >= 5 and op["mocap"] == 1, op
    assert len(answered) == 1  # the daemon saw exactly one command: the operator's


def test_inline_password_still_works_for_scripts(tmp_path: Path) -> None:
    z = UserPassword(user="operator", password=OPERATOR_PW)
    d = config_dict(Zenoh(usrpwd=z))
    assert d["transport/auth/usrpwd/password"] == OPERATOR_PW


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644])
def test_secret_files_open_to_others_are_refused_by_name(tmp_path: Path, mode: int) -> None:
    pw = _secret(tmp_path / "pw.txt", "x\n", mode)
    with pytest.raises(SecretFileError, match=rf"password_file: secret file {pw} .*chmod 600"):
        config_dict(_client_z(1, "operator", pw))
    dic = _secret(tmp_path / "users.txt", "a:b\n", mode)
    z = Zenoh(listen=("tcp/127.0.0.1:1",), usrpwd=UserPassword(dictionary_file=dic))
    with pytest.raises(SecretFileError, match=f"dictionary_file: secret file {dic}"):
        config_dict(z)


def test_missing_or_empty_secret_files_are_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(SecretFileError, match=f"{tmp_path / 'nope'} does not exist"):
        config_dict(_client_z(1, "operator", tmp_path / "nope"))
    empty = _secret(tmp_path / "empty", "")
    with pytest.raises(SecretFileError, match="is empty"):
        config_dict(_client_z(1, "operator", empty))
    z = Zenoh(listen=("tcp/127.0.0.1:1",),
              usrpwd=UserPassword(dictionary_file=tmp_path / "gone.txt"))
    with pytest.raises(SecretFileError, match=r"gone\.txt does not exist"):
        config_dict(z)


async def test_a_daemon_with_a_bad_dictionary_does_not_start(tmp_path: Path) -> None:
    dic = _secret(tmp_path / "users.txt", "a:b\n", 0o644)
    z = Zenoh(listen=(f"tcp/127.0.0.1:{free_port()}",), usrpwd=UserPassword(dictionary_file=dic))
    api = ZenohApi(z, ("status",), time.monotonic)
    with pytest.raises(SecretFileError, match=re.escape(str(dic))):
        await api.start()
    await api.close()


def test_usrpwd_needs_a_complete_identity() -> None:
    from pydantic import ValidationError
    for bad in ({"user": "x"}, {"password_file": "/p"}, {},
                {"user": "x", "password": "a", "password_file": "/p"}):
        with pytest.raises(ValidationError):
            UserPassword.model_validate(bad)


def test_secrets_never_printed(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                               caplog: pytest.LogCaptureFixture) -> None:
    secret = "s3cret-that-must-not-leak"
    pw = _secret(tmp_path / "pw", secret + "\n")
    cfgs = {
        "file": f'include = ["sim.toml"]\n[zenoh.usrpwd]\nuser = "operator"\n'
                f'password_file = "{pw}"\n',
        "inline": f'include = ["sim.toml"]\n[zenoh.usrpwd]\nuser = "operator"\n'
                  f'password = "{secret}"\n'}
    caplog.set_level(logging.DEBUG)
    for name, text in cfgs.items():
        f = tmp_path / f"{name}.toml"
        f.write_text(text)
        capsys.readouterr()
        assert rqd_main(["config", "show", str(f)]) == 0
        out = capsys.readouterr().out
        assert secret not in out, name
        shown = json.loads(out)["zenoh"]["usrpwd"]
        assert shown["user"] == "operator"
        if name == "file":
            assert shown["password_file"] == str(pw) and shown["password"] is None
        else:
            assert shown["password"] == "**********"
        z = load_config(f).zenoh
        assert secret not in repr(z) and secret not in str(z)
        printable = config_dict(z, secrets=False)
        assert printable["transport/auth/usrpwd/password"] == REDACTED
        assert secret not in json.dumps(printable)
        assert config_dict(z)["transport/auth/usrpwd/password"] == secret  # for Zenoh only
    assert secret not in caplog.text


def test_every_secret_of_a_config_is_checked_up_front(tmp_path: Path) -> None:
    from rqd.runtime.secrets import check_config_secrets
    d = load_config(bundled_config_dir() / "jetson.toml").model_dump(mode="json")
    dic = _secret(tmp_path / "users.txt", "operator:x\n")
    d["zenoh"]["usrpwd"]["dictionary_file"] = str(dic)
    from support.pki_support import make_pki

    from rqd.config import parse_config
    from rqd.net.pki import mavlink_key
    pki = make_pki(tmp_path / "pki")
    cert, key = pki.node("rq1", "vehicle")
    d["zenoh"]["tls"].update(root_ca_certificate=str(pki.ca), listen_certificate=str(cert),
                             listen_private_key=str(key), connect_certificate=str(cert),
                             connect_private_key=str(key))
    d["links"]["fc"]["signing"]["key_file"] = str(mavlink_key(tmp_path))
    check_config_secrets(parse_config(d))
    key.chmod(0o640)
    with pytest.raises(SecretFileError, match=r"listen_private_key: secret file .*rq1-key\.pem"):
        check_config_secrets(parse_config(d))
    key.chmod(0o600)
    d["links"]["fc"]["signing"] = {"key_file": str(tmp_path / "mav.key")}
    with pytest.raises(SecretFileError, match=r"signing\.key_file: secret file .*mav\.key"):
        check_config_secrets(parse_config(d))
    with pytest.raises(SecretFileError, match=r"/etc/rqd/zenoh-users\.txt"):
        check_config_secrets(load_config(bundled_config_dir() / "jetson.toml"))


def test_the_operator_config_matches_the_jetson() -> None:
    op = load_config(bundled_config_dir() / "operator.toml").zenoh
    jet = load_config(bundled_config_dir() / "jetson.toml").zenoh
    assert op.usrpwd is not None and op.usrpwd.password is None  # a file, never inline
    assert op.usrpwd.password_file is not None and op.vehicle_id == jet.vehicle_id
    assert jet.access is not None
    commanders = [o for o in jet.access.operators if jet.vehicle_id in o.command]
    assert [u for o in commanders for u in o.users()] == [op.usrpwd.user]


def test_zenohs_own_logger_is_never_turned_on() -> None:
    """Zenoh's Rust logger prints the whole session config, password included, at debug
    level (measured with RUST_LOG=debug); rqd never initialises it, so RUST_LOG stays inert."""
    root = Path(__file__).resolve().parent.parent
    offenders = [str(p.relative_to(root)) for d in ("rqd", "drivers", "controllers")
                 for p in (root / d).rglob("*.py") if "init_log" in p.read_text()]
    assert offenders == []
