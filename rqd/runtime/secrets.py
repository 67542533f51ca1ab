"""Secret files: passwords, user dictionaries, private keys and signing keys live in files of
their own, readable by the service user only, and never in a config, a log or ``config show``.

A config names the file (a path); this module refuses one that is missing, not a regular file,
open to the group or to others (any of the mode's 0o077 bits), or unreadable by this process,
with an error that names the file and says what to do.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rqd.config import Config

__all__ = ["SecretFileError", "check_config_secrets", "check_secret_file", "read_secret",
           "read_secret_text"]

MAX_SECRET_BYTES = 1 << 20
"""Larger files are refused: a secret is small (a dictionary of users stays far below this)."""


class SecretFileError(ValueError):
    """A secret file that cannot be used; the message names the file."""


def check_secret_file(path: str | os.PathLike[str], what: str) -> Path:
    """Refuse ``path`` unless it is a regular file with no group or other permission bits.

    ``what`` names the setting in the error (e.g. ``zenoh.usrpwd.password_file``); a leading
    ``~`` is the user's home.
    """
    p = Path(path).expanduser()
    try:
        st = p.stat()
    except FileNotFoundError:
        raise SecretFileError(f"{what}: secret file {p} does not exist") from None
    except OSError as e:
        raise SecretFileError(f"{what}: cannot stat secret file {p}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SecretFileError(f"{what}: secret file {p} is not a regular file")
    loose = st.st_mode & 0o077
    if loose:
        raise SecretFileError(
            f"{what}: secret file {p} is accessible to its group or to others (mode "
            f"{stat.S_IMODE(st.st_mode):04o}); make it readable by the service user only: "
            f"chmod 600 {p}")
    if st.st_size > MAX_SECRET_BYTES:
        raise SecretFileError(f"{what}: secret file {p} is {st.st_size} bytes, more than "
                              f"{MAX_SECRET_BYTES} (not a secret file?)")
    return p


def read_secret(path: str | os.PathLike[str], what: str) -> bytes:
    """The bytes of a secret file that passes :func:`check_secret_file`."""
    p = check_secret_file(path, what)
    try:
        return p.read_bytes()
    except PermissionError:
        raise SecretFileError(f"{what}: secret file {p} is not readable by this user (uid "
                              f"{os.geteuid()}); it must belong to the service user") from None
    except OSError as e:
        raise SecretFileError(f"{what}: cannot read secret file {p}: {e.strerror}") from None


def read_secret_text(path: str | os.PathLike[str], what: str) -> str:
    """A one-line secret (a password): UTF-8, the trailing newline dropped, not empty."""
    raw = read_secret(path, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SecretFileError(f"{what}: secret file {path} is not UTF-8 text") from None
    text = text.removesuffix("\n").removesuffix("\r")
    if not text:
        raise SecretFileError(f"{what}: secret file {path} is empty")
    if "\n" in text:
        raise SecretFileError(f"{what}: secret file {path} must hold one line (the secret)")
    return text


def read_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The MAVLink signing key in the secret file ``path`` (``links.fc.signing.key_file``):
    64 hex digits, a passphrase or 32 raw bytes (:func:`rqd.drivers.mavlink_signing.parse_key`)."""
    from rqd.drivers.mavlink_signing import parse_key

    what = "links.fc.signing.key_file"
    try:
        return parse_key(read_secret(path, what), f"{what}: {path}")
    except ValueError as e:
        raise SecretFileError(str(e)) from None


def check_config_secrets(cfg: Config) -> None:
    """Check every secret file ``cfg`` names (Zenoh password and dictionary, TLS private keys,
    the MAVLink signing key) before anything starts: :class:`SecretFileError` names the first
    bad one. ``rqd run`` calls it right after loading the config."""
    from rqd.net.session import config_dict

    config_dict(cfg.zenoh)
    if cfg.links.fc.signing is not None:
        read_signing_key(cfg.links.fc.signing.key_file)
