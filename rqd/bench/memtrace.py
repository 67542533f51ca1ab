"""Where a long-running rqd process's Python memory goes: ``python -m rqd.bench.memtrace
OUT.json EVERY_S -- rqd-args...`` runs ``rqd rqd-args...`` (e.g. ``run --config ...``) under
tracemalloc and every ``EVERY_S`` seconds writes OUT.json: the traced total and the 25 source
lines whose live allocations grew most since the first snapshot (size, count, the growth).

A diagnostic, not a benchmark: tracing slows every allocation and each snapshot holds the
interpreter for a moment, so the loop's timing under it means nothing. ``python -m
rqd.bench.soak --trace`` runs the soak's daemon this way."""

from __future__ import annotations

import json
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

TOP = 25
FRAMES = 4


def _diff(first: tracemalloc.Snapshot, now: tracemalloc.Snapshot) -> list[dict[str, Any]]:
    out = []
    for st in now.compare_to(first, "lineno")[:TOP]:
        fr = st.traceback[0]
        out.append({"where": f"{fr.filename}:{fr.lineno}", "size_kib": st.size / 1024,
                    "growth_kib": st.size_diff / 1024, "count": st.count,
                    "count_growth": st.count_diff})
    return out


def _watch(out: Path, every: float, stop: threading.Event) -> None:
    first: tracemalloc.Snapshot | None = None
    t0 = time.monotonic()
    while not stop.wait(every):
        snap = tracemalloc.take_snapshot().filter_traces(
            (tracemalloc.Filter(False, tracemalloc.__file__),))
        if first is None:
            first = snap
        cur, peak = tracemalloc.get_traced_memory()
        doc = {"t_s": time.monotonic() - t0, "traced_mib": cur / 2**20,
               "peak_mib": peak / 2**20, "top_growth": _diff(first, snap)}
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(out)


def main(argv: list[str] | None = None) -> int:
    """``OUT.json EVERY_S -- rqd-args...``."""
    a = sys.argv[1:] if argv is None else argv
    if len(a) < 4 or a[2] != "--":
        print("usage: python -m rqd.bench.memtrace OUT.json EVERY_S -- rqd-args...",
              file=sys.stderr)
        return 2
    out, every = Path(a[0]), float(a[1])
    tracemalloc.start(FRAMES)
    stop = threading.Event()
    th = threading.Thread(target=_watch, args=(out, every, stop), name="memtrace", daemon=True)
    th.start()
    from rqd.cli import main as rqd_main
    try:
        return rqd_main(a[3:])
    finally:
        stop.set()


if __name__ == "__main__":
    sys.exit(main())
