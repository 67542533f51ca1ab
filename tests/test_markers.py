"""The test markers stay true, so that ``-m 'not realtime'`` stays the quick loop: a test that
runs the stack against the wall clock (a real-time run, the daemon's own loop, a real-time
plant runner) carries ``realtime`` (a daemon stepped by the test does not); one that runs a
closed-loop scenario in virtual time (the fast sim, the fault harness) carries ``sim`` (or
``realtime``, when it does both). Read from the test files' source: a test's own body and the
module-level helpers and fixtures it names."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
REALTIME = re.compile(r"\b(run_realtime|run_fleet_realtime|RealTimeRunner|LiveRig|FakeHardware)\b"
                      r"|create_task\((d|daemon)\.(run|control_loop)\(\)\)")  # the daemon's loop
SIM = re.compile(r"\b(run_fast|run_fleet_fast|FaultSim)\b")


def _marks(decorators: list[ast.expr]) -> set[str]:
    """The marker names in ``@pytest.mark.NAME`` / ``@pytest.mark.NAME(...)`` decorators."""
    out = set()
    for d in decorators:
        node = d.func if isinstance(d, ast.Call) else d
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute)
                and node.value.attr == "mark"):
            out.add(node.attr)
    return out


def _module_marks(tree: ast.Module) -> set[str]:
    for n in tree.body:
        if isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "pytestmark"
                                             for t in n.targets):
            elts = n.value.elts if isinstance(n.value, ast.List | ast.Tuple) else [n.value]
            return _marks(list(elts))
    return set()


def _unmarked(path: Path) -> list[str]:
    """``file::test: what it runs`` for each test there that lacks the marker it needs."""
    src = path.read_text()
    tree = ast.parse(src)
    module = _module_marks(tree)
    funcs = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)}
    text = {k: ast.get_source_segment(src, n) or "" for k, n in funcs.items()}
    bad = []
    for name, fn in funcs.items():
        if not name.startswith("test_"):
            continue
        seen, todo, body = {name}, [name], ""
        while todo:  # the test and the helpers/fixtures it names, transitively
            k = todo.pop()
            body += text[k]
            for other in funcs:
                if other not in seen and re.search(rf"\b{other}\b", text[k]):
                    seen.add(other)
                    todo.append(other)
        marks = module | _marks(fn.decorator_list)
        rt, sim = REALTIME.search(body), SIM.search(body)
        if rt and "realtime" not in marks:
            bad.append(f"{path.name}::{name}: runs {rt.group(0)} but is not marked realtime")
        elif sim and not marks & {"sim", "realtime"}:
            bad.append(f"{path.name}::{name}: runs {sim.group(0)} but is not marked sim")
    return bad


def test_tests_that_run_the_stack_carry_their_marker() -> None:
    bad = [b for f in sorted(TESTS.glob("test_*.py")) if f.name != Path(__file__).name
           for b in _unmarked(f)]
    assert not bad, "\n".join(bad)


def test_the_guard_sees_an_unmarked_real_time_run(tmp_path: Path) -> None:
    f = tmp_path / "test_x.py"
    f.write_text("import pytest\n\ndef _go():\n    return run_realtime(1)\n\n"
                 "def test_a():\n    _go()\n\n@pytest.mark.realtime\ndef test_b():\n    _go()\n\n"
                 "def test_c():\n    FaultSim()\n")
    assert _unmarked(f) == ["test_x.py::test_a: runs run_realtime but is not marked realtime",
                            "test_x.py::test_c: runs FaultSim but is not marked sim"]


@pytest.mark.parametrize("marker", ["realtime", "sim", "fuzz", "sitl", "slow"])
def test_the_markers_are_registered(marker: str) -> None:
    import tomllib

    conf = tomllib.loads((TESTS.parent / "pyproject.toml").read_text())
    registered = [m.split(":")[0] for m in conf["tool"]["pytest"]["ini_options"]["markers"]]
    assert marker in registered
