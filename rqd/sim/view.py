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


def main(log: Path, png: Path, t_at: float | None) -> None:
    dec = _decoders(log)
    plots: dict[str, list[tuple[float, dict[str, Any]]]] = {}
    tfs: list[tuple[float, dict[str, Any]]] = []
    scenes: list[tuple[float, dict[str, Any]]] = []
    events: list[tuple[float, str]] = []
    for m in read_log(log):
        if m.topic.startswith("/plot/"):
            plots.setdefault(m.topic, []).append((m.t, m.data))
        elif m.topic == "/tf":
            tfs.append((m.t, MessageToDict(dec["/tf"].FromString(m.data))))
        elif m.topic == "/scene":
            scenes.append((m.t, MessageToDict(dec["/scene"].FromString(m.data))))
        elif m.topic == "/event":
            events.append((m.t, MessageToDict(dec["/event"].FromString(m.data))["message"]))
    rolling = [t for t, s in scenes if any(e["id"] == "horizon/predicted"
                                           for e in s.get("entities", []))]
    if t_at is None:
        t_at = rolling[len(rolling) // 2] if rolling else scenes[-1][0]
    _, scene = min(scenes, key=lambda x: abs(x[0] - t_at))
    _, tf = min(tfs, key=lambda x: abs(x[0] - t_at))
    frames: dict[str, tuple[tuple[float, float, float], tuple[float, float, float, float]]] = {
        "world": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))}
    for x in tf["transforms"]:
        pp, pq = frames[x["parentFrameId"]]
        tr = rotate(pq, _v(x["translation"]))
        frames[x["childFrameId"]] = ((pp[0] + tr[0], pp[1] + tr[1], pp[2] + tr[2]),
                                     qmul(pq, _q(x["rotation"])))

    def world(frame: str, p: tuple[float, float, float]) -> tuple[float, float, float]:
        o, q = frames.get(frame, frames["world"])
        r = rotate(q, p)
        return (o[0] + r[0], o[1] + r[1], o[2] + r[2])

    fig = plt.figure(figsize=(15, 8.5), facecolor="#1e1e24")
    plt.rcParams.update({"text.color": "w", "axes.labelcolor": "w", "xtick.color": "#bbb",
                         "ytick.color": "#bbb", "axes.edgecolor": "#666"})
    ax: Any = fig.add_axes((0.01, 0.05, 0.57, 0.9), projection="3d", facecolor="#1e1e24")
    ax.set_title(f"3D: /scene in /tf frames at t = {t_at:.2f} s", color="w")
    for e in scene.get("entities", []):
        fr = e.get("frameId", "world")
        for ln in e.get("lines", []):
            pts = [world(fr, _v(p)) for p in ln.get("points", [])]
            if ln.get("type") == "LINE_LOOP":
                pts.append(pts[0])
            c = ln.get("color", {})
            rgb = (c.get("r", 0.0), c.get("g", 0.0), c.get("b", 0.0))
            if ln.get("type") == "LINE_LIST":
                for p0, p1 in zip(pts[::2], pts[1::2], strict=False):
                    ax.plot(*zip(p0, p1, strict=True), color=rgb, lw=2)
            else:
                ax.plot(*zip(*pts, strict=True), color=rgb, lw=2,
                        label=e["id"] if e["id"].startswith(("path", "horizon")) else None)
        for tri in e.get("triangles", []):
            pts = [world(fr, _v(p)) for p in tri.get("points", [])][::6]
            ax.plot(*zip(*pts, strict=True), color="#8a8a99", lw=1)
        for ar in e.get("arrows", []):
            pose = ar["pose"]
            base = world(fr, _v(pose["position"]))
            d = rotate(qmul(frames.get(fr, frames["world"])[1], _q(pose["orientation"])),
                       (ar.get("shaftLength", 0.0) + ar.get("headLength", 0.0), 0.0, 0.0))
            c = ar.get("color", {})
            ax.quiver(*base, *d, color=(c.get("r", 0.0), c.get("g", 0.0), c.get("b", 0.0)),
                      lw=2)
        for cube in e.get("cubes", []):
            p = _v(cube["pose"]["position"])
            ax.scatter(*p, color="#b0a090", s=30)
    o = frames.get("body", frames["world"])[0]
    span = 0.35
    ax.set_xlim(o[0] - span, o[0] + span)
    ax.set_ylim(o[1] - span, o[1] + span)
    ax.set_zlim(0, 2 * span)
    ax.view_init(elev=14, azim=-72)
    ax.legend(loc="upper left", fontsize=8, facecolor="#2a2a33", labelcolor="w")

    def series(topic: str, key: str) -> tuple[list[float], list[float]]:
        xs = [(t, math.nan if d.get(key) is None else d[key]) for t, d in plots.get(topic, [])]
        return [t for t, _ in xs], [v for _, v in xs]  # NaN: a gap, as Foxglove's plot has

    specs = [("tracking error [cm]", "/plot/tracking", ("cross_cm", "along_cm")),
             ("theta [deg]", "/plot/theta", ("theta_deg", "reference_deg"))]
    for i, (title, topic, keys) in enumerate(specs):
        a = fig.add_axes((0.63, 0.71 - 0.25 * i, 0.35, 0.2), facecolor="#26262e")
        for k in keys:
            a.plot(*series(topic, k), lw=1.2, label=k)
        a.axvline(t_at, color="#888", lw=0.8)
        a.set_title(title, fontsize=10)
        a.legend(fontsize=7, facecolor="#2a2a33", labelcolor="w")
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
    fig.text(0.63, 0.17, "events (/event, foxglove.Log)", fontsize=10)
    lines = [f"{t:7.2f}  {msg[:70]}" for t, msg in events if t <= t_at][-6:]
    fig.text(0.63, 0.02, "\n".join(lines), fontsize=8, family="monospace", color="#ddd")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=80, facecolor=fig.get_facecolor())
    print(png, t_at)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]) if len(sys.argv) > 3 else None)
