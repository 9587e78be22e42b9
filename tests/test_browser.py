"""A real browser: the dashboard serves Rerun's web viewer (loopback only) during a real-time
run; Debian's headless Chromium (driven by playwright-core) opens it while the run goes on.
The run must complete (exit 0, at the wall clock's pace) and the screenshot must be a live
view of it: the part drawn in the 3-D view and the plots drawn with data (Rerun's welcome
page or an error page has neither). `make test` installs chromium (apt) and playwright-core
(npm)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.security import Secrets
from common.transport import free_ports
from tests.test_integration import ROOT

pytestmark = [pytest.mark.integration, pytest.mark.realtime]
BROWSER_DIR = ROOT / "tests" / "browser"
CHROMIUM = Path("/usr/bin/chromium")


def listening_addresses(port: int) -> set[str]:
    """The local addresses a TCP port listens on (from /proc/net/tcp and tcp6)."""
    out = set()
    for name in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:  # LISTEN
                out.add(addr)
    return out


SERIES_MIN_PX = 80  # px of a series' colour for it to count as drawn


def _pixels(shot: Path) -> tuple[int, dict[str, int]]:
    """(px of the part's beige in the 3-D view, px of each plot series' colour: f_n blue once
    in contact, mu purple, latency orange)."""
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    h, w, _ = img.shape
    left = img[h // 10 : 9 * h // 10, : int(w * 0.58)]
    right = img[h // 10 : 9 * h // 10, int(w * 0.62) :]

    def near(part: np.ndarray, rgb: tuple[int, int, int], tol: int) -> int:
        return int((np.abs(part - np.array(rgb)).sum(axis=2) < tol).sum())

    series = {
        "f_n": near(right, (30, 120, 220), 60),
        "mu_hat": near(right, (150, 70, 200), 60),
        "latency": near(right, (200, 130, 60), 60),
    }
    return near(left, (184, 184, 152), 60), series


def shows_contact(shot: Path) -> bool:
    """The screenshot shows the trace streamed live: the measured normal force drawn."""
    return _pixels(shot)[1]["f_n"] >= SERIES_MIN_PX


def live_view_problems(shot: Path) -> list[str]:
    """What a screenshot lacks of a live view: the part (shaded beige) in the 3-D view, and
    at least two plot series drawn in their colours (f_n blue once in contact, mu purple,
    latency orange)."""
    part, series = _pixels(shot)
    problems = []
    if part < 3000:
        problems.append(f"no part in the 3-D view ({part} px of its colour)")
    drawn = [name for name, px in series.items() if px >= SERIES_MIN_PX]
    if len(drawn) < 2:
        problems.append(f"plots without data: {series} px of each series' colour")
    return problems


def test_live_view_problems_tells_a_welcome_page_from_a_live_view(tmp_path: Path) -> None:
    """The check itself: a page of the viewer's background with text and a blue button (as
    Rerun's welcome page) fails; one with the part and two series passes."""
    from PIL import Image

    page = np.full((900, 1400, 3), 248, dtype=np.uint8)
    page[60:80, 10:190] = (40, 110, 230)  # the sources panel's selection
    page[120:160, 380:930] = 20  # a headline
    Image.fromarray(page).save(tmp_path / "welcome.png")
    assert len(live_view_problems(tmp_path / "welcome.png")) == 2
    assert not shows_contact(tmp_path / "welcome.png")
    live = page.copy()
    live[450:560, 300:520] = (184, 184, 152)
    for y, rgb in ((600, (150, 70, 200)), (760, (200, 130, 60))):
        live[y : y + 3, 900:1350] = rgb
    Image.fromarray(live).save(tmp_path / "live.png")
    assert live_view_problems(tmp_path / "live.png") == []
    assert not shows_contact(tmp_path / "live.png")  # the approach: no contact force yet
    live[300:303, 900:1350] = (30, 120, 220)
    Image.fromarray(live).save(tmp_path / "contact.png")
    assert shows_contact(tmp_path / "contact.png")


@pytest.mark.skipif(
    not CHROMIUM.exists() or not (BROWSER_DIR / "node_modules" / "playwright-core").exists()
    or shutil.which("node") is None,
    reason="needs Debian's chromium and playwright-core (make test installs both)",
)  # fmt: skip
def test_web_viewer_shows_the_live_run_and_the_run_keeps_its_clock(tmp_path: Path) -> None:
    ns = f"ft-br/{uuid.uuid4().hex}"
    zport, gport, wport = free_ports(3)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    auth = str(Secrets.create(tmp_path / "secrets").directory)
    out = tmp_path / "run"
    run = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "dome_real", "--out", str(out),
         "--namespace", ns, "--no-report", "--no-dashboard", "--listen", f"tcp/127.0.0.1:{zport}",
         "--auth", auth,
         # as the demo: real time; a slow trace (~25 s), so the run goes on while the page
         # loads and the viewer catches up
         "--set", "mode=realtime", "--set", "path.speed=0.005"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    dash_log = tmp_path / "dashboard.log"
    dash = subprocess.Popen(
        [sys.executable, "-m", "dashboards", "--namespace", ns, "--scenario", "dome_real",
         "--serve", "--grpc-port", str(gport), "--web-port", str(wport),
         "--connect", f"tcp/127.0.0.1:{zport}", "--log-level", "INFO", "--auth", auth],
        cwd=ROOT, env=env, stderr=dash_log.open("w"),
    )  # fmt: skip
    shot = tmp_path / "viewer.png"
    try:
        t0 = time.monotonic()
        url = ""  # the one the dashboard prints, as a user opens it
        while not url and time.monotonic() - t0 < 60 and dash.poll() is None:
            time.sleep(0.2)
            found = re.search(r"web viewer: (http://\S+)", dash_log.read_text())
            url = found.group(1) if found else ""
        assert url, dash_log.read_text()[-3000:]
        assert url.startswith(f"http://127.0.0.1:{wport}/?url="), url
        time.sleep(max(6.0 - (time.monotonic() - t0), 0.0))  # the run is under way
        # the viewer and its proxy listen on loopback only
        for port in (gport, wport):
            addrs = listening_addresses(port)
            assert addrs and addrs <= {"0100007F", "00000000000000000000000001000000"}, (
                port, addrs,
            )  # fmt: skip
        # the software-rendered viewer replays what it missed before it follows the run:
        # shots every 8 s from 15 s on, and the first live one is the view the user sees;
        # the browser stops at the first live shot of the trace itself (the contact force)
        n_shots = 6
        cmd = ["node", "screenshot.js", url, str(shot), "15000", str(n_shots), "8000"]
        node = subprocess.Popen(
            cmd, cwd=BROWSER_DIR, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        shots: list[Path] = []
        live: list[Path] = []
        contact: list[Path] = []
        try:
            assert node.stdout is not None
            for line in node.stdout:  # "shot I" once screenshot I is written
                if not line.startswith("shot "):
                    continue
                s = tmp_path / f"viewer-{int(line.split()[1])}.png"
                shots.append(s)
                if not live_view_problems(s):
                    live.append(s)
                    if shows_contact(s):
                        contact.append(s)
                        break
        finally:
            if node.poll() is None:
                node.terminate()
            _, node_err = node.communicate(timeout=60)
        assert shots, f"the browser took no screenshot: {node_err[-2000:]}"
        if not contact:  # every shot taken: the browser itself must have worked
            assert node.returncode == 0 and len(shots) == n_shots, node_err[-2000:]
        shot = live[0] if live else shots[-1]
        # the one to look at: the last that shows the trace itself (the approach shows none)
        shutil.copy(
            contact[-1] if contact else shot, ROOT / "tests" / "browser" / "last_screenshot.png"
        )
        stdout, stderr = run.communicate(timeout=180)  # the trace ends by itself
    finally:
        dash.send_signal(signal.SIGTERM)
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
            run.wait(timeout=30)
        dash.wait(timeout=30)
    assert run.returncode == 0, stdout[-2000:] + stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["realtime_factor"] >= 0.95, m
    problems = live_view_problems(shot)
    assert not problems, f"{problems} (screenshot: tests/browser/last_screenshot.png)"
    assert contact, "no screenshot shows the contact force streamed live (tests/browser/)"
