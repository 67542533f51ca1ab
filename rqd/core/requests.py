"""Validated user requests: one pydantic model per verb of the contract, and the reply shape.

The Zenoh API, ``rqd cmd`` and the fast simulation all turn a verb and its JSON payload into a
request object with :func:`parse_request`; anything malformed, mistyped, non-finite or out of
range raises :class:`RequestError` with a message that names the field. The core then decides
whether the request is allowed in the current mode. Units: metres, m/s, ENU world frame.

Verbs: ``arm``, ``disarm {force?}``, ``takeoff {altitude?}``, ``land``, ``goto {x, y, z?,
speed?}``, ``velocity {vx, vy, vz?}`` (a streamed flying setpoint; an extension of the contract:
a stream that stops trips the setpoint-stale failsafe), ``transition {to}``, ``roll {path}``,
``stop``, ``status``. PATH is :data:`rqd.controllers.paths.PathSpec`; any PATH may carry
``corridor: {start, end, width}``, a gap the rolling MPC keeps the vehicle inside.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from rqd.controllers.paths import CirclePath, LinePath, PathSpec, WaypointPath

__all__ = ["VERBS", "ArmRequest", "DisarmRequest", "ErrorCode", "GotoRequest", "LandRequest",
           "Path", "Reply", "Request", "RequestError", "RollRequest", "StatusRequest",
           "StopRequest", "TakeoffRequest", "TransitionRequest", "VelocityRequest",
           "parse_request"]

MAX_PAYLOAD_BYTES = 65536
"""A request payload larger than this is refused before parsing."""
COORD_MAX = 1.0e4
"""Sanity bound on a coordinate in a request [m]."""
ALTITUDE_MAX = 100.0
"""Sanity bound on a requested altitude [m] (the config schema's own take-off bound)."""
VELOCITY_MAX = 20.0
"""Sanity bound on a velocity component in a request [m/s]."""

Path = CirclePath | LinePath | WaypointPath
Coord = Annotated[float, Field(strict=True, ge=-COORD_MAX, le=COORD_MAX)]
Velocity = Annotated[float, Field(strict=True, ge=-VELOCITY_MAX, le=VELOCITY_MAX)]


class ErrorCode(StrEnum):
    """Machine-readable reason of a refusal (``error.code`` in a reply)."""

    MALFORMED = "malformed"
    """The payload is not a JSON object, or too large."""
    UNKNOWN_VERB = "unknown_verb"
    INVALID = "invalid"
    """A field is missing, mistyped, non-finite or out of range."""
    REFUSED = "refused"
    """Valid, but not allowed now (mode, requirement or failsafe); the message says why."""
    TIMEOUT = "timeout"
    """Accepted, but the vehicle did not confirm in time (arm, disarm)."""
    SUPERSEDED = "superseded"
    """Accepted, then overtaken by a later request or a failsafe before it completed."""


class _Request(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False,
                              populate_by_name=True)
    verb: ClassVar[str]


class ArmRequest(_Request):
    """Arm the flight controller (the vehicle must lie flat or stand upright)."""

    verb: ClassVar[str] = "arm"


class DisarmRequest(_Request):
    """Disarm. On the ground always; in the air only with ``force`` (an emergency stop)."""

    verb: ClassVar[str] = "disarm"
    force: bool = Field(False, strict=True, description="Disarm even in the air")


class TakeoffRequest(_Request):
    """Take off from lying flat to ``altitude`` (default: controllers.flight.takeoff_altitude)."""

    verb: ClassVar[str] = "takeoff"
    altitude: float | None = Field(None, strict=True, gt=0, le=ALTITUDE_MAX,
                                   description="Take-off altitude above the floor [m]")


class LandRequest(_Request):
    """Land where the vehicle is."""

    verb: ClassVar[str] = "land"


class GotoRequest(_Request):
    """Fly to (x, y, z) (z omitted: keep the altitude), or while rolling roll straight to (x, y)."""

    verb: ClassVar[str] = "goto"
    x: Coord = Field(..., description="East [m]")
    y: Coord = Field(..., description="North [m]")
    z: float | None = Field(None, strict=True, ge=0, le=ALTITUDE_MAX,
                            description="Altitude [m]; flying only")
    speed: float | None = Field(None, strict=True, gt=0, le=VELOCITY_MAX,
                                description="Speed [m/s]; rolling only (default: the MPC's limit)")


class VelocityRequest(_Request):
    """One sample of a streamed flying velocity setpoint (ENU); resend faster than
    failsafe.setpoint_timeout or the vehicle holds."""

    verb: ClassVar[str] = "velocity"
    vx: Velocity = Field(..., description="East [m/s]")
    vy: Velocity = Field(..., description="North [m/s]")
    vz: Velocity = Field(0.0, description="Up [m/s]")


class TransitionRequest(_Request):
    """Stand up to roll (``rolling``) or lie down flat, ready to take off (``flying``)."""

    verb: ClassVar[str] = "transition"
    to: Literal["rolling", "flying"]


class RollRequest(_Request):
    """Roll along a path (the vehicle must stand upright)."""

    verb: ClassVar[str] = "roll"
    path: PathSpec


class StopRequest(_Request):
    """Stop moving: rolling brakes to a halt, flying holds position, a transition aborts back."""

    verb: ClassVar[str] = "stop"


class StatusRequest(_Request):
    """The mode, substate, active failsafes and link health."""

    verb: ClassVar[str] = "status"


Request = (ArmRequest | DisarmRequest | TakeoffRequest | LandRequest | GotoRequest
           | VelocityRequest | TransitionRequest | RollRequest | StopRequest | StatusRequest)

VERBS: dict[str, type[_Request]] = {m.verb: m for m in (
    ArmRequest, DisarmRequest, TakeoffRequest, LandRequest, GotoRequest, VelocityRequest,
    TransitionRequest, RollRequest, StopRequest, StatusRequest)}
"""Every verb and its model."""


class ErrorInfo(BaseModel):
    """``error`` of a refused reply."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    code: str
    message: str


class Reply(BaseModel):
    """A reply: ``{ok: true, ...data}`` or ``{ok: false, error: {code, message}}``."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    ok: bool
    error: ErrorInfo | None = None
    data: dict[str, Any] = Field(default_factory=dict)

    @classmethod
    def success(cls, **data: Any) -> Reply:
        """An accepted request, with optional fields for the caller."""
        return cls(ok=True, data=data)

    @classmethod
    def failure(cls, code: ErrorCode | str, message: str) -> Reply:
        """A refused request."""
        return cls(ok=False, error=ErrorInfo(code=str(code), message=message))

    def to_json(self) -> dict[str, Any]:
        """The wire form of the contract."""
        if self.ok:
            return {"ok": True, **self.data}
        assert self.error is not None
        return {"ok": False, "error": {"code": self.error.code, "message": self.error.message},
                **self.data}


class RequestError(ValueError):
    """A request that cannot be parsed; ``code`` and ``message`` go into the reply."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message

    def reply(self) -> Reply:
        """The refusal to send back."""
        return Reply.failure(self.code, self.message)


def _describe(verb: str, err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"] if not (isinstance(x, str) and x in (
            "circle", "line", "waypoints")))
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field"
        elif e["type"] == "missing":
            msg = "required field is missing"
        elif e["type"] == "union_tag_invalid":
            msg = "kind must be one of 'circle', 'line', 'waypoints'"
        elif e["type"] == "union_tag_not_found":
            msg = "a path needs 'kind': 'circle', 'line' or 'waypoints'"
        elif "input" in e and not isinstance(e["input"], dict | list):
            shown = repr(e["input"])
            msg = f"{msg} (got {shown[:40]}{'...' if len(shown) > 40 else ''})"
        parts.append(f"{verb}.{loc}: {msg}" if loc else f"{verb}: {msg}")
    return "; ".join(parts)


def parse_request(verb: str, payload: Any = None, *, speed_max: float | None = None) -> Request:
    """Validate ``payload`` (a decoded JSON value, JSON bytes/str, or None for ``{}``) for
    ``verb``. ``speed_max`` bounds a roll path's speed [m/s]. Raises :class:`RequestError`."""
    model = VERBS.get(verb) if isinstance(verb, str) else None
    if model is None:
        shown = repr(verb)[:40]
        raise RequestError(ErrorCode.UNKNOWN_VERB,
                           f"unknown command {shown}; known: {', '.join(sorted(VERBS))}")
    if isinstance(payload, bytes | bytearray | str):
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise RequestError(ErrorCode.MALFORMED,
                               f"{verb}: payload of {len(payload)} bytes is larger than "
                               f"{MAX_PAYLOAD_BYTES}")
        text = payload.decode("utf-8", "replace") if isinstance(payload, bytes | bytearray) \
            else payload
        if not text.strip():
            payload = {}
        else:
            try:
                payload = json.loads(text)
            except (ValueError, RecursionError) as e:
                raise RequestError(ErrorCode.MALFORMED,
                                   f"{verb}: payload is not JSON: {e}") from None
    if payload is None:
        payload = {}
    if not isinstance(payload, Mapping):
        raise RequestError(ErrorCode.MALFORMED,
                           f"{verb}: payload must be a JSON object, got {type(payload).__name__}")
    ctx = {"speed_max": speed_max} if speed_max is not None else None
    try:
        out = model.model_validate(dict(payload), context=ctx)
    except ValidationError as e:
        raise RequestError(ErrorCode.INVALID, _describe(verb, e)) from None
    except (RecursionError, OverflowError, TypeError, ValueError) as e:
        raise RequestError(ErrorCode.INVALID, f"{verb}: {e}") from None
    return out  # type: ignore[return-value]
