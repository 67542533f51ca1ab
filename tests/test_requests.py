"""Request validation: every verb, every kind of bad input, the reply shape, and fuzzing."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.core.requests import (
    MAX_PAYLOAD_BYTES,
    VERBS,
    ErrorCode,
    GotoRequest,
    Reply,
    RequestError,
    RollRequest,
    TakeoffRequest,
    TransitionRequest,
    parse_request,
)


@pytest.mark.parametrize(("verb", "payload"), [
    ("arm", None), ("arm", {}), ("disarm", {"force": True}), ("takeoff", {"altitude": 1.5}),
    ("takeoff", b""), ("land", "{}"), ("goto", {"x": 1, "y": -2.5}),
    ("goto", {"x": 1.0, "y": 2.0, "z": 1.0}), ("velocity", {"vx": 0.5, "vy": 0}),
    ("transition", {"to": "rolling"}), ("transition", b'{"to": "flying"}'),
    ("roll", {"path": {"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18}}),
    ("roll", {"path": {"kind": "circle", "radius": 0.5, "speed": 0.2, "center": [1, 2]}}),
    ("roll", {"path": {"kind": "line", "from": [0, 0], "to": [1, 0], "speed": 0.2}}),
    ("roll", {"path": {"kind": "waypoints", "points": [[0, 0], [1, 0], [1, 1]],
                       "speed": 0.2}}),
    ("stop", None), ("status", None),
])
def test_valid_requests_parse(verb: str, payload: Any) -> None:
    req = parse_request(verb, payload)
    assert req.verb == verb and type(req) is VERBS[verb]


def test_values_come_through() -> None:
    g = parse_request("goto", {"x": 1, "y": 2})
    assert isinstance(g, GotoRequest) and (g.x, g.y, g.z) == (1.0, 2.0, None)
    t = parse_request("takeoff", b'{"altitude": 2}')
    assert isinstance(t, TakeoffRequest) and t.altitude == 2.0
    tr = parse_request("transition", {"to": "rolling"})
    assert isinstance(tr, TransitionRequest) and tr.to == "rolling"
    r = parse_request("roll", {"path": {"kind": "line", "from": [0, 0], "to": [1, 0],
                                        "speed": 0.2}})
    assert isinstance(r, RollRequest) and r.path.kind == "line"


@pytest.mark.parametrize(("verb", "payload", "code", "message"), [
    ("fly", {}, ErrorCode.UNKNOWN_VERB, "unknown command 'fly'; known: arm, disarm,"),
    ("goto", b"{x: 1}", ErrorCode.MALFORMED, "goto: payload is not JSON"),
    ("goto", [1, 2], ErrorCode.MALFORMED, "goto: payload must be a JSON object, got list"),
    ("goto", {"x": 1}, ErrorCode.INVALID, "goto.y: required field is missing"),
    ("goto", {"x": "1", "y": 0}, ErrorCode.INVALID, "goto.x: Input should be a valid number "
                                                     "(got '1')"),
    ("goto", {"x": True, "y": 0}, ErrorCode.INVALID, "goto.x: Input should be a valid number"),
    ("goto", b'{"x": NaN, "y": 0}', ErrorCode.INVALID, "goto.x: Input should be a finite number"),
    ("goto", {"x": 1e300, "y": 0}, ErrorCode.INVALID, "goto.x: Input should be less than or "
                                                       "equal to 10000"),
    ("goto", {"x": 1, "y": 0, "w": 3}, ErrorCode.INVALID, "goto.w: unknown field"),
    ("takeoff", {"altitude": -1}, ErrorCode.INVALID, "takeoff.altitude: Input should be "
                                                      "greater than 0 (got -1)"),
    ("transition", {"to": "swimming"}, ErrorCode.INVALID, "transition.to: Input should be "
                                                          "'rolling' or 'flying'"),
    ("disarm", {"force": "yes"}, ErrorCode.INVALID, "disarm.force: Input should be a valid "
                                                    "boolean"),
    ("roll", {"path": {"kind": "square"}}, ErrorCode.INVALID, "roll.path: kind must be one of"),
    ("roll", {"path": {"radius": 1}}, ErrorCode.INVALID, "roll.path: a path needs 'kind'"),
    ("roll", {"path": {"kind": "line", "from": [0, 0], "to": [0, 0], "speed": 0.1}},
     ErrorCode.INVALID, "'from' and 'to' must be at least 1 mm apart"),
    ("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.1, "extra": 1}},
     ErrorCode.INVALID, "roll.path.extra: unknown field"),
])
def test_bad_requests_say_what_is_wrong(verb: str, payload: Any, code: ErrorCode,
                                        message: str) -> None:
    with pytest.raises(RequestError) as ei:
        parse_request(verb, payload)
    assert ei.value.code is code
    assert message in ei.value.message
    body = ei.value.reply().to_json()
    assert body == {"ok": False, "error": {"code": code.value, "message": ei.value.message}}


def test_speed_limit_from_context() -> None:
    p = {"path": {"kind": "circle", "radius": 0.25, "speed": 1.0}}
    assert parse_request("roll", p)
    with pytest.raises(RequestError, match=r"above the rolling limit 0\.6 m/s"):
        parse_request("roll", p, speed_max=0.6)


def test_huge_and_deep_payloads_are_refused() -> None:
    with pytest.raises(RequestError, match=f"larger than {MAX_PAYLOAD_BYTES}"):
        parse_request("goto", b" " * (MAX_PAYLOAD_BYTES + 1))
    with pytest.raises(RequestError) as ei:
        parse_request("goto", "[" * 5000 + "]" * 5000)
    assert ei.value.code is ErrorCode.MALFORMED


def test_reply_shapes() -> None:
    assert Reply.success(mode="landed").to_json() == {"ok": True, "mode": "landed"}
    assert Reply.failure(ErrorCode.REFUSED, "no").to_json() == {
        "ok": False, "error": {"code": "refused", "message": "no"}}


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=12)
_KEYS = st.sampled_from(["x", "y", "z", "speed", "altitude", "to", "force", "vx", "vy", "vz",
                         "path", "kind", "radius", "clockwise", "center", "from", "points"])
_PAYLOAD = st.dictionaries(_KEYS, _JSON | st.fixed_dictionaries(
    {"kind": st.sampled_from(["circle", "line", "waypoints", "x"])},
    optional={"radius": _JSON, "speed": _JSON, "from": _JSON, "to": _JSON, "points": _JSON,
              "center": _JSON}), max_size=5)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([*VERBS, "bogus", ""]), st.one_of(_PAYLOAD, _JSON, st.binary(
    max_size=64)))
def test_fuzz_never_raises_anything_else(verb: str, payload: Any) -> None:
    try:
        req = parse_request(verb, payload)
    except RequestError as e:
        assert e.message and e.code in ErrorCode
        json.dumps(e.reply().to_json())
    else:
        assert req.verb == verb
