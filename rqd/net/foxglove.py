"""The live Foxglove view: a Foxglove WebSocket server (``foxglove.websocket.v1``, the
Foxglove SDK) and the channels rqd logs, bound to one SDK context that the flight log's MCAP
writer shares, so the live view and the log carry the same channels.

Everything here runs on the flight log's thread (:class:`rqd.runtime.recorder.Recorder`): the control
loop only queues the state; the SDK hands each client its messages from its own threads with
a bounded backlog per client (the oldest dropped), so a slow or vanished client never delays
a tick. The protocol has no authentication: keep ``foxglove.listen`` on loopback on the
vehicle and reach it through an SSH tunnel.
"""

from __future__ import annotations

import json
import math
from typing import Any

import foxglove
from foxglove import Context, Schema
from foxglove.channels import (
    FrameTransformsChannel,
    LogChannel,
    PoseInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.websocket import WebSocketServer

from rqd.config.runtime import Foxglove
from rqd.runtime.channels import (
    PLOTS,
    Extras,
    Scene,
    event_log,
    frame_transforms,
    plot_schema,
    plots,
    pose_in_frame,
    scene_update,
    wheel_angle,
)

JSON_CHANNELS: dict[str, tuple[str, str]] = {
    "/state": ("rqd.State", "the Zenoh state message"),
    "/command": ("rqd.Command", "commands to drivers"),
    "/reference": ("rqd.Reference", "controller references"),
    "/controller": ("rqd.ControllerStatus", "solve time, iterations, status"),
    "/health": ("rqd.Health", "link states and ages"),
    "/request": ("rqd.Request", "remote commands and replies"),
}
"""rqd's own JSON channels: topic -> (schema name, description)."""


class FoxgloveError(RuntimeError):
    """The live view could not start (its cause named)."""


def start_server(ctx: Context, cfg: Foxglove, name: str) -> WebSocketServer:
    """Serve ``ctx``'s channels on ``cfg.listen``; FoxgloveError if it cannot bind."""
    try:
        return foxglove.start_server(name=name, host=cfg.host, port=cfg.port, context=ctx,
                                     message_backlog_size=cfg.backlog)
    except Exception as e:  # the SDK raises its own error types for bind failures
        raise FoxgloveError(f"foxglove: cannot listen on {cfg.listen}: {e}") from e


def _default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    if hasattr(o, "__dataclass_fields__"):
        return {k: getattr(o, k) for k in o.__dataclass_fields__}
    return str(o)


def encode_json(msg: Any) -> bytes:
    """A JSON message as the channels carry it (NaN and infinity as null: Foxglove reads
    strict JSON). The state rarely holds one, so the walk that replaces them runs only then."""
    try:
        return json.dumps(msg, default=_default, allow_nan=False).encode()
    except ValueError:
        return json.dumps(_clean(msg), default=_default, allow_nan=False).encode()


def _clean(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    return o


class LiveChannels:
    """rqd's channels on one SDK context: the JSON topics, the typed Foxglove ones and the
    numeric plots; :meth:`publish` turns one state message into all of its channels."""

    def __init__(self, ctx: Context, scene: Scene | None, scene_rate: float = 10.0) -> None:
        """``scene`` None: no ``/scene`` (nothing to draw the vehicle with)."""
        self.ctx = ctx
        self.scene = scene
        self.scene_period = 1.0 / scene_rate
        self.json: dict[str, foxglove.Channel] = {}
        for topic, (name, desc) in JSON_CHANNELS.items():
            schema = {"title": name, "description": desc, "type": "object", "properties": {},
                      "additionalProperties": True}  # Studio 1.x wants properties
            self.json[topic] = self._json_channel(topic, name, schema)
        for topic, (name, _) in PLOTS.items():
            self.json[topic] = self._json_channel(topic, name, plot_schema(topic))
        self.tf = FrameTransformsChannel("/tf", context=ctx)
        self.pose = PoseInFrameChannel("/pose", context=ctx)
        self.scene_ch = SceneUpdateChannel("/scene", context=ctx)
        self.event = LogChannel("/event", context=ctx)
        self.angle = 0.0
        self._t_prev: float | None = None
        self._next_scene = -math.inf

    def _json_channel(self, topic: str, name: str, schema: dict[str, Any]) -> foxglove.Channel:
        return foxglove.Channel(topic, schema=Schema(name=name, encoding="jsonschema",
                                                     data=json.dumps(schema).encode()),
                                message_encoding="json", context=self.ctx)

    @property
    def topics(self) -> set[str]:
        """Every topic."""
        return {*self.json, "/tf", "/pose", "/scene", "/event"}

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """One message of a JSON topic, or an event dict on ``/event``."""
        if topic == "/event":
            self.event.log(event_log(msg), log_time=t_ns)
        else:
            self.json[topic].log(encode_json(msg), log_time=t_ns)

    def publish(self, t: float, state: dict[str, Any], extras: Extras) -> None:
        """The state message at t [s] on ``/state``, ``/health``, ``/tf``, ``/pose``, the
        plots and, at most every ``scene_period``, ``/scene``."""
        t_ns = round(t * 1e9)
        self.json["/state"].log(encode_json(state), log_time=t_ns)
        if "health" in state:
            self.json["/health"].log(encode_json(state["health"]), log_time=t_ns)
        omega = (state.get("wheel") or {}).get("omega")
        if self._t_prev is not None:
            self.angle = wheel_angle(self.angle, omega, t - self._t_prev)
        self._t_prev = t
        tf = frame_transforms(t, state, self.angle)
        if tf is not None:
            self.tf.log(tf, log_time=t_ns)
        pose = pose_in_frame(t, state)
        if pose is not None:
            self.pose.log(pose, log_time=t_ns)
        for topic, msg in plots(state).items():
            self.json[topic].log(encode_json(msg), log_time=t_ns)
        if self.scene is not None and t + 1e-9 >= self._next_scene:
            self._next_scene = max(self._next_scene + self.scene_period, t)
            self.scene_ch.log(scene_update(t, state, self.scene, extras), log_time=t_ns)


def layout() -> str:
    """The Foxglove layout that ships as ``configs/foxglove/rqd.json`` (JSON): the 3D panel on
    the scene following the body, plots of the tracking error and of theta with its
    reference, the mode and failsafe timeline, the battery and the loop's lateness, and the
    event log. Regenerate the file (and ``rqd-studio.json``, :func:`studio_layout`) with
    ``python -m rqd.net.foxglove``."""
    import foxglove.layouts as fl

    def plot(title: str, *series: tuple[str, str]) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=lab) for v, lab in series],
            show_legend=True, legend_display="floating"))  # "top" leaves a short panel no plot

    three_d = fl.ThreeDeePanel(title="vehicle", config=fl.ThreeDeeConfig(
        follow_tf="body", fixed_frame="world", follow_mode="follow-position",
        # 1.6 m from the body, 55 deg down from the vertical: the rim (r 0.2 m) and the path
        # (a 0.25 m circle) fill the panel; near 1 cm so that zooming in does not clip
        camera_state=fl.ThreeDeeCameraState(distance=1.6, phi=55.0, theta_offset=45.0,
                                            near=0.01, far=500.0),
        scene=fl.BaseRendererSceneSettings(  # frame names drawn 0.5 m high would hide the rim
            transforms=fl.BaseRendererTransforms(show_label=False)),
        topics={"/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/pose": fl.BaseRendererPoseTopicSettings(visible=False)}))
    timeline = fl.StateTransitionsPanel(title="mode and failsafes", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value="/plot/status.mode", label="mode"),
               fl.StateTransitionsSeries(value="/plot/status.substate", label="substate"),
               fl.StateTransitionsSeries(value="/plot/status.failsafe", label="failsafes")]))
    plots_col = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=plot("tracking error [cm]",
                                  ("/plot/tracking.cross_cm", "cross-track"),
                                  ("/plot/tracking.along_cm", "along-track"))),
        fl.SplitItem(content=plot("theta [deg]", ("/plot/theta.theta_deg", "theta"),
                                  ("/plot/theta.reference_deg", "reference"))),
        fl.SplitItem(content=plot("battery [V] and loop lateness [ms]",
                                  ("/plot/battery.voltage", "voltage"),
                                  ("/plot/loop.late_p99_ms", "p99 lateness"))),
    ])
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=plots_col),
        fl.SplitItem(proportion=1, content=timeline),
        fl.SplitItem(proportion=1, content=fl.LogPanel(title="events", config=fl.LogConfig(
            topic_to_render="/event"))),
    ])
    root = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=2, content=right),
    ]))
    return json.dumps(json.loads(root.to_json()), indent=2) + "\n"


# Foxglove Studio 1.x (the open-source app, and its fork Lichtblick) keeps a layout as
# LayoutData: panels by id ("<type>!<name>") with their configs, and a binary split tree.
# The SDK's layout names its panels differently; the title lives in the panel's config.
STUDIO_PANEL_TYPES = {"ThreeDee": "3D", "Plot": "Plot", "StateTransitions": "StateTransitions",
                      "Log": "RosOut"}
STUDIO_TITLE_KEY = "foxglovePanelTitle"


def _studio_config(kind: str, config: dict[str, Any]) -> dict[str, Any]:
    """One panel's config as Studio 1.x reads it: the SDK's keys (the same camelCase names)
    with the fields Studio needs and the SDK leaves out (each series' timestamp source)."""
    out = dict(config)
    if kind in ("Plot", "StateTransitions"):
        out["paths"] = [{"enabled": True, "timestampMethod": "receiveTime", **p}
                        for p in config.get("paths", [])]
        out.setdefault("isSynced", True)
    if kind == "Plot":
        out.setdefault("xAxisVal", "timestamp")
    if kind == "Log":
        out = {"searchTerms": [], "minLogLevel": 1, **out}
    return out


def studio_layout(sdk_layout: str) -> str:
    """The SDK layout (the JSON of :func:`layout`) in Foxglove Studio 1.x's format (JSON), for
    the open-source Foxglove Studio and Lichtblick, which do not read the SDK's format.

    An n-way split becomes nested two-way splits, each ``splitPercentage`` [%] the first
    item's share of the proportions that remain. Panel ids are ``<type>!rqd<n>`` in tree
    order. Raises :class:`FoxgloveError` naming a panel type Studio 1.x has no panel for."""
    config_by_id: dict[str, dict[str, Any]] = {}

    def panel(node: dict[str, Any]) -> str:
        kind = node["panelType"]
        if kind not in STUDIO_PANEL_TYPES:
            raise FoxgloveError(f"layout: panel type {kind!r} has no Foxglove Studio 1.x "
                                f"panel (known: {sorted(STUDIO_PANEL_TYPES)})")
        pid = f"{STUDIO_PANEL_TYPES[kind]}!rqd{len(config_by_id)}"
        cfg = _studio_config(kind, node.get("config", {}))
        if "title" in node:
            cfg[STUDIO_TITLE_KEY] = node["title"]
        config_by_id[pid] = cfg
        return pid

    def tree(node: dict[str, Any]) -> str | dict[str, Any]:
        if node["type"] == "panel":
            return panel(node)
        if node["type"] != "split" or not node.get("items"):
            raise FoxgloveError(f"layout: cannot convert a {node['type']!r} node "
                                "(only panels and non-empty splits)")
        items = [(float(i.get("proportion", 1.0)), tree(i["content"])) for i in node["items"]]

        def join(rest: list[tuple[float, str | dict[str, Any]]]) -> str | dict[str, Any]:
            if len(rest) == 1:
                return rest[0][1]
            total = sum(p for p, _ in rest)
            return {"direction": node["direction"], "first": rest[0][1],
                    "second": join(rest[1:]), "splitPercentage": 100.0 * rest[0][0] / total}
        return join(items)

    root = tree(json.loads(sdk_layout)["content"])
    data = {"configById": config_by_id, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}, "layout": root}
    return json.dumps(data, indent=2) + "\n"


if __name__ == "__main__":
    import sys
    from pathlib import Path

    out = Path(sys.argv[1]) if len(sys.argv) > 1 else (
        Path(__file__).resolve().parents[2] / "configs" / "foxglove" / "rqd.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    sdk = layout()
    out.write_text(sdk)
    studio = out.with_name(out.stem + "-studio.json")
    studio.write_text(studio_layout(sdk))
    print(out, studio)
