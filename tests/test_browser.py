"""A real browser: the dashboard serves Rerun's web viewer during a real run; Debian's headless
Chromium (driven by playwright-core) opens it, and the screenshot must show the 3-D view and
the plots drawn. `make test` installs chromium (apt) and playwright-core (npm)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest

from common.security import Secrets
from common.transport import free_port
from tests.test_integration import ROOT

pytestmark = pytest.mark.integration
BROWSER_DIR = ROOT / "tests" / "browser"
CHROMIUM = Path("/usr/bin/chromium")


@pytest.mark.skipif(
    not CHROMIUM.exists() or not (BROWSER_DIR / "node_modules" / "playwright-core").exists()
    or shutil.which("node") is None,
    reason="needs Debian's chromium and playwright-core (make test installs both)",
)  # fmt: skip
def test_web_viewer_shows_the_live_run(tmp_path: Path) -> None:
    from PIL import Image

    ns = f"ft-br/{uuid.uuid4().hex}"
    zport, gport, wport = free_port(), free_port(), free_port()
    env = dict(os.environ, RERUN_ANALYTICS="0")
    auth = str(Secrets.create(tmp_path / "secrets").directory)
    run = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "plate_line", "--out", str(tmp_path / "run"),
         "--namespace", ns, "--no-report", "--no-dashboard", "--listen", f"tcp/127.0.0.1:{zport}",
         "--auth", auth,
         # as the demo: real time (no polling receivers: the browser needs the CPU), ~60 s
         # of trace, so the run is still going when the page has loaded
         "--set", "mode=realtime", "--set", "path.speed=0.002"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    dash = subprocess.Popen(
        [sys.executable, "-m", "dashboards", "--namespace", ns, "--scenario", "plate_line",
         "--serve", "--grpc-port", str(gport), "--web-port", str(wport),
         "--connect", f"tcp/127.0.0.1:{zport}", "--log-level", "WARNING", "--auth", auth],
        cwd=ROOT, env=env,
    )  # fmt: skip
    shot = tmp_path / "viewer.png"
    try:
        time.sleep(8.0)  # the run is under way and the viewer is served
        url = f"http://127.0.0.1:{wport}/?url=" + quote(
            f"rerun+http://127.0.0.1:{gport}/proxy", safe=""
        )
        res = subprocess.run(["node", "screenshot.js", url, str(shot), "15000"], cwd=BROWSER_DIR,
                             capture_output=True, text=True, timeout=180)  # fmt: skip
        assert res.returncode == 0, res.stderr
    finally:
        dash.send_signal(signal.SIGTERM)
        run.send_signal(signal.SIGINT)
        run.wait(timeout=30)
        dash.wait(timeout=30)
    img = np.asarray(Image.open(shot).convert("RGB")).astype(float)
    shutil.copy(shot, ROOT / "tests" / "browser" / "last_screenshot.png")
    h, w, _ = img.shape
    assert img.std() > 10, "blank page"
    left = img[h // 6 : 5 * h // 6, : int(w * 0.55)]  # the 3-D view
    right = img[h // 6 : 5 * h // 6, int(w * 0.62) :]  # the time series
    for name, part in (("3-D view", left), ("plots", right)):
        colours = len(np.unique((part // 8).reshape(-1, 3), axis=0))
        assert part.std() > 5 and colours > 40, f"{name} looks empty ({colours} colours)"
