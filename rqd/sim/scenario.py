"""Scenarios as data: the world, the starting pose, the commands a user would send, and the
criteria that make a run pass.

A scenario file (TOML, ``configs/scenarios/NAME.toml``) is validated by :class:`Scenario`.
:class:`ScriptRunner` is the pure player of its script: given the time and the latest state
message it says which command to send next, and it checks each reply and wait condition. The
same runner drives a fast run (requests go straight to the daemon's handlers) and a real-time
run (requests go over Zenoh), so both send the very same commands.

Beyond requests: a step ``verb = "pilot"`` with a ``[steps.pilot]`` table is the scripted RC
pilot of experiment 1 (:mod:`rqd.sim.pilot`), flown by the runner, not sent to rqd. ``[vars]``
names numbers that any value written ``"${expr}"`` uses (+ - * / and parentheses), so a run
can change them: ``rqd sim --scenario exp6 --set duration=2880``. A criterion may carry the
paper's figure (``paper``), an ``aim`` past the paper's bar (reported as met or not), ``gate =
false`` (reported, never fails the run) or ``op = "report"`` (a figure with no bar). ``[paper]``
holds reference data for reports (experiment 6's Table 1). ``[fleet]`` says where the
vehicles of ``rqd sim --vehicles N`` start (:class:`Fleet`) and what the fleet must meet.
"""

from __future__ import annotations

import ast
import math
import operator
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from rqd.config import ConfigError, Problem, bundled_config_dir
from rqd.config.base import Model
from rqd.drivers.fake.world import World
from rqd.sim.pilot import PilotSpec

Vec2 = tuple[float, float]


class Start(Model):
    """Where and how the vehicle starts (disarmed). The flight controller's position origin
    is where it boots, and rqd's frame is the FC's: keep ``position`` at the origin for
    scenarios whose paths and metrics compare with the world (move the world instead)."""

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
    pilot: PilotSpec | None = Field(None, description="verb 'pilot': the scripted RC pilot "
                                                      "(not a request to rqd)")

    @model_validator(mode="after")
    def _pilot_block(self) -> Step:
        if (self.verb == "pilot") != (self.pilot is not None):
            raise ValueError("a 'pilot' step needs a [steps.pilot] table, and only it has one")
        return self


class Criterion(Model):
    """A pass criterion on a measured figure: ``metric op value``, with the paper's figure."""

    metric: str
    op: Literal["<=", ">=", "==", "report"]
    """``report``: a figure shown beside the paper's, with no bar (passes when measured)."""
    value: float = 0.0
    paper: float | str | None = None
    label: str = ""
    aim: float | None = Field(None, description="Where we aim past the paper's bar (reported)")
    gate: bool = Field(True, description="False: reported beside the paper, never fails the run")
    note: str = ""

    def aim_met(self, x: float | None) -> bool | None:
        """Whether ``x`` also meets :attr:`aim` (None without an aim)."""
        if self.aim is None:
            return None
        return Criterion(metric=self.metric, op=self.op, value=self.aim).holds(x)

    def holds(self, x: float | None) -> bool:
        """Whether measured ``x`` passes (a missing figure fails)."""
        if x is None or x != x:  # None or NaN
            return False
        if self.op == "report":
            return True
        if self.op == "<=":
            return x <= self.value
        if self.op == ">=":
            return x >= self.value
        return x == self.value


class FleetVehicle(Model):
    """One vehicle of a fleet run, by its place in the fleet (the first is rq1)."""

    offset: Vec2 | None = Field(None, description="Its start in the shared world [m] "
                                                  "(default: its index times Fleet.spacing)")
    yaw: float | None = Field(None, ge=-2 * math.pi, le=2 * math.pi,
                              description="Its start heading [rad] (default: the scenario's "
                                          "plus its index times Fleet.yaw_step)")
    scenario: str | None = Field(None, description="Another scenario for this vehicle "
                                                   "(bundled name or file)")


def _fleet_criteria() -> tuple[Criterion, ...]:
    return (Criterion(metric="vehicle_contacts", op="<=", value=0,
                      label="no contact with another vehicle"),
            Criterion(metric="min_vehicle_gap_m", op="report",
                      label="closest gap to another vehicle [m]"))


class Fleet(Model):
    """Where the vehicles of ``rqd sim --vehicles N`` start and what they must meet. Each
    vehicle flies the scenario in its own frame (its start is its frame's origin, as a real
    flight controller's is where it boots); the frames are placed in one shared world, whose
    boxes are every vehicle's world boxes, and each vehicle is a moving obstacle to all."""

    spacing: Vec2 = Field((0.0, 2.0), description="Vehicle i (from 0) starts at i * spacing "
                                                  "in the shared world [m]")
    yaw_step: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi,
                            description="... turned by i * yaw_step from the start yaw [rad]")
    vehicles: tuple[FleetVehicle, ...] = Field((), max_length=256,
                                               description="Per-vehicle overrides, by index")
    criteria: tuple[Criterion, ...] = Field(default_factory=_fleet_criteria,
                                            description="Judged per vehicle on its fleet "
                                                        "figures (vehicle_contacts, "
                                                        "min_vehicle_distance_m, "
                                                        "min_vehicle_gap_m)")

    def placement(self, i: int, start_yaw: float) -> tuple[Vec2, float]:
        """Vehicle ``i``'s (offset [m], start yaw [rad])."""
        over = self.vehicles[i] if i < len(self.vehicles) else FleetVehicle()
        off = over.offset if over.offset is not None else (i * self.spacing[0],
                                                           i * self.spacing[1])
        yaw = over.yaw if over.yaw is not None else start_yaw + i * self.yaw_step
        return off, yaw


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
    vars: dict[str, float] = Field(default_factory=dict,
                                   description="Values a '${expr}' string uses (rqd sim --set)")
    paper: dict[str, Any] = Field(default_factory=dict,
                                  description="The paper's reference figures (reports, tables)")
    fleet: Fleet = Field(default_factory=Fleet,
                         description="rqd sim --vehicles N: where the vehicles start")


def scenario_dir() -> Path:
    """The bundled scenarios."""
    return bundled_config_dir() / "scenarios"


def list_scenarios(folder: Path | None = None) -> list[str]:
    """Names of the scenario files in ``folder`` (default: bundled)."""
    return sorted(p.stem for p in (folder or scenario_dir()).glob("*.toml"))


_VAR = re.compile(r"^\$\{(.+)\}$")
_OPS: dict[type, Any] = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
                         ast.Div: operator.truediv, ast.USub: operator.neg}


def _eval(expr: str, env: dict[str, float]) -> float:
    """A tiny arithmetic evaluator: numbers, names of ``env``, + - * / and parentheses."""
    def ev(n: ast.AST) -> float:
        if isinstance(n, ast.Expression):
            return ev(n.body)
        if isinstance(n, ast.Constant) and isinstance(n.value, int | float):
            return float(n.value)
        if isinstance(n, ast.Name):
            if n.id not in env:
                raise ValueError(f"unknown variable {n.id!r} (known: {', '.join(env) or 'none'})")
            return float(env[n.id])
        if isinstance(n, ast.BinOp) and type(n.op) in _OPS:
            return float(_OPS[type(n.op)](ev(n.left), ev(n.right)))
        if isinstance(n, ast.UnaryOp) and type(n.op) in _OPS:
            return float(_OPS[type(n.op)](ev(n.operand)))
        raise ValueError(f"not allowed in '${{{expr}}}': {type(n).__name__}")
    try:
        return ev(ast.parse(expr, mode="eval"))
    except SyntaxError as e:
        raise ValueError(f"bad expression '${{{expr}}}': {e.msg}") from None
    except ZeroDivisionError:
        raise ValueError(f"division by zero in '${{{expr}}}'") from None


def substitute(data: Any, env: dict[str, float], where: str = "") -> Any:
    """``data`` with every string ``"${expr}"`` replaced by its value (ValueError names where)."""
    if isinstance(data, dict):
        return {k: substitute(v, env, f"{where}.{k}" if where else str(k))
                for k, v in data.items()}
    if isinstance(data, list):
        return [substitute(v, env, f"{where}.{i}") for i, v in enumerate(data)]
    if isinstance(data, str):
        m = _VAR.match(data.strip())
        if m:
            try:
                return _eval(m.group(1), env)
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from None
    return data


def parse_sets(items: list[str] | None) -> dict[str, float]:
    """``NAME=VALUE`` strings (rqd sim --set) as a dict; ValueError names a bad one."""
    out: dict[str, float] = {}
    for it in items or ():
        name, sep, val = it.partition("=")
        if not sep or not name.strip().isidentifier():
            raise ValueError(f"--set {it!r}: expected NAME=NUMBER")
        try:
            out[name.strip()] = float(val)
        except ValueError:
            raise ValueError(f"--set {it!r}: {val!r} is not a number") from None
    return out


def load_scenario(name_or_path: str, overrides: dict[str, float] | None = None) -> Scenario:
    """A scenario by bundled name or by file path, ``overrides`` replacing its ``vars``;
    ConfigError names each problem."""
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
    raw_vars = data.get("vars", {})
    if not isinstance(raw_vars, dict):
        raise ConfigError(src, [Problem("vars", "must be a table of numbers")])
    unknown = sorted(set(overrides or {}) - set(raw_vars))
    if unknown:
        known = ", ".join(sorted(raw_vars)) or "none"
        raise ConfigError(src, [Problem("vars", f"no variable {u!r} to set (known: {known})")
                                for u in unknown])
    env = {**raw_vars, **(overrides or {})}
    try:
        env = {k: float(v) for k, v in env.items()}
        body = substitute({k: v for k, v in data.items() if k != "vars"}, env)
    except (TypeError, ValueError) as e:
        raise ConfigError(src, [Problem("", str(e))]) from None
    data = {**body, "vars": env} if raw_vars else body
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


MOVES: dict[str, tuple[str, float]] = {
    "roll": ("xy", 0.02), "goto": ("xy", 0.02), "takeoff": ("z", 0.1), "transition": ("theta", 0.3)}
"""What an accepted step of each verb must move before its wait ends: (what, at least)
[m or rad]. A step whose effect never showed (a wait met by a state from before it) fails."""


def _where(state: dict[str, Any], what: str) -> float | tuple[float, float] | None:
    pos = state.get("position")
    if what == "theta":
        th = state.get("theta")
        return float(th) if th is not None else None
    if not pos:
        return None
    return float(pos[2]) if what == "z" else (float(pos[0]), float(pos[1]))


def _moved(a: float | tuple[float, float], b: float | tuple[float, float]) -> float:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return math.hypot(b[0] - a[0], b[1] - a[1])
    assert isinstance(a, float) and isinstance(b, float)
    return abs(b - a)


@dataclass
class ScriptRunner:
    """Plays a scenario's steps against state messages; pure (time comes in).

    A step's wait counts only states that carry its effect: the reply names its request id
    (``request_id``) and the state the newest one applied (``applied``); a state from
    before the reply cannot end the wait. A step of a verb in :data:`MOVES` that moved
    nothing fails the run.
    """

    scenario: Scenario
    records: list[StepRecord] = field(default_factory=list)
    index: int = 0
    _waiting_reply: bool = False
    _reply_at: float | None = None
    _need: int = 0
    _from: float | tuple[float, float] | None = None
    _moved: float = 0.0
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

    def _fail(self, why: str) -> None:
        self.failed = f"step {self.index} ({self.scenario.steps[self.index - 1].verb}): {why}"
        self.records[-1].error = self.failed

    def _track(self, step: Step, state: dict[str, Any]) -> None:
        """Follow how far the step's effect has moved the vehicle."""
        move = MOVES.get(step.verb)
        if move is None or step.expect != "ok":
            return
        here = _where(state, move[0])
        if here is None:
            return
        if self._from is None:
            self._from = here
        else:
            self._moved = max(self._moved, _moved(self._from, here))

    def poll(self, t: float, state: dict[str, Any] | None) -> Step | None:
        """The step to send now, if any; call :meth:`on_reply` with its reply."""
        if self.finished or self._waiting_reply:
            return None
        if self._reply_at is not None:
            step = self.scenario.steps[self.index - 1]
            fresh = state is not None and int(state.get("applied", self._need)) >= self._need
            if fresh and state is not None:
                self._track(step, state)
            if not (fresh and t - self._reply_at >= step.wait.seconds
                    and self._reached(step.wait, state)):
                if t - self._reply_at > step.wait.timeout:
                    want = ", ".join(f"{k}={v}" for k, v in (("mode", step.wait.mode),
                                                             ("substate", step.wait.substate))
                                     if v is not None)
                    have = (f"{state.get('mode')}/{state.get('substate')}" if state
                            else "no state")
                    self._fail(f"waited {step.wait.timeout:g} s for {want or 'time'}; have {have}")
                return None
            move = MOVES.get(step.verb)
            if move is not None and step.expect == "ok" and self._moved < move[1]:
                unit = "rad" if move[0] == "theta" else "m"
                self._fail(f"accepted, but the vehicle moved {self._moved:.3f} {unit} "
                           f"({move[0]}; at least {move[1]:g} {unit} expected)")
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
            self._fail(f"expected {step.expect}, got {msg}")
            return
        self._reply_at = t
        self._need = int(reply.get("request_id", 0))
        self._from, self._moved = None, 0.0

    @staticmethod
    def _reached(w: Wait, state: dict[str, Any] | None) -> bool:
        return True if w.mode is None and w.substate is None else (
            state is not None
            and (w.mode is None or state.get("mode") == w.mode)
            and (w.substate is None or state.get("substate") == w.substate))

    def summary(self) -> list[dict[str, Any]]:
        """The steps as JSON-able records."""
        return [r.__dict__.copy() for r in self.records]
