"""A real browser: ``forcetrace demo`` serves Rerun's web viewer (loopback only) for its
real-time run; Debian's headless Chromium (driven by playwright-core) opens it while the run
goes on. The run must complete (exit 0, at the wall clock's pace) and the screenshots must be
live views of it: the part drawn in the 3-D view and the plots drawn with data (Rerun's
welcome page or an error page has neither), no error toast, and no broken data stream in the
page's own reports. `make test` installs chromium (apt) and playwright-core (npm)."""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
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


def _rgb(shot: Path) -> np.ndarray:
    """A screenshot as (height, width, 3) ints."""
    from PIL import Image

    return np.asarray(Image.open(shot).convert("RGB")).astype(int)


def _pixels(shot: Path) -> tuple[int, dict[str, int]]:
    """(px of the part's beige in the 3-D view, px of each plot series' colour: f_n blue once
    in contact, mu purple, latency orange)."""
    img = _rgb(shot)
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


TOAST_MIN_PX = 8000  # px of a notification's grey in the top-right corner (a toast: ~28,000)


def error_toast_px(shot: Path) -> int:
    """Px of Rerun's notification grey (224, 223, 223) in the page's top-right corner, where
    its toasts ("Data source failed: ...") show; ~400 without one."""
    img = _rgb(shot)
    h, w, _ = img.shape
    corner = img[: h // 7, int(w * 0.7) :]
    return int((np.abs(corner - np.array((224, 223, 223))).sum(axis=2) < 12).sum())


def behind_note_px(shot: Path) -> int:
    """Px of dark text where Rerun's top bar says how far the page is behind its data
    ("24.4 s latency", right of its "Software rasterizer" note); 0 once it has caught up."""
    img = _rgb(shot)
    return int((img[8:28, 200:300].sum(axis=2) < 600).sum())


def live_view_problems(shot: Path) -> list[str]:
    """What a screenshot lacks of a live view: the part (shaded beige) in the 3-D view, and
    at least two plot series drawn in their colours (f_n blue once in contact, mu purple,
    latency orange); and what it must not show: an error toast."""
    part, series = _pixels(shot)
    problems = []
    toast = error_toast_px(shot)
    if toast >= TOAST_MIN_PX:
        problems.append(f"an error toast in the top-right corner ({toast} px of its grey)")
    if part < 3000:
        problems.append(f"no part in the 3-D view ({part} px of its colour)")
    drawn = [name for name, px in series.items() if px >= SERIES_MIN_PX]
    if len(drawn) < 2:
        problems.append(f"plots without data: {series} px of each series' colour")
    return problems


def test_live_view_problems_tells_a_welcome_page_from_a_live_view(tmp_path: Path) -> None:
    """The check itself: a page of the viewer's background with text and a blue button (as
    Rerun's welcome page) fails; one with the part and two series passes, and fails again
    with an error toast in its corner."""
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
    assert behind_note_px(tmp_path / "contact.png") == 0  # caught up: no note
    live[12:24, 210:260:3] = (90, 90, 90)  # "24.4 s latency": the page behind its data
    Image.fromarray(live).save(tmp_path / "behind.png")
    assert behind_note_px(tmp_path / "behind.png") > 50
    live[30:110, 1050:1390] = (224, 223, 223)  # "Data source failed: ..." as Rerun shows it
    live[45:55, 1065:1075] = (220, 40, 40)
    Image.fromarray(live).save(tmp_path / "toast.png")
    assert [p for p in live_view_problems(tmp_path / "toast.png") if "toast" in p]


# what the page reports of a broken stream: a failed request for the viewer's data, or the
# viewer's own error (fonts and the examples' manifest on the internet fail here and are not)
STREAM_FAILED = re.compile(r"ReadMessages|Data source failed")


@pytest.mark.skipif(
    not CHROMIUM.exists() or not (BROWSER_DIR / "node_modules" / "playwright-core").exists()
    or shutil.which("node") is None,
    reason="needs Debian's chromium and playwright-core (make test installs both)",
)  # fmt: skip
def test_the_demos_web_viewer_shows_the_live_run_and_keeps_it_after(tmp_path: Path) -> None:
    """``forcetrace demo`` as a user runs it, its printed page opened in the browser while
    the trace goes on: the run completes at the wall clock's pace (exit 0); after the run
    the page catches up and shows the whole of it, the trace with the contact force drawn,
    and no error toast (the viewer is the demo's, up until Ctrl-C); the page never reports
    its data stream broken."""
    ns = f"ft-br/{uuid.uuid4().hex}"
    zport, gport, wport = free_ports(3)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    auth = str(Secrets.create(tmp_path / "secrets").directory)
    out = tmp_path / "run"
    demo = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "demo", "--out", str(out), "--namespace", ns,
         "--no-report", "--listen", f"tcp/127.0.0.1:{zport}", "--auth", auth,
         "--grpc-port", str(gport), "--web-port", str(wport), "--linger", "120",
         # a slow trace (~25 s), so the run goes on while the page loads and catches up
         "--set", "path.speed=0.005"],
        cwd=ROOT, env={k: v for k, v in env.items() if k != "DISPLAY"},
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    said: list[str] = []
    assert demo.stdout is not None
    threading.Thread(target=lambda: [lines.put(x) for x in demo.stdout], daemon=True).start()  # type: ignore[union-attr]

    def read_until(pattern: str, timeout_s: float) -> re.Match[str] | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                said.append(lines.get(timeout=0.2))
            except queue.Empty:
                if demo.poll() is not None and lines.empty():
                    return None
                continue
            found = re.search(pattern, said[-1])
            if found:
                return found
        return None

    shot = tmp_path / "viewer.png"
    page_errors: list[str] = []
    node_err = ""
    try:
        t0 = time.monotonic()
        found = read_until(r"live dashboard: (http://\S+) \(web viewer\)", 60)
        assert found, "".join(said)[-3000:]
        url = found.group(1)  # the one the demo prints, as a user opens it
        assert url.startswith(f"http://127.0.0.1:{wport}/?url="), url
        time.sleep(max(6.0 - (time.monotonic() - t0), 0.0))  # the run is under way
        # the viewer and its relay listen on loopback only
        for port in (gport, wport):
            addrs = listening_addresses(port)
            assert addrs and addrs <= {"0100007F", "00000000000000000000000001000000"}, (
                port, addrs,
            )  # fmt: skip
        # the software-rendered viewer replays what it missed, and on two CPUs busy with
        # the loop it falls behind the run (by ~25-30 s on a 2-vCPU VM) and catches up after
        # (within ~20 s): shots every 6 s from 5 s after the page started on, until one
        # taken after the run ended (the demo says its viewer keeps the run) is a live view
        # of the whole trace, the page no longer behind
        n_shots = 20
        cmd = ["node", "screenshot.js", url, str(shot), "5000", str(n_shots), "6000"]
        node = subprocess.Popen(
            cmd, cwd=BROWSER_DIR, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        shots: list[Path] = []
        during = 0  # shots taken while the run went on
        # the first shot after the run's end with the trace drawn, the page caught up
        final: Path | None = None
        try:
            assert node.stdout is not None
            for line in node.stdout:  # "shot I" once screenshot I is written
                if line.startswith(("requestfailed ", "console-error ", "pageerror ")):
                    page_errors.append(line.strip())
                    continue
                if not line.startswith("shot "):
                    continue
                read_until(r"$^", 0.05)  # what the demo has said since
                ended = any("the web viewer keeps the run" in x for x in said)
                s = tmp_path / f"viewer-{int(line.split()[1])}.png"
                shots.append(s)
                during += not ended
                live = not live_view_problems(s) and shows_contact(s)
                if ended and live and behind_note_px(s) == 0:
                    final = s
                    break
        finally:
            if node.poll() is None:
                node.terminate()
            _, node_err = node.communicate(timeout=60)
        (BROWSER_DIR / "last_page_errors.txt").write_text("".join(e + "\n" for e in page_errors))
        assert shots, f"the browser took no screenshot: {node_err[-2000:]}"
        shot = final or shots[-1]
        shutil.copy(shot, BROWSER_DIR / "last_screenshot.png")  # the one to look at
        demo.send_signal(signal.SIGINT)  # the user closes the viewer
        demo.wait(timeout=60)
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            try:
                demo.wait(timeout=30)
            except subprocess.TimeoutExpired:
                demo.kill()
                demo.wait()
    read_until(r"$^", 0.5)  # what is left of its output
    assert demo.stderr is not None
    err = demo.stderr.read()
    assert demo.returncode == 0, "".join(said)[-2000:] + err[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["realtime_factor"] >= 0.95, m
    broken = [e for e in page_errors if STREAM_FAILED.search(e)]
    assert not broken, f"the page's data stream broke: {broken}"
    problems = live_view_problems(shot)
    assert final is not None, (
        f"{len(shots)} shots ({during} during the run), none after it a live view of the whole "
        f"trace: {problems or 'no contact force drawn' if not shows_contact(shot) else 'behind'} "
        f"(screenshot: tests/browser/last_screenshot.png; the browser: {node_err[-500:]})"
    )
