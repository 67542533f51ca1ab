"""rqd pki (rqd.net.pki, rqd pki CLI): a fleet CA, node certificates with their role, names and
file modes, rqd's own check of a node's TLS files, expiry as a health item, the MAVLink
signing key; and the config rules around them (no plain listener off loopback unless allowed,
and then `rqd config check` warns)."""

from __future__ import annotations

import datetime as dt
import json
import stat
from pathlib import Path

import pydantic
import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID
from support.pki_support import make_pki

from rqd.cli import main as rqd_main
from rqd.config import bundled_config_dir, load_config
from rqd.config.zenoh import Tls, Zenoh
from rqd.net.pki import (
    CertificateWatch,
    PkiError,
    check_tls,
    init_ca,
    issue,
    load_info,
    mavlink_key,
    tls_certificates,
)
from rqd.runtime.secrets import read_signing_key


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_init_and_issue_make_the_right_files(tmp_path: Path) -> None:
    ca = init_ca(tmp_path / "ca", name="lab CA")
    assert ca.is_ca and ca.subject == "CN=lab CA,O=rqd"
    assert _mode(tmp_path / "ca" / "ca-key.pem") == 0o600
    assert _mode(tmp_path / "ca") == 0o700
    v = issue(tmp_path / "ca", "rq1", "vehicle", sans=("10.0.0.7",))
    o = issue(tmp_path / "ca", "alice", "operator")
    assert _mode(v.private_key) == 0o600 and _mode(o.private_key) == 0o600
    assert v.info.common_name == "rq1" and v.info.role == "vehicle"
    assert v.info.issuer == ca.subject and not v.info.is_ca
    assert v.info.sans == ("rq1", "rq1.local", "10.0.0.7")  # a listener's names
    assert o.info.role == "operator" and o.info.sans == ("alice",)
    eku = {c: x509.load_pem_x509_certificate(i.certificate.read_bytes()).extensions
           .get_extension_for_class(x509.ExtendedKeyUsage).value for c, i in (("v", v), ("o", o))}
    assert set(eku["v"]) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert list(eku["o"]) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    # both pass rqd's own check against their CA
    check_tls(Tls(root_ca_certificate=tmp_path / "ca" / "ca.pem",
                  listen_certificate=v.certificate, listen_private_key=v.private_key))


def test_nothing_is_ever_overwritten_and_bad_input_is_named(tmp_path: Path) -> None:
    init_ca(tmp_path)
    with pytest.raises(PkiError, match="has a CA"):
        init_ca(tmp_path)
    issue(tmp_path, "rq1", "vehicle")
    with pytest.raises(PkiError, match=r"rq1\.pem exists already"):
        issue(tmp_path, "rq1", "vehicle")
    with pytest.raises(PkiError, match="role 'pilot'"):
        issue(tmp_path, "x", "pilot")  # type: ignore[arg-type]
    with pytest.raises(PkiError, match="name 'a b'"):
        issue(tmp_path, "a b", "operator")
    with pytest.raises(PkiError, match="san 'no spaces'"):
        issue(tmp_path, "rq2", "vehicle", sans=("no spaces",))
    with pytest.raises(PkiError, match="does not exist"):
        issue(tmp_path / "nowhere", "rq3", "vehicle")
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(PkiError, match="not a PEM certificate"):
        load_info(tmp_path / "junk.pem")


def test_check_tls_refuses_with_the_reason(tmp_path: Path) -> None:
    fleet, other = make_pki(tmp_path / "f"), make_pki(tmp_path / "o", name="other CA")
    mine, mine_key = fleet.node("rq1", "vehicle", days=2)
    theirs, theirs_key = other.node("rq1", "vehicle")
    with pytest.raises(PkiError, match=r"listen_certificate: .* is issued by CN=other CA,O=rqd, "
                                       r"not by the fleet CA of zenoh.tls.root_ca_certificate"):
        check_tls(Tls(root_ca_certificate=fleet.ca, listen_certificate=theirs,
                      listen_private_key=theirs_key))
    with pytest.raises(PkiError, match=r"listen_private_key: .* is not the key of"):
        check_tls(Tls(root_ca_certificate=fleet.ca, listen_certificate=mine,
                      listen_private_key=theirs_key))
    with pytest.raises(PkiError, match="is not a CA certificate"):
        check_tls(Tls(root_ca_certificate=mine))
    later = dt.datetime.now(dt.UTC) + dt.timedelta(days=400)
    with pytest.raises(PkiError, match=r"connect_certificate: .* expired on"):
        check_tls(Tls(root_ca_certificate=fleet.ca, connect_certificate=mine,
                      connect_private_key=mine_key), now=dt.datetime.now(dt.UTC)
                  + dt.timedelta(days=2.5))
    with pytest.raises(PkiError, match=r"root_ca_certificate: .* expired on"):
        check_tls(Tls(root_ca_certificate=fleet.ca), now=later)
    future = issue(fleet.folder, "tomorrow", "operator",
                   now=dt.datetime.now(dt.UTC) + dt.timedelta(days=1))
    with pytest.raises(PkiError, match="is not valid before"):
        check_tls(Tls(root_ca_certificate=fleet.ca, connect_certificate=future.certificate,
                      connect_private_key=future.private_key))


def test_expiry_is_a_health_item_and_an_event(tmp_path: Path) -> None:
    pki = make_pki(tmp_path)
    pki.node("rq1", "vehicle", days=2)
    tls = pki.listener("rq1")
    certs = tls_certificates(tls)
    assert [w for w, _ in certs] == ["zenoh.tls.root_ca_certificate",
                                     "zenoh.tls.listen_certificate",
                                     "zenoh.tls.connect_certificate"]
    watch = CertificateWatch(certs, warn_days=1.0)
    t0 = certs[1][1].not_after
    h, ev = watch.update(t0 - dt.timedelta(days=1.5), t=1.0)
    assert h["ok"] and h["state"] == "ok" and ev == []
    h, ev = watch.update(t0 - dt.timedelta(hours=12), t=2.0)
    assert not h["ok"] and h["state"] == "expiring"
    assert h["expires_in_s"] == pytest.approx(12 * 3600)
    assert [e["setting"] for e in ev] == ["zenoh.tls.listen_certificate",
                                          "zenoh.tls.connect_certificate"]
    assert ev[0]["level"] == "warning" and ev[0]["kind"] == "certificate"
    assert "expires in 0.5 days" in ev[0]["message"] and "rqd pki issue" in ev[0]["message"]
    assert watch.update(t0 - dt.timedelta(hours=11), t=3.0)[1] == []  # once per change
    h, ev = watch.update(t0 + dt.timedelta(seconds=1), t=4.0)
    by = {e["setting"]: e for e in ev}
    assert h["state"] == "expired" and by["zenoh.tls.listen_certificate"]["level"] == "error"
    assert "has expired" in by["zenoh.tls.listen_certificate"]["message"]
    assert "zenoh.tls.root_ca_certificate" not in by  # the CA: a year left


def test_mavlink_key_is_a_signing_key(tmp_path: Path) -> None:
    p = mavlink_key(tmp_path)
    assert _mode(p) == 0o600
    key = read_signing_key(p)
    assert len(key) == 32 and key.hex() == p.read_text().strip()
    with pytest.raises(PkiError, match="exists already"):
        mavlink_key(tmp_path)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "pki"
    assert rqd_main(["pki", "init", str(d)]) == 0
    assert "fingerprint SHA-256" in capsys.readouterr().out
    assert rqd_main(["pki", "issue", str(d), "ground", "--role", "router", "--san",
                     "192.168.1.10"]) == 0
    out = capsys.readouterr().out
    assert 'listen = ["tls/0.0.0.0:7448"]' in out and "enable_mtls = true" in out
    assert "ground, ground.local, 192.168.1.10" in out
    snippet = "\n".join(ln for ln in out.splitlines() if not ln.startswith("#"))
    cfg = tmp_path / "r.toml"
    cfg.write_text('include = ["router.toml"]\n' + snippet.replace("listen_private_key", "#"
                   ).replace("listen_certificate", "listen_certificate") + "\n")
    assert rqd_main(["pki", "issue", str(d), "alice", "--role", "operator"]) == 0
    out = capsys.readouterr().out
    assert "connect_certificate" in out and 'cert_common_names = ["alice"]' in out
    assert rqd_main(["pki", "show", str(d / "alice.pem"), "--ca", str(d / "ca.pem")]) == 0
    out = capsys.readouterr().out
    assert "CN=alice,OU=operator,O=rqd" in out and "role         operator" in out
    assert "issued by" in out and ": yes" in out and "days left" in out
    assert rqd_main(["pki", "show", str(d / "alice.pem"), "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["role"] == "operator" and j["issuer"] == "CN=rqd fleet CA,O=rqd"
    assert len(j["fingerprint_sha256"].split(":")) == 32
    assert rqd_main(["pki", "issue", str(d), "alice", "--role", "operator"]) == 1
    assert "exists already" in capsys.readouterr().err
    assert rqd_main(["pki", "mavlink-key", str(d)]) == 0
    assert "[links.fc.signing]" in capsys.readouterr().out


def test_plain_listeners_off_loopback_need_the_flag_and_are_warned_about(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(pydantic.ValidationError, match="allow_plaintext"):
        Zenoh(listen=("tcp/0.0.0.0:7447",))
    for ok in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1", "udp/127.0.0.5:9"):
        assert Zenoh(listen=(ok,)).plaintext_warnings() == []
    z = Zenoh(listen=("tcp/0.0.0.0:7447",), allow_plaintext=True)
    assert len(z.plaintext_warnings()) == 1
    with pytest.raises(pydantic.ValidationError, match=r"needs \[zenoh.tls\]"):
        Zenoh(connect=("tls/rq1.local:7447",))
    with pytest.raises(pydantic.ValidationError, match="listen_private_key go together"):
        Tls(root_ca_certificate=Path("/ca"), listen_certificate=Path("/c"))
    f = tmp_path / "plain.toml"
    f.write_text('include = ["jetson.toml"]\n[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\n')
    assert rqd_main(["config", "check", str(f)]) == 1
    assert "zenoh.allow_plaintext = true" in capsys.readouterr().out
    f.write_text('include = ["jetson.toml"]\n[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\n'
                 "allow_plaintext = true\n")
    assert rqd_main(["config", "check", str(f)]) == 0
    out = capsys.readouterr().out
    assert "warning: zenoh.listen: tcp/0.0.0.0:7447 is a plain (unencrypted) listener" in out
    assert rqd_main(["config", "check", str(bundled_config_dir() / "jetson.toml")]) == 0
    assert "warning" not in capsys.readouterr().out


def test_the_jetson_default_is_mtls_and_signing() -> None:
    cfg = load_config(bundled_config_dir() / "jetson.toml")
    z = cfg.zenoh
    assert z.tls is not None and z.tls.enable_mtls and z.tls.verify_name_on_connect
    assert z.listen == ("tls/0.0.0.0:7447",) and not z.allow_plaintext
    assert z.usrpwd is not None and z.access is not None and z.access.enabled
    assert cfg.links.fc.signing is not None
    assert str(cfg.links.fc.signing.key_file) == "/etc/rqd/mavlink-signing.key"


def test_config_check_files_checks_what_rqd_run_would(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    pki, other = make_pki(tmp_path / "f"), make_pki(tmp_path / "o", name="other CA")
    cert, key = pki.node("rq1", "vehicle", days=10)  # inside the 30-day warning
    dic = tmp_path / "users.txt"
    dic.write_text("operator:pw\n")
    dic.chmod(0o600)
    signing_key = mavlink_key(tmp_path)

    def cfg(cert: Path, key: Path) -> Path:
        f = tmp_path / "v.toml"
        f.write_text(f'include = ["jetson.toml"]\n[links.fc]\nsigning = {{key_file = '
                     f'"{signing_key}"}}\n'
                     f'[zenoh.usrpwd]\ndictionary_file = "{dic}"\n[zenoh.tls]\n'
                     f'root_ca_certificate = "{pki.ca}"\nlisten_certificate = "{cert}"\n'
                     f'listen_private_key = "{key}"\nconnect_certificate = "{cert}"\n'
                     f'connect_private_key = "{key}"\n')
        return f

    assert rqd_main(["config", "check", "--files", str(cfg(cert, key))]) == 0
    out = capsys.readouterr().out
    assert "warning: zenoh.tls.listen_certificate" in out and "expires in 10.0 days" in out
    theirs, theirs_key = other.node("rq1", "vehicle")
    assert rqd_main(["config", "check", "--files", str(cfg(theirs, theirs_key))]) == 1
    assert "is issued by CN=other CA,O=rqd, not by the fleet CA" in capsys.readouterr().out
    # without --files the same config is only the schema: good
    assert rqd_main(["config", "check", str(cfg(theirs, theirs_key))]) == 0
