"""Scenarios as data: the world, the starting pose, the commands a user would send, and the
criteria that make a run pass.

A scenario file (TOML, ``configs/scenarios/NAME.toml``) is validated by :class:`Scenario`.
:class:`ScriptRunner` is the pure player of its script: given the time and the latest state
message it says which command to send next, and it checks each reply and wait condition. The
same runner drives a fast run (requests go straight to the daemon's handlers) and a real-time
run (requests go over Zenoh), so both send the very same commands.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from rqd.config import ConfigError, Problem, bundled_config_dir
from rqd.config.base import Model
from rqd.drivers.fake.world import World

Vec2 = tuple[float, float]


class Start(Model):
    """Where and how the vehicle starts (disarmed)."""

    posture: Literal["flat", "upright"] = "upright"
    position: Vec2 = (0.0, 0.0)
    yaw: float = Field(0.0, description="Heading [rad], ENU (0 = east)")


class Wait(Model):
    """What to wait for after a step's reply before the next step."""

    seconds: float = Field(0.0, ge=0, le=3600, description="At least this long [s]")
    mode: str | None = Field(None, description="Until state.mode equals this")
    substate: str | None = Field(None, description="Until state.substate equals this")
    timeout: float = Field(60.0, gt=0, le=7200, description="Fail if not reached by then [s]")


class Step(Model):
    """One command of the script."""

    verb: str
    args: dict[str, Any] = Field(default_factory=dict)
    expect: Literal["ok", "refused"] = "ok"
    wait: Wait = Wait()
    note: str = ""


class Criterion(Model):
    """A pass criterion on a measured figure: ``metric op value``, with the paper's figure."""

    metric: str
    op: Literal["<=", ">=", "=="]
    value: float
    paper: float | str | None = None
    label: str = ""

    def holds(self, x: float | None) -> bool:
        """Whether measured ``x`` passes (a missing figure fails)."""
        if x is None or x != x:  # None or NaN
            return False
        if self.op == "<=":
            return x <= self.value
        if self.op == ">=":
            return x >= self.value
        return x == self.value


class Scenario(Model):
    """A whole scenario."""

    name: str = Field(..., pattern=r"^[A-Za-z0-9_.-]{1,40}$")
    description: str = ""
    experiment: str = ""
    world: World = World()
    start: Start = Start()
    steps: tuple[Step, ...] = Field(..., min_length=1)
    criteria: tuple[Criterion, ...] = ()
    time_limit: float = Field(300.0, gt=0, le=36000, description="Whole run [s]")
    config_overrides: dict[str, Any] = Field(default_factory=dict,
                                             description="Merged over the run's config")


def scenario_dir() -> Path:
    """The bundled scenarios."""
    return bundled_config_dir() / "scenarios"


def list_scenarios(folder: Path | None = None) -> list[str]:
    """Names of the scenario files in ``folder`` (default: bundled)."""
    return sorted(p.stem for p in (folder or scenario_dir()).glob("*.toml"))


def load_scenario(name_or_path: str) -> Scenario:
    """A scenario by bundled name or by file path; ConfigError names each problem."""
    p = Path(name_or_path)
    if not p.suffix:
        p = scenario_dir() / f"{name_or_path}.toml"
    src = str(p)
    if not p.is_file():
        known = ", ".join(list_scenarios())
        raise ConfigError(src, [Problem("", f"no scenario {name_or_path!r} (known: {known})")])
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(src, [Problem("", f"TOML syntax error: {e}")]) from None
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ConfigError(src, [Problem(".".join(str(x) for x in er["loc"]), er["msg"])
                                for er in e.errors()]) from None


@dataclass
class StepRecord:
    """What happened to one step."""

    index: int
    verb: str
    sent_at: float | None = None
    reply: dict[str, Any] | None = None
    reached_at: float | None = None
    error: str = ""


@dataclass
class ScriptRunner:
    """Plays a scenario's steps against state messages; pure (time comes in)."""

    scenario: Scenario
    records: list[StepRecord] = field(default_factory=list)
    index: int = 0
    _waiting_reply: bool = False
    _reply_at: float | None = None
    failed: str = ""

    @property
    def done(self) -> bool:
        """All steps sent, answered and waited for."""
        return (self.index >= len(self.scenario.steps) and not self._waiting_reply
                and self._reply_at is None)

    @property
    def finished(self) -> bool:
        """Done or failed."""
        return self.done or bool(self.failed)

    def poll(self, t: float, state: dict[str, Any] | None) -> Step | None:
        """The step to send now, if any; call :meth:`on_reply` with its reply."""
        if self.finished or self._waiting_reply:
            return None
        if self._reply_at is not None:
            step = self.scenario.steps[self.index - 1]
            if not (t - self._reply_at >= step.wait.seconds and self._reached(step.wait, state)):
                if t - self._reply_at > step.wait.timeout:
                    want = ", ".join(f"{k}={v}" for k, v in (("mode", step.wait.mode),
                                                             ("substate", step.wait.substate))
                                     if v is not None)
                    have = (f"{state.get('mode')}/{state.get('substate')}" if state
                            else "no state")
                    self.failed = (f"step {self.index} ({step.verb}): waited "
                                   f"{step.wait.timeout:g} s for {want or 'time'}; have {have}")
                    self.records[-1].error = self.failed
                return None
            self.records[-1].reached_at = t
            self._reply_at = None
        if self.index >= len(self.scenario.steps):
            return None
        step = self.scenario.steps[self.index]
        self.records.append(StepRecord(self.index + 1, step.verb, sent_at=t))
        self.index += 1
        self._waiting_reply = True
        return step

    def on_reply(self, t: float, reply: dict[str, Any]) -> None:
        """The reply to the step last returned by :meth:`poll`."""
        step = self.scenario.steps[self.index - 1]
        rec = self.records[-1]
        rec.reply = reply
        self._waiting_reply = False
        ok = reply.get("ok") is True
        if ok != (step.expect == "ok"):
            msg = reply.get("error", {}).get("message", "") if not ok else "accepted"
            self.failed = f"step {self.index} ({step.verb}): expected {step.expect}, got {msg}"
            rec.error = self.failed
            return
        self._reply_at = t

    @staticmethod
    def _reached(w: Wait, state: dict[str, Any] | None) -> bool:
        return True if w.mode is None and w.substate is None else (
            state is not None
            and (w.mode is None or state.get("mode") == w.mode)
            and (w.substate is None or state.get("substate") == w.substate))

    def summary(self) -> list[dict[str, Any]]:
        """The steps as JSON-able records."""
        return [r.__dict__.copy() for r in self.records]
