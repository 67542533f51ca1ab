"""The flight log: every run writes an MCAP file.

Channels (JSON messages with JSON schemas): ``/state``, ``/command``, ``/reference``,
``/controller``, ``/event``, ``/health``, and ``/pose`` as Foxglove's well-known
``foxglove.PoseInFrame`` so Foxglove and PlotJuggler show it as a 3D pose. Writing happens on
a thread fed by a bounded queue, so the control loop never waits on the disk; the writer
finishes a chunk every ``chunk_seconds``, so a killed process loses at most about that much
(plus the queue). An MCAP writer keeps every chunk's index for the footer (about 1.4 kB a
chunk here, 5 MB an hour at 2 chunks a second), so a run longer than ``rotate_seconds``
continues in the next file of its series, ``X.mcap``, ``X.001.mcap``, ``X.002.mcap``, ...
(:func:`log_series`), each a complete log. :func:`read_log` reads a finished file or one cut
short by a kill.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

log = logging.getLogger(__name__)

POSE_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {
            "position": {"type": "object", "properties": {
                k: {"type": "number"} for k in ("x", "y", "z")}},
            "orientation": {"type": "object", "properties": {
                k: {"type": "number"} for k in ("x", "y", "z", "w")}},
        }},
    },
}


def _object_schema(title: str, description: str) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object"}


CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/state": ("rqd.State", _object_schema("rqd.State", "the Zenoh state message")),
    "/command": ("rqd.Command", _object_schema("rqd.Command", "commands to drivers")),
    "/reference": ("rqd.Reference", _object_schema("rqd.Reference", "controller references")),
    "/controller": ("rqd.ControllerStatus",
                    _object_schema("rqd.ControllerStatus", "solve time, iterations, status")),
    "/event": ("rqd.Event", _object_schema("rqd.Event", "mode changes, failsafes, refusals")),
    "/health": ("rqd.Health", _object_schema("rqd.Health", "link states and ages")),
    "/request": ("rqd.Request", _object_schema("rqd.Request", "remote commands and replies")),
    "/pose": ("foxglove.PoseInFrame", POSE_SCHEMA),
}


def pose_message(t: float, position: Any, quat_wxyz: Any, frame: str = "world") -> dict[str, Any]:
    """A foxglove.PoseInFrame from a position [m] and a [w, x, y, z] quaternion at t [s]."""
    sec = int(t)
    w, x, y, z = (float(v) for v in quat_wxyz)
    px, py, pz = (float(v) for v in position)
    return {"timestamp": {"sec": sec, "nsec": int((t - sec) * 1e9)}, "frame_id": frame,
            "pose": {"position": {"x": px, "y": py, "z": pz},
                     "orientation": {"x": x, "y": y, "z": z, "w": w}}}


@dataclass
class RecorderStats:
    """What the recorder did."""

    written: int = 0
    dropped: int = 0
    chunks: int = 0
    errors: int = 0
    files: int = 0
    """Files of the series begun (1 until the first rotation)."""


def segment_path(path: Path, k: int) -> Path:
    """The ``k``-th file of the log series that starts at ``path`` (k = 0: ``path``)."""
    return path if k == 0 else path.with_name(f"{path.stem}.{k:03d}{path.suffix}")


def log_series(path: Path) -> list[Path]:
    """``path`` and the files it continued in, in order (those that exist)."""
    out: list[Path] = []
    while (p := segment_path(path, len(out))).exists():
        out.append(p)
    return out


class Recorder:
    """An MCAP flight log written on its own thread."""

    def __init__(self, path: Path, chunk_seconds: float = 0.5, max_queue: int = 20000,
                 rotate_seconds: float = 0.0) -> None:
        self.path = path
        self.chunk_seconds = chunk_seconds
        self.rotate_seconds = rotate_seconds
        """[s] of log time after which the log continues in the next file of its series, at a
        chunk boundary (0: never)"""
        self.stats = RecorderStats()
        self._q: queue.Queue[tuple[str, int, Any] | None] = queue.Queue(maxsize=max_queue)
        self._thread: threading.Thread | None = None
        self._stream: IO[bytes] | None = None

    def start(self) -> None:
        """Open the file and start the writer thread."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")  # noqa: SIM115 (closed by the thread)
        self._thread = threading.Thread(target=self._run, name="rqd-recorder", daemon=True)
        self._thread.start()

    def write(self, topic: str, t: float, msg: Any) -> None:
        """Queue one message for ``topic`` at time t [s]; dropped (and counted) when full."""
        if topic not in CHANNELS:
            raise ValueError(f"unknown log topic {topic!r}")
        try:
            self._q.put_nowait((topic, int(t * 1e9), msg))
        except queue.Full:
            self.stats.dropped += 1

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, finish the file (footer, index) and stop the thread."""
        if self._thread is None:
            return
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            self.stats.dropped += 1
        self._thread.join(timeout)
        self._thread = None

    def _run(self) -> None:
        assert self._stream is not None
        stream, k = self._stream, 0
        while True:
            self.stats.files = k + 1
            ended = self._write_file(stream)
            stream.close()
            if ended:
                return
            k += 1
            try:
                stream = open(segment_path(self.path, k), "wb")  # noqa: SIM115 (closed above)
            except OSError as e:
                log.error("log: cannot open %s, logging stops: %s", segment_path(self.path, k), e)
                self._drain()
                return

    def _write_file(self, stream: IO[bytes]) -> bool:
        """One file of the series; True at the end of the log, False when it is time for the
        next file."""
        w = Writer(stream, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024)
        w.start(profile="", library="rqd")
        ids: dict[str, int] = {}
        for topic, (name, schema) in CHANNELS.items():
            sid = w.register_schema(name=name, encoding="jsonschema",
                                    data=json.dumps(schema).encode())
            ids[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        w.flush()
        seq = 0
        last_flush = time.monotonic()
        first_ns: int | None = None  # log time of the file's first message
        last_ns = 0
        while True:
            try:
                item = self._q.get(timeout=self.chunk_seconds / 2)
            except queue.Empty:
                item = ("", 0, None)
            if item is None:
                w.finish()
                return True
            topic, t_ns, msg = item
            if topic:
                try:
                    data = json.dumps(msg, default=_default).encode()
                    w.add_message(channel_id=ids[topic], log_time=t_ns, publish_time=t_ns,
                                  data=data, sequence=seq)
                    seq += 1
                    self.stats.written += 1
                    first_ns = t_ns if first_ns is None else first_ns
                    last_ns = max(last_ns, t_ns)
                except (TypeError, ValueError) as e:
                    self.stats.errors += 1
                    log.warning("log: cannot encode a %s message: %s", topic, e)
            now = time.monotonic()
            if now - last_flush >= self.chunk_seconds:
                w.flush()
                self.stats.chunks += 1
                last_flush = now
                if (self.rotate_seconds > 0 and first_ns is not None
                        and last_ns - first_ns >= self.rotate_seconds * 1e9):
                    w.finish()
                    return False

    def _drain(self) -> None:
        """Nothing can be written any more: count what comes as dropped until the end."""
        while (item := self._q.get()) is not None:
            if item[0]:
                self.stats.dropped += 1


def _default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    if hasattr(o, "__dataclass_fields__"):
        return {k: getattr(o, k) for k in o.__dataclass_fields__}
    return str(o)


@dataclass(frozen=True)
class LogMessage:
    """One message read back from a log."""

    topic: str
    t: float
    data: Any


def read_log(path: Path) -> Iterator[LogMessage]:
    """Messages of an MCAP log in file order; stops quietly where a killed writer stopped."""
    from mcap.records import Channel, Message

    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    yield LogMessage(topics.get(rec.channel_id, "?"), rec.log_time / 1e9,
                                     json.loads(rec.data))
        except (McapError, EOFError, ValueError, KeyError) as e:
            log.debug("log %s ends early: %s", path, e)
