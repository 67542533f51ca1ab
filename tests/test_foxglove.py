"""The live Foxglove view and the flight log's typed channels: a real client speaking the
Foxglove WebSocket protocol (``foxglove.websocket.v1``, which the SDK calls
``foxglove.sdk.v1``) subscribes to a fast simulation's
server and decodes every channel by the schema the server advertised; the log of the same run
is read back with the mcap library and carries the same channels and schemas; a client that
never reads holds nothing back; old logs still read; the shipped layout names real topics."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap.writer import Writer

from rqd.config import Config
from rqd.config.runtime import Foxglove
from rqd.net.foxglove import JSON_CHANNELS, FoxgloveError, layout, studio_layout
from rqd.runtime.channels import (
    PLOTS,
    TOPICS,
    Extras,
    Other,
    frame_transforms,
    plot_schema,
    plots,
    scene_for,
    scene_update,
    wheel_angle,
)
from rqd.runtime.recorder import CHANNELS, Recorder, read_log
from rqd.sim.fast import FastVehicle
from rqd.sim.scenario import load_scenario

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
"""The client offers the published protocol and the SDK's own name for it: foxglove-sdk
0.30 accepts only ``foxglove.sdk.v1`` and speaks the same messages on it (serverInfo,
advertise, subscribe, binary message data)."""
MESSAGE_DATA = 0x01  # the protocol's binary opcode for a message to a subscription
LAYOUT = Path(__file__).resolve().parents[1] / "configs" / "foxglove" / "rqd.json"
STUDIO_LAYOUT = LAYOUT.with_name("rqd-studio.json")


def live_config(cfg: Config) -> Config:
    """The sim config with the live view on a free port (0: the server picks one)."""
    return cfg.model_copy(update={"foxglove": Foxglove(enabled=True, listen="127.0.0.1:0")})


class Decoder:
    """Decodes a channel's messages by its advertised encoding and schema."""

    def __init__(self, ch: dict[str, Any]) -> None:
        self.topic, self.encoding = ch["topic"], ch["encoding"]
        self.schema_name, self.schema_encoding = ch["schemaName"], ch.get("schemaEncoding", "")
        if self.encoding == "protobuf":
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            self.cls = message_factory.GetMessageClass(
                pool.FindMessageTypeByName(self.schema_name))
        else:
            assert self.encoding == "json", ch
            self.props = {k: v["type"] for k, v in
                          json.loads(ch["schema"]).get("properties", {}).items()}

    def __call__(self, data: bytes) -> dict[str, Any]:
        if self.encoding == "protobuf":
            return MessageToDict(self.cls.FromString(data))
        msg = json.loads(data)
        assert isinstance(msg, dict)
        if self.props:  # the plots' schemas list their fields: a message has some of those,
            # each of its declared plain type (a value not known is absent, never null)
            assert set(msg) <= set(self.props), (self.topic, set(msg), self.props)
            kinds = {"number": (int, float), "string": str, "boolean": bool}
            for k, v in msg.items():
                assert isinstance(v, kinds[self.props[k]]), (self.topic, k, v)
        return msg


async def _client(port: int, ready: threading.Event, stop: threading.Event,
                  got: dict[str, list[dict[str, Any]]], adv: dict[str, dict[str, Any]]) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                  open_timeout=10, max_size=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo"
        channels: dict[int, dict[str, Any]] = {}
        t_end = time.monotonic() + 10
        while len(channels) < len(CHANNELS) and time.monotonic() < t_end:
            m = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if m["op"] == "advertise":
                channels.update({c["id"]: c for c in m["channels"]})
        adv.update({c["topic"]: c for c in channels.values()})
        decoders = {sid: Decoder(c) for sid, c in enumerate(channels.values(), start=1)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": c["id"]} for sid, c in enumerate(channels.values(),
                                                                       start=1)]}))
        await asyncio.sleep(0.3)  # the server has taken the subscriptions
        ready.set()
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(raw, bytes) and raw[0] == MESSAGE_DATA:
                sid, _t_ns = struct.unpack_from("<IQ", raw, 1)
                dec = decoders[sid]
                got.setdefault(dec.topic, []).append(dec(raw[13:]))


@pytest.fixture(scope="module")
def live_run(sim_config: Config, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The smoke scenario in virtual time with a client attached to its live view."""
    out = tmp_path_factory.mktemp("live")
    v = FastVehicle(live_config(sim_config), load_scenario("smoke"), out, live=True)
    assert v.live_port, v.live_error
    got: dict[str, list[dict[str, Any]]] = {}
    adv: dict[str, dict[str, Any]] = {}
    ready, stop = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def client() -> None:
        try:
            asyncio.run(_client(v.live_port or 0, ready, stop, got, adv))
        except BaseException as e:
            errors.append(e)
            ready.set()

    th = threading.Thread(target=client, daemon=True)
    th.start()
    try:
        assert ready.wait(20) and not errors, errors
        while v.advance():
            pass
        time.sleep(0.5)  # the last messages reach the client
    finally:
        stop.set()
        th.join(10)
        v.close()
    assert not errors, errors
    return {"got": got, "adv": adv, "log": out / "log.mcap", "result": v.result()}


@pytest.mark.slow
def test_a_live_client_decodes_every_channel_by_its_advertised_schema(
        live_run: dict[str, Any]) -> None:
    got, adv = live_run["got"], live_run["adv"]
    assert live_run["result"].passed
    assert set(adv) == set(CHANNELS)
    for topic, name in TOPICS.items():
        assert adv[topic]["schemaName"] == name
    assert {t: adv[t]["encoding"] for t in ("/tf", "/pose", "/scene", "/event")} == dict.fromkeys(
        ("/tf", "/pose", "/scene", "/event"), "protobuf")
    # every channel the state feeds arrived and decoded (/command, /reference and /request
    # are the daemon's, not the fast sim's)
    for topic in set(CHANNELS) - {"/command", "/reference", "/request"}:
        assert got.get(topic), f"nothing decoded on {topic}"
    tf = got["/tf"][-1]["transforms"]
    assert [(x["parentFrameId"], x["childFrameId"]) for x in tf] == [("world", "body"),
                                                                    ("body", "wheel")]
    # the wheel turned while rolling: the body -> wheel rotation changed
    wheel_q = {round(m["transforms"][1]["rotation"].get("z", 0.0), 3) for m in got["/tf"]}
    assert len(wheel_q) > 10
    ids = {e["id"] for m in got["/scene"] for e in m.get("entities", [])}
    assert {"wheel", "rotors", "path", "horizon/reference", "horizon/predicted"} <= ids
    ring = next(e for m in got["/scene"] for e in m.get("entities", []) if e["id"] == "wheel")
    r = max(math.hypot(p.get("x", 0.0), p.get("y", 0.0)) for p in ring["triangles"][0]["points"])
    assert r == pytest.approx(0.18)  # the vehicle config's wheel radius
    arrows = [a for m in got["/scene"] for e in m.get("entities", []) if e["id"] == "rotors"
              for a in e.get("arrows", [])]
    assert arrows, "no thrust arrow ever drawn"
    logs = [m["message"] for m in got["/event"]]
    assert any(s.startswith("mode:") for s in logs), logs
    modes = {m["mode"] for m in got["/plot/status"]}
    assert {"rolling", "transitioning", "flying"} <= modes
    assert any("distance_cm" in m for m in got["/plot/tracking"])
    assert any("reference_deg" in m for m in got["/plot/theta"])


@pytest.mark.slow
def test_the_log_of_the_same_run_has_the_same_channels_and_schemas(
        live_run: dict[str, Any]) -> None:
    adv = live_run["adv"]
    with open(live_run["log"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        chans = {c.topic: c for c in summary.channels.values()}
        # the SDK's writer records a channel with its first message: the fast sim has no
        # daemon /command or /reference
        assert set(chans) <= set(adv) and set(adv) - set(chans) <= {"/command", "/reference"}
        for topic, c in chans.items():
            s = summary.schemas[c.schema_id]
            assert (s.name, c.message_encoding) == (adv[topic]["schemaName"],
                                                    adv[topic]["encoding"]), topic
            dec = Decoder({"topic": topic, "encoding": c.message_encoding, "schemaName": s.name,
                           "schema": (base64.b64encode(s.data).decode()
                                      if c.message_encoding == "protobuf" else s.data.decode())})
            n = 0
            for _, _, m in reader.iter_messages(topics=[topic]):
                dec(m.data)
                n += 1
            assert n or topic in ("/command", "/reference"), topic
    states = [m for m in read_log(live_run["log"]) if m.topic == "/state"]
    assert states and {"rolling", "flying"} <= {m.data["mode"] for m in states}


@pytest.mark.slow
def test_the_state_rate_per_mode_is_what_the_readme_says(live_run: dict[str, Any]) -> None:
    """State (and the live channels with it) at 50 Hz rolling and in transitions, 20 Hz on
    the ground and flying: once a tick, at most zenoh.state_rate."""
    gaps: dict[str, list[float]] = {}
    prev: tuple[float, str] | None = None
    for m in read_log(live_run["log"]):
        if m.topic == "/state":
            if prev is not None and m.data["mode"] == prev[1]:
                gaps.setdefault(prev[1], []).append(m.t - prev[0])
            prev = (m.t, m.data["mode"])
    rate = {k: 1.0 / float(np.median(v)) for k, v in gaps.items() if len(v) >= 5}
    for mode, hz in (("rolling", 50), ("transitioning", 50), ("taking_off", 20),
                     ("landing", 20), ("disarmed", 20)):
        assert rate.get(mode) == pytest.approx(hz, rel=0.02), (mode, rate)


def test_a_client_that_never_reads_holds_nothing_back(tmp_path: Path,
                                                      sim_config: Config) -> None:
    """A subscribed client that stops reading: the log's thread goes on at full speed (the
    SDK drops that client's oldest messages), nothing is dropped from the log."""
    rec = Recorder(tmp_path / "log.mcap", chunk_seconds=0.1,
                   scene=scene_for(sim_config.vehicle))
    rec.start()
    port = rec.serve(Foxglove(enabled=True, listen="127.0.0.1:0", backlog=16))
    state = {"t": 0.0, "mode": "rolling", "position": [0.0, 0.0, 0.18],
             "attitude": [0.0, math.pi / 2, 0.0], "wheel": {"omega": 2.0},
             "rotors": [{"thrust": 1.0}] * 4, "theta": 1.5}

    async def stalled() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                      max_size=None, max_queue=1) as ws:
            await ws.recv()
            channels: list[dict[str, Any]] = []
            while len(channels) < len(CHANNELS):
                m = json.loads(await ws.recv())
                channels += m.get("channels", [])
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": c["id"]} for i, c in enumerate(channels, start=1)]}))
            await asyncio.sleep(0.3)
            t0 = time.perf_counter()
            n = 3000
            for i in range(n):  # 60 s of state at 50 Hz, never read by the client
                rec.publish(i * 0.02, dict(state, t=i * 0.02))
            while rec.stats.written < n and time.perf_counter() - t0 < 30:
                await asyncio.sleep(0.01)
            spent = time.perf_counter() - t0
            assert rec.stats.written == n and rec.stats.dropped == 0, rec.stats
            assert spent < 20, spent

    try:
        asyncio.run(stalled())
    finally:
        rec.close()
    assert sum(1 for m in read_log(tmp_path / "log.mcap") if m.topic == "/state") == 3000


def test_a_port_in_use_is_a_clear_error(tmp_path: Path) -> None:
    a = Recorder(None)
    b = Recorder(None)
    a.start()
    b.start()
    try:
        port = a.serve(Foxglove(enabled=True, listen="127.0.0.1:0"))
        with pytest.raises(RuntimeError, match=f"cannot listen on 127.0.0.1:{port}"):
            b.serve(Foxglove(enabled=True, listen=f"127.0.0.1:{port}"))
    finally:
        a.close()
        b.close()


def test_listen_must_be_host_and_port() -> None:
    with pytest.raises(ValueError, match="HOST:PORT"):
        Foxglove(listen="8765")
    with pytest.raises(ValueError, match="HOST:PORT"):
        Foxglove(listen="127.0.0.1:70000")
    assert Foxglove(listen="127.0.0.1:0").port == 0


def test_an_old_all_json_log_still_reads(tmp_path: Path) -> None:
    """Logs written before the typed channels (every channel JSON, the pose as a JSON-schema
    foxglove.PoseInFrame) read as they did."""
    p = tmp_path / "old.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="rqd")
        ids = {}
        for topic, name in (("/state", "rqd.State"), ("/pose", "foxglove.PoseInFrame"),
                            ("/event", "rqd.Event")):
            sid = w.register_schema(name=name, encoding="jsonschema",
                                    data=json.dumps({"title": name}).encode())
            ids[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        w.add_message(channel_id=ids["/state"], log_time=10**9, publish_time=10**9,
                      data=json.dumps({"t": 1.0, "mode": "rolling"}).encode())
        w.add_message(channel_id=ids["/pose"], log_time=10**9, publish_time=10**9,
                      data=json.dumps({"pose": {"position": {"x": 1.0}}}).encode())
        w.add_message(channel_id=ids["/event"], log_time=2 * 10**9, publish_time=2 * 10**9,
                      data=json.dumps({"kind": "mode", "message": "x"}).encode())
        w.finish()
    msgs = list(read_log(p))
    assert [(m.topic, m.t) for m in msgs] == [("/state", 1.0), ("/pose", 1.0), ("/event", 2.0)]
    assert msgs[0].data["mode"] == "rolling" and msgs[1].data["pose"]["position"]["x"] == 1.0
    assert msgs[1].schema == "foxglove.PoseInFrame"


def test_the_shipped_layout_is_the_generated_one_and_names_real_topics() -> None:
    text = LAYOUT.read_text()
    assert json.loads(text) == json.loads(layout()), "regenerate: python -m rqd.net.foxglove"
    topics = set(CHANNELS)
    named = set(re.findall(r'"(/[a-z_/]+)(?:\.|")', text))
    assert named and named <= topics | {"/"}, named - topics
    assert {"/scene", "/plot/tracking", "/plot/theta", "/plot/status", "/event"} <= named


def _leaves(node: Any) -> list[str]:
    return [node] if isinstance(node, str) else [*_leaves(node["first"]), *_leaves(node["second"])]


def test_the_studio_layout_is_the_same_layout_in_studio_1x_format() -> None:
    """rqd-studio.json (Foxglove Studio 1.x, Lichtblick) is generated from rqd.json: the
    same panels, titles, topics and proportions as a binary split tree."""
    text = STUDIO_LAYOUT.read_text()
    assert json.loads(text) == json.loads(studio_layout(layout())), \
        "regenerate: python -m rqd.net.foxglove"
    data = json.loads(text)
    by_id, tree = data["configById"], data["layout"]
    assert sorted(_leaves(tree)) == sorted(by_id)  # every panel placed once, none dangling
    assert [pid.split("!")[0] for pid in _leaves(tree)] == \
        ["3D", "Plot", "Plot", "Plot", "StateTransitions", "RosOut"]
    sdk = json.loads(layout())
    assert tree["direction"] == sdk["content"]["direction"] == "row"
    assert tree["splitPercentage"] == pytest.approx(60.0)  # proportions 3 : 2
    assert tree["second"]["first"]["splitPercentage"] == pytest.approx(100 / 3)  # 1 : 1 : 1
    titles = [c["foxglovePanelTitle"] for c in by_id.values()]
    assert titles[0] == "vehicle" and "events" in titles
    plot = by_id["Plot!rqd1"]
    assert plot["paths"][0] == {"enabled": True, "timestampMethod": "receiveTime",
                                "label": "cross-track", "value": "/plot/tracking.cross_cm"}
    assert plot["xAxisVal"] == "timestamp"
    assert by_id["RosOut!rqd5"]["topicToRender"] == "/event"
    assert by_id["3D!rqd0"]["cameraState"]["distance"] == pytest.approx(1.6)
    bad = json.dumps({"version": 1, "content": {"type": "panel", "panelType": "Map"}})
    with pytest.raises(FoxgloveError, match="'Map'"):
        studio_layout(bad)
    with pytest.raises(FoxgloveError, match="tabs"):
        studio_layout(json.dumps({"version": 1, "content": {"type": "tabs", "items": []}}))


def test_plot_fields_not_known_are_left_out_and_schemas_are_plain_types() -> None:
    """Foxglove Studio 1.x rejects a ``["number", "null"]`` field (seen: 'Unsupported type'
    on every /plot channel) and a JSON schema without properties."""
    p = plots({"mode": "flying", "failsafes": [], "reference": {"kind": "setpoint"}})
    assert p["/plot/tracking"] == {} and p["/plot/theta"] == {}
    for topic in PLOTS:
        props = plot_schema(topic)["properties"]
        assert all(isinstance(v["type"], str) for v in props.values()), topic
        assert set(p[topic]) <= set(props)


def test_frames_and_plots_are_pure_functions_of_the_state(sim_config: Config) -> None:
    st = {"position": [1.0, 2.0, 0.18], "attitude": [0.0, 0.0, math.pi / 2],
          "reference": {"kind": "path", "error": [0.01, -0.02, 0.0, 0.1]},
          "rotors": [{"thrust": 2.0}, {"thrust": -1.0}, {"thrust": None, "rpm": 6000.0},
                     {"thrust": 0.0}], "mode": "rolling", "failsafes": []}
    tf = frame_transforms(1.5, st, 0.3)
    assert tf is not None
    assert frame_transforms(1.5, {"position": None, "attitude": None}, 0.0) is None
    p = plots(st)
    assert p["/plot/tracking"]["distance_cm"] == pytest.approx(math.hypot(1, 2))
    assert p["/plot/status"] == {"mode": "rolling", "substate": "", "failsafe": "none",
                                 "armed": False}
    # rolling forward turns the rim's front down: a negative turn about body z
    assert wheel_angle(0.0, 2.0, 0.1) == pytest.approx(-0.2)
    assert wheel_angle(0.5, None, 0.1) == 0.5
    sc = scene_for(sim_config.vehicle)
    upd = scene_update(1.5, st, sc, Extras())
    assert upd.encode()  # a complete, encodable SceneUpdate
    other = Other("rq2", (1.0, 0.0, 0.18), (1.0, 0.0, 0.0, 0.0))
    with_other = scene_update(1.5, st, sc, Extras(others=(other,)))
    assert b"vehicle/rq2" in with_other.encode() and b"vehicle/rq2" not in upd.encode()
    assert set(JSON_CHANNELS) | set(TOPICS) == set(CHANNELS)


def test_the_path_polyline_and_the_predicted_horizon() -> None:
    from rqd.config import load_config
    from rqd.controllers.mpc import rollout
    from rqd.controllers.paths import build_path, parse_path, polyline

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "sim.toml")
    circle = build_path(parse_path({"kind": "circle", "radius": 0.25, "clockwise": False,
                                    "speed": 0.18}), cfg.controllers, (0.0, 0.0, 0.0), 0.0, 0.0)
    pts = polyline(circle)
    centre = pts.mean(axis=0)
    r = np.hypot(*(pts - centre).T)
    assert np.allclose(r, 0.25, atol=2e-3) and len(pts) > 100  # once round, 1 cm apart
    # straight ahead at 0.2 m/s for 10 steps of 0.1 s, no input: 0.2 m along x
    out = rollout([0.0, 0.0, 0.2, 0.0], np.zeros((10, 2)), 0.1)
    assert out.shape == (11, 2) and out[-1] == pytest.approx([0.2, 0.0])
