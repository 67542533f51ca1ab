"""Packaging: the package list matches the tree, and a built wheel imports rqd.drivers and
rqd.controllers with the bundled configs inside."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOP = {"rqd": "rqd", "drivers": "rqd.drivers", "controllers": "rqd.controllers",
       "configs": "rqd.configs"}


def _tree_packages() -> set[str]:
    found = set()
    for top, name in TOP.items():
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top)
            found.add(".".join([name, *rel.parts]))
    return found


def test_package_list_matches_tree() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(meta["tool"]["setuptools"]["packages"])
    assert listed == _tree_packages()


def test_no_generic_top_level_names() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert all(p == "rqd" or p.startswith("rqd.") for p in meta["tool"]["setuptools"]["packages"])


@pytest.mark.slow
def test_wheel_installs_and_imports(tmp_path: Path) -> None:
    out = tmp_path / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(out), str(ROOT)], timeout=300, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("rqd-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    for must in ("rqd/drivers/__init__.py", "rqd/controllers/__init__.py",
                 "rqd/configs/sim.toml", "rqd/configs/roller-quadrotor.toml",
                 "rqd/configs/jetson.toml", "rqd/py.typed"):
        assert must in names, must
    assert not any(n.startswith(("drivers/", "controllers/", "configs/", "tests/"))
                   for n in names)
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(whl)], check=True, timeout=300, capture_output=True)
    # -S: no site-packages, so the editable install of the work tree cannot answer
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import rqd.drivers, rqd.controllers;"
            "import importlib.resources as r; assert (r.files('rqd.configs') / 'sim.toml')"
            ".is_file(); print(rqd.drivers.__file__)")
    r = subprocess.run([sys.executable, "-S", "-c", code, str(target)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith(str(target))
