"""The flight log: every run writes an MCAP file, and the live Foxglove view serves the same
channels.

Channels (one Foxglove SDK context, :mod:`rqd.net.foxglove`): rqd's JSON channels
``/state``, ``/command``, ``/reference``, ``/controller``, ``/health``, ``/request`` (JSON
schemas), Foxglove's well-known ``/tf`` (foxglove.FrameTransforms), ``/pose``
(foxglove.PoseInFrame), ``/scene`` (foxglove.SceneUpdate) and ``/event`` (foxglove.Log), and
numeric ``/plot/...`` channels (:mod:`rqd.runtime.channels`). The file is written by the SDK's
MCAP writer, and a WebSocket server started on the same context (:meth:`Recorder.serve`)
sends a client exactly what the log holds, so a log replays as the live view looked.

Building and writing happen on a thread fed by a bounded queue, so the control loop never
waits on the disk or a client; the writer finishes a chunk every ``chunk_seconds``, so a
killed process loses at most about that much (plus the queue). An MCAP writer keeps every
chunk's index for the footer (about 1.4 kB a chunk here, 5 MB an hour at 2 chunks a second),
so a run longer than ``rotate_seconds`` continues in the next file of its series,
``X.mcap``, ``X.001.mcap``, ``X.002.mcap``, ... (:func:`log_series`), each a complete log.
:func:`read_log` reads a finished file or one cut short by a kill, old logs (every channel
JSON) as well as new ones.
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
from typing import Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter
from foxglove.websocket import WebSocketServer
from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader

from rqd.config.runtime import Foxglove
from rqd.net.foxglove import JSON_CHANNELS, LiveChannels, start_server
from rqd.runtime.channels import NO_EXTRAS, TOPICS, Extras, Scene

log = logging.getLogger(__name__)

CHANNELS: dict[str, str] = {**{k: v[0] for k, v in JSON_CHANNELS.items()}, **TOPICS}
"""Every topic of the log: topic -> schema name."""

WRITABLE = {*JSON_CHANNELS, "/event"}
"""Topics :meth:`Recorder.write` takes (the others come from :meth:`Recorder.publish`)."""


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
    """The flight log (``path``; None: no file) and the live view's channels, written on
    their own thread."""

    def __init__(self, path: Path | None, chunk_seconds: float = 0.5, max_queue: int = 20000,
                 rotate_seconds: float = 0.0, scene: Scene | None = None,
                 scene_rate: float = 10.0) -> None:
        self.path = path
        self.chunk_seconds = chunk_seconds
        self.rotate_seconds = rotate_seconds
        """[s] of log time after which the log continues in the next file of its series, at a
        chunk boundary (0: never)"""
        self.stats = RecorderStats()
        self.context = foxglove.Context()
        """The SDK context every channel, the MCAP writer and the live server share."""
        self.channels: LiveChannels | None = None
        self.server: WebSocketServer | None = None
        self._scene, self._scene_rate = scene, scene_rate
        self._q: queue.Queue[tuple[str, int, Any] | None] = queue.Queue(maxsize=max_queue)
        self._thread: threading.Thread | None = None
        self._writer: MCAPWriter | None = None

    def start(self) -> None:
        """Open the file and start the writer thread."""
        self.channels = LiveChannels(self.context, self._scene, self._scene_rate)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = self._open(self.path)
        self._thread = threading.Thread(target=self._run, name="rqd-recorder", daemon=True)
        self._thread.start()

    def serve(self, cfg: Foxglove, name: str = "rqd") -> int:
        """Start the live Foxglove server on these channels; its port (FoxgloveError if it
        cannot listen)."""
        self.server = start_server(self.context, cfg, name)
        return int(self.server.port)

    def _open(self, path: Path) -> MCAPWriter:
        return foxglove.open_mcap(path, allow_overwrite=True, context=self.context,
                                  writer_options=MCAPWriteOptions(
                                      compression=MCAPCompression.Zstd,
                                      chunk_size=4 * 1024 * 1024, profile=""))

    def write(self, topic: str, t: float, msg: Any) -> None:
        """Queue one message for ``topic`` at time t [s]; dropped (and counted) when full."""
        if topic not in WRITABLE:
            raise ValueError(f"unknown log topic {topic!r} (one of {sorted(WRITABLE)})")
        self._put((topic, int(t * 1e9), msg))

    def publish(self, t: float, state: dict[str, Any], extras: Extras = NO_EXTRAS) -> None:
        """Queue one state message at t [s] for every channel made from it (``/state``,
        ``/health``, ``/tf``, ``/pose``, ``/scene``, the plots): the one call the control
        loop makes per state publication."""
        self._put(("", int(t * 1e9), (t, state, extras)))

    def _put(self, item: tuple[str, int, Any]) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.stats.dropped += 1

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, finish the file (footer, index), stop the thread and the
        server."""
        if self._thread is not None:
            try:
                self._q.put(None, timeout=timeout)
            except queue.Full:
                self.stats.dropped += 1
            self._thread.join(timeout)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def _run(self) -> None:
        k = 0
        while True:
            self.stats.files = k + 1
            ended = self._write_file()
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            if ended:
                return
            k += 1
            assert self.path is not None
            try:
                self._writer = self._open(segment_path(self.path, k))
            except Exception as e:  # the SDK's I/O errors: the live view goes on without a log
                log.error("log: cannot open %s, logging stops: %s", segment_path(self.path, k),
                          e)
                self.path = None

    def _write_file(self) -> bool:
        """One file of the series; True at the end of the log, False when it is time for the
        next file."""
        assert self.channels is not None
        ch = self.channels
        last_flush = time.monotonic()
        first_ns: int | None = None  # log time of the file's first message
        last_ns = 0
        while True:
            try:
                item = self._q.get(timeout=self.chunk_seconds / 2)
            except queue.Empty:
                item = ("", -1, None)
            if item is None:
                return True
            topic, t_ns, msg = item
            if t_ns >= 0:
                try:
                    if topic:
                        ch.write(topic, t_ns, msg)
                    else:
                        ch.publish(*msg)
                    self.stats.written += 1
                    first_ns = t_ns if first_ns is None else first_ns
                    last_ns = max(last_ns, t_ns)
                except Exception as e:  # one bad message must not end the log or the view
                    self.stats.errors += 1
                    log.warning("log: cannot encode a %s message: %s", topic or "state", e)
            now = time.monotonic()
            if now - last_flush >= self.chunk_seconds:
                last_flush = now
                if self._writer is not None:
                    self._writer.flush()
                    self.stats.chunks += 1
                    if (self.rotate_seconds > 0 and first_ns is not None
                            and last_ns - first_ns >= self.rotate_seconds * 1e9):
                        return False


@dataclass(frozen=True)
class LogMessage:
    """One message read back from a log: ``data`` decoded when its encoding is JSON, else the
    raw bytes (decode by ``schema``, e.g. protobuf ``foxglove.SceneUpdate``)."""

    topic: str
    t: float
    data: Any
    schema: str = ""
    encoding: str = "json"


def read_log(path: Path) -> Iterator[LogMessage]:
    """Messages of an MCAP log in file order; stops quietly where a killed writer stopped."""
    from mcap.records import Channel, Message, Schema

    channels: dict[int, tuple[str, str, int]] = {}
    schemas: dict[int, str] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, rec.message_encoding, rec.schema_id)
                elif isinstance(rec, Message):
                    topic, enc, sid = channels.get(rec.channel_id, ("?", "json", 0))
                    data = json.loads(rec.data) if enc == "json" else bytes(rec.data)
                    yield LogMessage(topic, rec.log_time / 1e9, data, schemas.get(sid, ""), enc)
        except (McapError, EOFError, ValueError, KeyError) as e:
            log.debug("log %s ends early: %s", path, e)
