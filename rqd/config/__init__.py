"""rqd's configuration: one validated, frozen tree loaded from TOML files.

A file may name others to build on with a top-level ``include = ["FILE", ...]``: each is
resolved against the including file's folder, then against the bundled ``configs/`` folder,
loaded first, and overridden key by key by the including file.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError

from rqd.config.base import Model
from rqd.config.controllers import Controllers
from rqd.config.estimator import Estimator
from rqd.config.links import Links
from rqd.config.runtime import Failsafe, Fakes, Foxglove, Logging, Loop
from rqd.config.vehicle import Vehicle
from rqd.config.zenoh import Zenoh

__all__ = ["Config", "ConfigError", "Problem", "bundled_config_dir", "load_config",
           "parse_config"]

MAX_INCLUDE_DEPTH = 8


class Config(Model):
    """The whole stack's configuration."""

    vehicle: Vehicle = Field(..., description="The physical vehicle")
    controllers: Controllers = Controllers()
    estimator: Estimator = Estimator()
    links: Links = Field(..., description="Hardware links")
    zenoh: Zenoh = Zenoh()
    loop: Loop = Loop()
    failsafe: Failsafe = Failsafe()
    logging: Logging = Logging()
    foxglove: Foxglove = Foxglove()
    fakes: Fakes = Fakes()


@dataclass(frozen=True)
class Problem:
    """One thing wrong in a config: where (dotted key path) and what was expected."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class ConfigError(Exception):
    """A config that cannot be used; ``problems`` lists each thing wrong."""

    def __init__(self, source: str, problems: list[Problem]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(str(p) for p in problems))

    def __iter__(self) -> Iterator[Problem]:
        return iter(self.problems)


def bundled_config_dir() -> Path:
    """The configs/ folder shipped with the package."""
    return Path(str(resources.files("rqd.configs")))


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _resolve(name: str, folder: Path) -> Path | None:
    for base in (folder, bundled_config_dir()):
        p = (base / name).resolve()
        if p.is_file():
            return p
    return None


def _read(path: Path, depth: int, seen: tuple[Path, ...]) -> dict[str, Any]:
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(src, [Problem("", "file not found")]) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(src, [Problem("", f"cannot read: {e}")]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        # tomllib's message carries "(at line L, column C)"
        raise ConfigError(src, [Problem("", f"TOML syntax error: {e}")]) from None
    inc = data.pop("include", [])
    if isinstance(inc, str):
        inc = [inc]
    if not isinstance(inc, list) or not all(isinstance(i, str) for i in inc):
        raise ConfigError(src, [Problem("include", "expected a file name or a list of them")])
    if inc and depth >= MAX_INCLUDE_DEPTH:
        raise ConfigError(src, [Problem("include", f"nested deeper than {MAX_INCLUDE_DEPTH}")])
    merged: dict[str, Any] = {}
    for name in inc:
        p = _resolve(name, path.parent)
        if p is None:
            raise ConfigError(src, [Problem("include", f"{name!r} not found next to the file "
                                                       "or in the bundled configs")])
        if p in seen:
            raise ConfigError(src, [Problem("include", f"{name!r} includes itself")])
        merged = _merge(merged, _read(p, depth + 1, (*seen, p)))
    return _merge(merged, data)


def _problems(err: ValidationError) -> list[Problem]:
    out = []
    for e in err.errors():
        path = ".".join(str(x) for x in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key is missing"
        elif "input" in e and "got" not in msg and not isinstance(e["input"], dict):
            msg = f"{msg} (got {e['input']!r})"
        out.append(Problem(path, msg))
    return out


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate a dict into a Config, raising ConfigError with every problem."""
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(source, _problems(e)) from None


def load_config(path: str | Path) -> Config:
    """Load, merge includes and validate a TOML config file."""
    p = Path(path)
    data = _read(p.resolve() if p.exists() else p, 0, ())
    return parse_config(data, str(path))
