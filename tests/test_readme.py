"""The README stays true: its quick start, its failsafe table, its CLI table."""

from __future__ import annotations

from pathlib import Path

from rqd import failsafe
from rqd.cli import COMMANDS

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def test_quick_start_is_two_make_targets() -> None:
    assert "make sim " in README and "make test " in README
    make = (Path(__file__).resolve().parent.parent / "Makefile").read_text()
    assert "\nsim:" in make and "\ntest:" in make


def test_every_failsafe_documented() -> None:
    for c in failsafe.catalogue():
        assert f"`{c['kind']}`" in README, c["kind"]


def test_every_command_documented() -> None:
    for name in COMMANDS:
        assert f"`rqd {name}" in README, name
