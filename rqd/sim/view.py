"""Render, from a flight log, a picture laid out like configs/foxglove/rqd.json: the 3D scene
(as Foxglove's 3D panel would draw the /scene entities placed by /tf) at one moment, the
tracking error and theta plots, the mode timeline and the event log. This is a stand-in for
a screenshot of Foxglove itself (its app could not be run offline here), drawn with
matplotlib from the log's own channels: every line on it is decoded from the MCAP file.

    python -m rqd.sim.view out/sim/hybrid/log.mcap configs/foxglove/view.png [T]

Needs the dev and plots extras (protobuf, matplotlib).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader

from rqd.controllers.frames import qmul, rotate
from rqd.runtime.recorder import read_log


def _decoders(path: Path) -> dict[str, Any]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    out = {}
    for c in summary.channels.values():
        s = summary.schemas[c.schema_id]
        if c.message_encoding == "protobuf":
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(s.data).file:
                pool.Add(fd)
            out[c.topic] = message_factory.GetMessageClass(pool.FindMessageTypeByName(s.name))
    return out


def _q(d: dict[str, Any]) -> tuple[float, float, float, float]:
    return (d.get("w", 0.0), d.get("x", 0.0), d.get("y", 0.0), d.get("z", 0.0))


def _v(d: dict[str, Any]) -> tuple[float, float, float]:
    return (d.get("x", 0.0), d.get("y", 0.0), d.get("z", 0.0))


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Frames = dict[str, tuple[Vec3, Quat]]
"""Frame id -> (origin, orientation) in the world."""
Timed = list[tuple[float, dict[str, Any]]]


@dataclass
class _Log:
    """The channels the picture is drawn from, decoded: (log time [s], message)."""

    plots: dict[str, Timed] = field(default_factory=dict)
    tfs: Timed = field(default_factory=list)
    scenes: Timed = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)


def _read(log: Path) -> _Log:
    dec = _decoders(log)
    out = _Log()
    for m in read_log(log):
        if m.topic.startswith("/plot/"):
            out.plots.setdefault(m.topic, []).append((m.t, m.data))
        elif m.topic == "/tf":
            out.tfs.append((m.t, MessageToDict(dec["/tf"].FromString(m.data))))
        elif m.topic == "/scene":
            out.scenes.append((m.t, MessageToDict(dec["/scene"].FromString(m.data))))
        elif m.topic == "/event":
            out.events.append((m.t, MessageToDict(dec["/event"].FromString(m.data))["message"]))
    return out


def _moment(lg: _Log) -> float:
    """The middle of the scenes that show a predicted horizon (rolling), else the last."""
    rolling = [t for t, s in lg.scenes if any(e["id"] == "horizon/predicted"
                                              for e in s.get("entities", []))]
    return rolling[len(rolling) // 2] if rolling else lg.scenes[-1][0]


def _frames(tf: dict[str, Any]) -> Frames:
    """Every frame of one /tf message placed in the world (parents come first)."""
    frames: Frames = {"world": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))}
    for x in tf["transforms"]:
        pp, pq = frames[x["parentFrameId"]]
        tr = rotate(pq, _v(x["translation"]))
        frames[x["childFrameId"]] = ((pp[0] + tr[0], pp[1] + tr[1], pp[2] + tr[2]),
                                     qmul(pq, _q(x["rotation"])))
    return frames


def _world(frames: Frames, frame: str, p: Vec3) -> Vec3:
    o, q = frames.get(frame, frames["world"])
    r = rotate(q, p)
    return (o[0] + r[0], o[1] + r[1], o[2] + r[2])


def _rgb(c: dict[str, float]) -> tuple[float, float, float]:
    return (c.get("r", 0.0), c.get("g", 0.0), c.get("b", 0.0))


def _draw_lines(ax: Any, e: dict[str, Any], frames: Frames) -> None:
    fr = e.get("frameId", "world")
    for ln in e.get("lines", []):
        pts = [_world(frames, fr, _v(p)) for p in ln.get("points", [])]
        if ln.get("type") == "LINE_LOOP":
            pts.append(pts[0])
        rgb = _rgb(ln.get("color", {}))
        if ln.get("type") == "LINE_LIST":
            for p0, p1 in zip(pts[::2], pts[1::2], strict=False):
                ax.plot(*zip(p0, p1, strict=True), color=rgb, lw=2)
        else:
            ax.plot(*zip(*pts, strict=True), color=rgb, lw=2,
                    label=e["id"] if e["id"].startswith(("path", "horizon")) else None)


def _draw_shapes(ax: Any, e: dict[str, Any], frames: Frames) -> None:
    """An entity's triangles (a sparse outline), arrows and cubes (their centres)."""
    fr = e.get("frameId", "world")
    for tri in e.get("triangles", []):
        pts = [_world(frames, fr, _v(p)) for p in tri.get("points", [])][::6]
        ax.plot(*zip(*pts, strict=True), color="#8a8a99", lw=1)
    for ar in e.get("arrows", []):
        pose = ar["pose"]
        base = _world(frames, fr, _v(pose["position"]))
        d = rotate(qmul(frames.get(fr, frames["world"])[1], _q(pose["orientation"])),
                   (ar.get("shaftLength", 0.0) + ar.get("headLength", 0.0), 0.0, 0.0))
        ax.quiver(*base, *d, color=_rgb(ar.get("color", {})), lw=2)
    for cube in e.get("cubes", []):
        p = _v(cube["pose"]["position"])
        ax.scatter(*p, color="#b0a090", s=30)


def _draw_scene(fig: Any, scene: dict[str, Any], frames: Frames, t_at: float) -> None:
    """The 3D panel: the scene's entities in their frames, centred on the body."""
    ax: Any = fig.add_axes((0.01, 0.05, 0.57, 0.9), projection="3d", facecolor="#1e1e24")
    ax.set_title(f"3D: /scene in /tf frames at t = {t_at:.2f} s", color="w")
    for e in scene.get("entities", []):
        _draw_lines(ax, e, frames)
        _draw_shapes(ax, e, frames)
    o = frames.get("body", frames["world"])[0]
    span = 0.35
    ax.set_xlim(o[0] - span, o[0] + span)
    ax.set_ylim(o[1] - span, o[1] + span)
    ax.set_zlim(0, 2 * span)
    ax.view_init(elev=14, azim=-72)
    ax.legend(loc="upper left", fontsize=8, facecolor="#2a2a33", labelcolor="w")


def _series(plots: dict[str, Timed], topic: str, key: str) -> tuple[list[float], list[float]]:
    xs = [(t, math.nan if d.get(key) is None else d[key]) for t, d in plots.get(topic, [])]
    return [t for t, _ in xs], [v for _, v in xs]  # NaN: a gap, as Foxglove's plot has


def _draw_plots(fig: Any, plots: dict[str, Timed], t_at: float) -> None:
    """The tracking error and theta plots, the moment marked."""
    specs = [("tracking error [cm]", "/plot/tracking", ("cross_cm", "along_cm")),
             ("theta [deg]", "/plot/theta", ("theta_deg", "reference_deg"))]
    for i, (title, topic, keys) in enumerate(specs):
        a = fig.add_axes((0.63, 0.71 - 0.25 * i, 0.35, 0.2), facecolor="#26262e")
        for k in keys:
            a.plot(*_series(plots, topic, k), lw=1.2, label=k)
        a.axvline(t_at, color="#888", lw=0.8)
        a.set_title(title, fontsize=10)
        a.legend(fontsize=7, facecolor="#2a2a33", labelcolor="w")


def _draw_modes(fig: Any, plots: dict[str, Timed]) -> None:
    """The mode timeline from /plot/status."""
    a = fig.add_axes((0.63, 0.3, 0.35, 0.1), facecolor="#26262e")
    status = plots.get("/plot/status", [])
    modes = sorted({d["mode"] for _, d in status})
    colors = plt.get_cmap("tab10")
    for j in range(len(status) - 1):
        t0, d0 = status[j]
        a.axvspan(t0, status[j + 1][0], color=colors(modes.index(d0["mode"])), lw=0)
    for j, mname in enumerate(modes):
        a.plot([], [], color=colors(j), lw=6, label=mname)
    a.set_yticks([])
    a.set_title("mode (/plot/status.mode)", fontsize=10)
    a.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.25),
             facecolor="#2a2a33", labelcolor="w")


def main(log: Path, png: Path, t_at: float | None) -> None:
    """Draw ``log`` at ``t_at`` [s] of log time (None: the middle of the rolling) to ``png``."""
    lg = _read(log)
    if t_at is None:
        t_at = _moment(lg)
    _, scene = min(lg.scenes, key=lambda x: abs(x[0] - t_at))
    _, tf = min(lg.tfs, key=lambda x: abs(x[0] - t_at))
    fig = plt.figure(figsize=(15, 8.5), facecolor="#1e1e24")
    plt.rcParams.update({"text.color": "w", "axes.labelcolor": "w", "xtick.color": "#bbb",
                         "ytick.color": "#bbb", "axes.edgecolor": "#666"})
    _draw_scene(fig, scene, _frames(tf), t_at)
    _draw_plots(fig, lg.plots, t_at)
    _draw_modes(fig, lg.plots)
    fig.text(0.63, 0.17, "events (/event, foxglove.Log)", fontsize=10)
    lines = [f"{t:7.2f}  {msg[:70]}" for t, msg in lg.events if t <= t_at][-6:]
    fig.text(0.63, 0.02, "\n".join(lines), fontsize=8, family="monospace", color="#ddd")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=80, facecolor=fig.get_facecolor())
    print(png, t_at)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]) if len(sys.argv) > 3 else None)
