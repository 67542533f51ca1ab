"""The MCAP flight log: readable by the mcap library, Foxglove pose schema, and at most about
one chunk lost when the writing process is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from rqd.runtime.recorder import CHANNELS, Recorder, log_series, read_log


def test_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "log.mcap"
    r = Recorder(p, chunk_seconds=0.1)
    r.start()
    for i in range(200):
        t = i * 0.01
        r.publish(t, {"t": t, "mode": "rolling", "position": [i * 0.01, 0, 0.18],
                      "attitude": [0.0, 0.0, 0.0]})
    r.write("/event", 2.0, {"t": 2.0, "level": "info", "kind": "mode", "message": "x"})
    r.close()
    assert r.stats.written == 201 and r.stats.dropped == 0
    with open(p, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic for c in summary.channels.values()}
        # every channel with a message (no scene: the recorder was given no vehicle)
        assert topics == set(CHANNELS) - {"/command", "/reference", "/controller", "/request",
                                          "/health", "/scene"}
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas["foxglove.PoseInFrame"] == "protobuf"
        assert schemas["rqd.State"] == "jsonschema"
        msgs = list(reader.iter_messages(topics=["/pose"]))
    assert len(msgs) == 200
    poses = [m for m in read_log(p) if m.topic == "/pose"]
    assert poses[-1].schema == "foxglove.PoseInFrame" and isinstance(poses[-1].data, bytes)
    states = [m for m in read_log(p) if m.topic == "/state"]
    assert states[-1].data["position"][0] == 1.99


def test_a_long_log_continues_in_the_next_file_of_its_series(tmp_path: Path) -> None:
    """With rotate_seconds, each span of log time is a complete file of its own (footer and
    index: the writer's index no longer grows with the run); together they hold every
    message, in order, none twice."""
    p = tmp_path / "log.mcap"
    r = Recorder(p, chunk_seconds=0.05, rotate_seconds=0.4)
    r.start()
    n, t0 = 0, time.monotonic()
    while (t := time.monotonic() - t0) < 1.5:  # log time is the wall clock, as the daemon's
        r.write("/state", t, {"t": t, "i": n})
        n += 1
        time.sleep(0.01)
    r.close()
    files = log_series(p)
    assert files[0] == p and [f.name for f in files[1:3]] == ["log.001.mcap", "log.002.mcap"]
    assert r.stats.files == len(files) >= 3 and r.stats.written == n
    seen: list[int] = []
    for f in files:
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None  # finished, with its index
        ts = [m.t for m in read_log(f)]
        assert ts and ts[-1] - ts[0] < 0.4 + 0.3  # one span (rotated at a chunk boundary)
        seen += [m.data["i"] for m in read_log(f)]
    assert seen == list(range(n))
    assert log_series(tmp_path / "none.mcap") == []


def test_unknown_topic_refused(tmp_path: Path) -> None:
    r = Recorder(tmp_path / "x.mcap")
    try:
        r.write("/nope", 0.0, {})
    except ValueError as e:
        assert "/nope" in str(e)
    else:
        raise AssertionError("unknown topic accepted")


def test_unencodable_message_counted_not_fatal(tmp_path: Path) -> None:
    p = tmp_path / "log.mcap"
    r = Recorder(p)
    r.start()
    r.write("/state", 0.0, {"x": float("nan")})  # NaN is written as null
    r.write("/state", 0.1, {"bad": {1, 2}})  # a set: encoded via str()
    r.write("/state", 0.2, {"ok": 1})
    r.close()
    assert [m.data for m in read_log(p)][-1] == {"ok": 1}


CHILD = """
import sys, time
from pathlib import Path
from rqd.runtime.recorder import Recorder
r = Recorder(Path(sys.argv[1]), chunk_seconds=0.25)
r.start()
t0 = time.monotonic()
print("started", flush=True)
while True:
    t = time.monotonic() - t0
    r.write("/state", t, {"t": t})
    time.sleep(0.005)
"""


@pytest.mark.realtime
def test_sigkill_loses_at_most_about_a_second(tmp_path: Path) -> None:
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(p)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "started"
        t_start = time.monotonic()
        time.sleep(2.0)
        os.kill(proc.pid, signal.SIGKILL)
        lived = time.monotonic() - t_start
    finally:
        proc.kill()
        proc.wait(10)
    msgs = list(read_log(p))
    assert msgs, "nothing readable after the kill"
    last_t = msgs[-1].data["t"]
    assert last_t > lived - 1.0, (last_t, lived)
