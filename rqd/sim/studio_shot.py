"""Open a flight log in Foxglove Studio with rqd's layout, headless, and take a screenshot:
the picture in the README (``configs/foxglove/view.png``) and a check that the layout loads.

    python -m rqd.sim.studio_shot out/sim/hybrid/log.mcap configs/foxglove/view.png [T]

The app is Foxglove Studio 1.48.0, the last open-source release (MPL-2.0; Lichtblick is its
fork and reads the same layout format), whose npm package ``@foxglove/studio-base`` carries
the app's web bundle. It, React 17 and ``playwright-core`` are installed with npm into
``--app`` (default ``out/studio-app``, outside the repo's tracked files), the first time only.
A small host page (``studio_host/index.html``) mounts the app with in-memory settings and
layout storage and opens the log as a *remote file* served here on 127.0.0.1 (HTTP with
ranges), plays it from up to 13 s before ``T`` [s after the log's start] until the playback
bar passes ``T`` and pauses (so the event log fills as it would live); Debian's ``chromium``
(apt) renders it (software WebGL). ``studio_host/shot.cjs`` imports ``configs/foxglove/rqd-studio.json``
through the app's own *Import layout* button, waits until every panel's title is on screen,
and saves the screenshot. Exit status 0 only if the layout loaded and the page raised no
error. Needs node/npm and chromium; not run in CI (about 40 MB of npm packages).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
from datetime import UTC, datetime
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from mcap.reader import make_reader

HOST = Path(__file__).resolve().parent / "studio_host"
REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("@foxglove/studio-base@1.48.0", "react@17.0.2", "react-dom@17.0.2",
            "playwright-core@1.66.1")
NPM_DEADLINE_S = 600.0
SHOT_DEADLINE_S = 600.0
PLAY_S = 13.0
"""Seconds of the log played up to the screenshot's time, so the event log holds what came in."""


class StudioError(RuntimeError):
    """The app could not be installed, served or driven, or the layout did not load."""


def ensure_app(app: Path) -> Path:
    """Install the app's npm packages into ``app`` unless there; returns its node_modules."""
    mods = app / "node_modules"
    if all((mods / p.rsplit("@", 1)[0]).is_dir() for p in PACKAGES):
        return mods
    npm = shutil.which("npm")
    if npm is None:
        raise StudioError("npm not found: install Node.js and npm")
    app.mkdir(parents=True, exist_ok=True)
    if not (app / "package.json").exists():
        (app / "package.json").write_text('{"name": "rqd-studio-app", "private": true}\n')
    try:
        subprocess.run([npm, "install", "--no-audit", "--no-fund", "--prefix", str(app),
                        *PACKAGES], check=True, timeout=NPM_DEADLINE_S)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as e:
        raise StudioError(f"npm install {' '.join(PACKAGES)} failed: {e}") from e
    return mods


def routes(mods: Path, log: Path) -> dict[str, Path]:
    """URL path -> file for the fixed files; ``/studio/<name>`` serves the app's bundle."""
    return {"/": HOST / "index.html", "/react.js": mods / "react/umd/react.production.min.js",
            "/react-dom.js": mods / "react-dom/umd/react-dom.production.min.js",
            "/log.mcap": log}


def byte_range(header: str | None, size: int) -> tuple[int, int] | None:
    """The inclusive byte range [start, end] a ``Range: bytes=a-b`` header asks of a file of
    ``size`` bytes, or None for the whole file; ValueError if unsatisfiable or malformed."""
    if header is None:
        return None
    m = re.fullmatch(r"bytes=(\d*)-(\d*)", header.strip())
    if m is None or m.group(1) == m.group(2) == "":
        raise ValueError(f"bad Range header {header!r}")
    if m.group(1) == "":  # the last n bytes
        n = int(m.group(2))
        start, end = max(size - n, 0), size - 1
    else:
        start = int(m.group(1))
        end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
    if start > end or start >= size:
        raise ValueError(f"Range {header!r} outside a file of {size} bytes")
    return start, end


def serve(mods: Path, log: Path) -> ThreadingHTTPServer:
    """An HTTP server on 127.0.0.1 (a free port) for the host page, the app and the log."""
    fixed = routes(mods, log)
    bundle = (mods / "@foxglove/studio-base/assets").resolve()
    types = {".js": "text/javascript", ".html": "text/html", ".wasm": "application/wasm",
             ".png": "image/png", ".ttf": "font/ttf", ".mcap": "application/octet-stream"}

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            self.send(head=False)

        def do_HEAD(self) -> None:
            self.send(head=True)

        def send(self, head: bool) -> None:
            url = self.path.split("?", 1)[0]
            path = fixed.get(url)
            if path is None and url.startswith("/studio/"):
                cand = (bundle / url.removeprefix("/studio/")).resolve()
                path = cand if cand.is_relative_to(bundle) else None
            if path is None or not path.is_file():
                self.send_error(HTTPStatus.NOT_FOUND)
                return
            size = path.stat().st_size
            try:
                rng = byte_range(self.headers.get("Range"), size)
            except ValueError:
                self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                self.send_header("Content-Range", f"bytes */{size}")
                self.end_headers()
                return
            start, end = rng if rng is not None else (0, size - 1)
            self.send_response(HTTPStatus.PARTIAL_CONTENT if rng else HTTPStatus.OK)
            if rng is not None:
                self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
            self.send_header("Content-Type", types.get(path.suffix, "application/octet-stream"))
            self.send_header("Content-Length", str(end - start + 1))
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Access-Control-Allow-Origin", "*")
            self.end_headers()
            if head:
                return
            with open(path, "rb") as f:
                f.seek(start)
                self.wfile.write(f.read(end - start + 1))

    return ThreadingHTTPServer(("127.0.0.1", 0), Handler)


def log_start(log: Path) -> int:
    """The log's first message time [ns since the epoch]."""
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise StudioError(f"{log}: an MCAP file with a summary is needed")
    return summary.statistics.message_start_time


def rfc3339(t_ns: int) -> str:
    """``t_ns`` [ns since the epoch] as Studio's ``time=`` deep-link parameter (UTC)."""
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return datetime.fromtimestamp(sec, UTC).strftime("%Y-%m-%dT%H:%M:%S") + f".{nsec:09d}Z"


def panel_titles(layout: Path) -> list[str]:
    """The titles a Studio layout's panels show in their toolbars, in its file's order (the
    log panel, ``RosOut``, has a search bar in its toolbar instead of a title)."""
    data = json.loads(layout.read_text())
    return [str(c["foxglovePanelTitle"]) for pid, c in data["configById"].items()
            if "foxglovePanelTitle" in c and not pid.startswith("RosOut!")]


def shoot(log: Path, out: Path, t: float, layout: Path, app: Path) -> dict[str, object]:
    """Open ``log`` at ``t`` [s] after its start in Studio, import ``layout``, save the
    screenshot to ``out``; returns the driver's report. Raises StudioError if it failed."""
    node = shutil.which("node")
    if node is None:
        raise StudioError("node not found: install Node.js")
    mods = ensure_app(app)
    titles = panel_titles(layout)
    server = serve(mods, log.resolve())
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}"
        t0 = log_start(log)
        lead = min(t, PLAY_S)  # open the log this long before t and play up to t
        when = rfc3339(t0 + round((t - lead) * 1e9))
        until = f"{(t0 / 1e9 + t) % 86400.0:.3f}" if lead > 0 else ""  # as the bar shows it
        url = f"{base}/?ds=remote-file&ds.url={base}/log.mcap&time={when}"
        out.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "NODE_PATH": str(mods)}
        try:
            proc = subprocess.run([node, str(HOST / "shot.cjs"), url, str(layout), str(out),
                                   json.dumps(titles), until], env=env,
                                  capture_output=True, text=True, timeout=SHOT_DEADLINE_S)
        except subprocess.TimeoutExpired as e:
            raise StudioError(f"the browser did not finish within {SHOT_DEADLINE_S} s") from e
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5.0)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise StudioError(f"driver said nothing (exit {proc.returncode}): {proc.stderr[-2000:]}")
    report: dict[str, object] = json.loads(lines[-1])
    if not report.get("ok"):
        raise StudioError(f"the layout did not load cleanly: {report}")
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rqd.sim.studio_shot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path, help="a flight log (log.mcap)")
    ap.add_argument("out", type=Path, help="the screenshot (PNG)")
    ap.add_argument("t", type=float, nargs="?", default=12.6,
                    help="seconds after the log's start (default 12.6: rolling the circle)")
    ap.add_argument("--layout", type=Path,
                    default=REPO / "configs" / "foxglove" / "rqd-studio.json")
    ap.add_argument("--app", type=Path, default=REPO / "out" / "studio-app",
                    help="where the npm packages go (default out/studio-app)")
    a = ap.parse_args(argv)
    try:
        report = shoot(a.log, a.out, a.t, a.layout, a.app)
    except StudioError as e:
        print(f"studio_shot: {e}", file=sys.stderr)
        return 1
    print(f"{a.out}: layout {a.layout.name} loaded, panels {report['titles']}, "
          f"at {report.get('time')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
