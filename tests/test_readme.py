"""The README stays true: its quick start, its failsafe table, its CLI table."""

from __future__ import annotations

from pathlib import Path

from rqd.cli import COMMANDS
from rqd.core import failsafe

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


def test_fault_catalogue_names_tests_that_exist() -> None:
    """Every ``tests/file.py::name`` (or ``::name`` after one) in the fault catalogue's
    test column is a test function in that file."""
    import re

    tests = Path(__file__).resolve().parent
    sec = README[README.index("### Fault catalogue"):README.index("## Performance")]
    rows = [ln for ln in sec.splitlines() if ln.startswith("| ") and not ln.startswith("| fault")]
    assert len(rows) >= 20
    missing, named = [], 0
    for row in rows:
        cell, current = row.rstrip("|").split("|")[-1], None
        for m in re.finditer(r"`(test_\w+\.py)?(?:::(\w+))?`", cell):
            current = m.group(1) or current
            if current is None:
                continue
            named += 1
            src = (tests / current).read_text()
            if m.group(2) and not re.search(rf"def {m.group(2)}\b", src):
                missing.append(f"{current}::{m.group(2)}")
    assert named >= len(rows) and not missing, missing
