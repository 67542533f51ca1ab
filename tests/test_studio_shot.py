"""rqd.sim.studio_shot: the parts that need no browser (the ranges its server answers, the
deep-link time, the titles it looks for), its server over loopback, and, when the app's npm
packages are installed (env RQD_STUDIO_APP), the whole run: Foxglove Studio opens a hybrid
mission's log in headless Chromium and rqd's layout loads in it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import pytest

from rqd.sim.studio_shot import (
    PACKAGES,
    byte_range,
    panel_titles,
    rfc3339,
    serve,
    shoot,
)

REPO = Path(__file__).resolve().parents[1]
STUDIO_LAYOUT = REPO / "configs" / "foxglove" / "rqd-studio.json"


def test_byte_ranges_as_http_asks_them() -> None:
    assert byte_range(None, 100) is None
    assert byte_range("bytes=0-9", 100) == (0, 9)
    assert byte_range("bytes=90-", 100) == (90, 99)
    assert byte_range("bytes=95-200", 100) == (95, 99)  # clipped to the file
    assert byte_range("bytes=-10", 100) == (90, 99)  # the last ten
    for bad in ("bytes=100-", "bytes=5-2", "bytes=-", "items=0-1", "bytes=a-b"):
        with pytest.raises(ValueError, match="Range"):
            byte_range(bad, 100)


def test_the_deep_link_time_is_rfc3339_utc_to_the_nanosecond() -> None:
    assert rfc3339(0) == "1970-01-01T00:00:00.000000000Z"
    assert rfc3339(12_600_000_001) == "1970-01-01T00:00:12.600000001Z"
    assert rfc3339(1_766_300_000_123_456_789) == "2025-12-21T06:53:20.123456789Z"


def test_the_titles_looked_for_are_the_layouts_toolbar_titles() -> None:
    assert panel_titles(STUDIO_LAYOUT) == ["vehicle", "tracking error [cm]", "theta [deg]",
                                           "battery [V] and loop lateness [ms]",
                                           "mode and failsafes"]


def test_the_server_answers_ranges_and_refuses_what_it_does_not_serve(tmp_path: Path) -> None:
    mods = tmp_path / "node_modules"
    bundle = mods / "@foxglove/studio-base/assets"
    bundle.mkdir(parents=True)
    (bundle / "index.js").write_text("// the app\n")
    (tmp_path / "secret.txt").write_text("not served")
    log = tmp_path / "log.mcap"
    log.write_bytes(bytes(range(256)) * 4)
    server = serve(mods, log)
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    base = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        req = urllib.request.Request(f"{base}/log.mcap", headers={"Range": "bytes=10-19"})
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.status == 206 and r.headers["Content-Range"] == "bytes 10-19/1024"
            assert r.read() == bytes(range(10, 20))
        with urllib.request.urlopen(f"{base}/log.mcap", timeout=10) as r:
            assert r.status == 200 and len(r.read()) == 1024
        with urllib.request.urlopen(f"{base}/studio/index.js", timeout=10) as r:
            assert r.read() == b"// the app\n" and r.headers["Content-Type"] == "text/javascript"
        with urllib.request.urlopen(f"{base}/?ds=remote-file", timeout=10) as r:
            assert b"studio/index.js" in r.read()  # the host page
        for path, code in (("/studio/../../../secret.txt", 404), ("/nothing", 404)):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(f"{base}{path}", timeout=10)
            assert e.value.code == code
        req = urllib.request.Request(f"{base}/log.mcap", headers={"Range": "bytes=2000-"})
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=10)
        assert e.value.code == 416
    finally:
        server.shutdown()
        server.server_close()
        th.join(5)


def _app() -> Path | None:
    app = os.environ.get("RQD_STUDIO_APP")
    if not app:
        return None
    mods = Path(app) / "node_modules"
    ok = all((mods / p.rsplit("@", 1)[0]).is_dir() for p in PACKAGES)
    return Path(app) if ok else None


@pytest.mark.studio
@pytest.mark.slow
@pytest.mark.skipif(_app() is None, reason="RQD_STUDIO_APP unset or without the npm packages "
                    "of rqd.sim.studio_shot (python -m rqd.sim.studio_shot installs them)")
@pytest.mark.skipif(shutil.which("node") is None or not Path(
    os.environ.get("RQD_CHROMIUM", "/usr/bin/chromium")).exists(),
    reason="needs node and Debian's chromium")
def test_foxglove_studio_loads_the_layout_on_a_hybrid_mission(tmp_path: Path) -> None:
    app = _app()
    assert app is not None
    subprocess.run([sys.executable, "-m", "rqd", "sim", "--fast", "--scenario", "hybrid",
                    "--quiet", "--out", str(tmp_path / "run")], check=True, timeout=300,
                   capture_output=True)
    out = tmp_path / "view.png"
    report = shoot(tmp_path / "run" / "log.mcap", out, 12.6, STUDIO_LAYOUT, app)
    assert report["ok"] and not report["missing"] and not report["errors"], report
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(STUDIO_LAYOUT.read_text())["configById"]  # what was imported
