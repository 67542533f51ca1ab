"""The layers hold: controllers/ and drivers/ import nothing of the application (only the
config schema, and drivers the controllers' numerics), and the daemon's entry point loads no
module of the simulation, the benches or the fakes."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

ALLOWED = {
    "controllers": ("rqd.controllers", "rqd.config"),
    "drivers": ("rqd.drivers", "rqd.controllers", "rqd.config"),
}
"""What each layer's modules may import of rqd (the config schema is everyone's leaf)."""


def _rqd_imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("rqd")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("rqd"):
            out.append((node.lineno, node.module))
    return out


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_a_layer_imports_nothing_of_the_application(layer: str) -> None:
    bad = [f"{p.relative_to(ROOT)}:{line}: imports {mod}"
           for p in sorted((ROOT / layer).rglob("*.py"))
           for line, mod in _rqd_imports(p)
           if not any(mod == ok or mod.startswith(ok + ".") for ok in ALLOWED[layer])]
    assert not bad, "\n".join(bad)


def test_the_daemons_entry_point_loads_no_simulation() -> None:
    code = (
        "import json, sys\n"
        "from rqd.cli import build_parser\n"
        "build_parser('run')\n"
        "import rqd.cli.run, rqd.runtime.daemon, rqd.runtime.hardware\n"
        "print(json.dumps(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    loaded = json.loads(out)
    bad = [m for m in loaded if m.startswith(("rqd.sim", "rqd.drivers.fake", "rqd.bench"))]
    assert not bad, bad
    assert "rqd.runtime.daemon" in loaded  # the check saw the daemon's modules


def test_rqd_has_at_most_a_dozen_modules_at_its_top() -> None:
    top = [p.name for p in (ROOT / "rqd").iterdir()
           if (p.suffix == ".py" or (p / "__init__.py").exists())]
    assert len(top) <= 12, sorted(top)
