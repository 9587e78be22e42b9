"""Dashboard and report: the recording read back with Rerun's own tools, late start and death
of the dashboard, and the report's plots against the samples."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common.runfolder import point_to_polyline, read_samples_csv
from common.security import Secrets
from common.transport import free_port, free_ports
from tests.test_integration import ROOT, _procs_with, cli, command_lines

pytestmark = pytest.mark.integration
RERUN = Path(sys.executable).parent / "rerun"
SHORT = ["--set", "path.end=[-0.035, 0.0]"]
ENTITIES = [
    "/world/robot/link1", "/world/robot/link7", "/world/path", "/world/trace",
    "/world/normal/true", "/world/normal/estimated", "/world/force", "/world/workpiece",
    "/plots/path_error_mm", "/plots/force/f_n", "/plots/force/f_des",
    "/plots/normal_error_deg", "/plots/mu_hat", "/plots/latency_ms",
]  # fmt: skip


def rrd_rows(path: Path) -> Counter[str]:
    """Rows per entity path, from `rerun rrd print`."""
    env = dict(os.environ, RERUN_ANALYTICS="0")
    out = subprocess.run([str(RERUN), "rrd", "print", str(path)], capture_output=True, text=True,
                         env=env, timeout=120, check=True).stdout  # fmt: skip
    rows: Counter[str] = Counter()
    for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns", out):
        rows[m.group(2)] += int(m.group(1))
    return rows


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dash") / "run"
    res = cli(
        "run", "plate_line", "--out", str(out), "--namespace", f"ft-d/{uuid.uuid4().hex}", *SHORT
    )
    assert res.returncode == 0, res.stderr
    return out


def test_recording_holds_every_entity_with_consistent_counts(short_run: Path) -> None:
    rows = rrd_rows(short_run / "recording.rrd")
    dash_log = (short_run / "logs" / "dashboard.log").read_text()[-2000:]
    for entity in ENTITIES:
        assert rows[entity] > 0, (entity, sorted(rows), dash_log)
    m = json.loads((short_run / "metrics.json").read_text())
    ticks = m["total_ticks"]  # the samples' ticks, up to the terminal phase
    simulated = json.loads((short_run / "records" / "robot_sim.json").read_text())["ticks"]
    assert ticks <= simulated <= ticks + 1500  # the robot ticks on until the run is stopped
    # robot transforms every 20th tick of the whole run: the robot's first tick waits for
    # the dashboard (2 % for states its ring buffer drops on a loaded machine)
    assert 0.98 * ticks / 20 <= rows["/world/robot/link1"] <= simulated / 20 + 2, dash_log
    cols = read_samples_csv(short_run / "samples.csv")
    step = round(m["control_period_s"] / 0.001)  # servo ticks per sample row
    contact = int(cols["in_contact"].sum()) * step
    assert 0.98 * contact / 20 <= rows["/plots/path_error_mm"] <= contact / 20 + 2, dash_log


def test_report_pngs_show_the_samples(short_run: Path) -> None:
    from dashboards.report import Run, errors_figure

    plots = short_run / "plots"
    for name in ("path_normals.png", "errors.png", "normal_error.png", "mu.png"):
        assert (plots / name).stat().st_size > 10_000
    assert "![errors](plots/errors.png)" in (short_run / "report.md").read_text()
    run = Run(short_run)
    fig = errors_figure([run])
    plotted = fig.axes[0].lines[0].get_ydata()
    cols = read_samples_csv(short_run / "samples.csv")
    trace = cols["phase"] == "trace"
    pts = np.stack([cols["x_cnt"], cols["y_cnt"], cols["z_cnt"]], axis=1)[trace]
    expected = point_to_polyline(pts, np.load(short_run / "path.npz")["points"]) * 1e3
    assert np.allclose(plotted, expected, equal_nan=True)
    force = fig.axes[1].lines[0].get_ydata()
    assert np.array_equal(force, cols["f_n_true"][trace])


def test_dashboard_death_leaves_the_run_intact(tmp_path: Path) -> None:
    ns = f"ft-dk/{uuid.uuid4().hex}"
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "plate_line", "--out", str(out),
         "--namespace", ns, "--no-report", "--set", "path.speed=0.005"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    dash = _dashboard_pids(ns)
    # well into the run (~24 s of trace: 4 s of wall time at the 6x of a fast hour, plus
    # the start-up)
    time.sleep(4.0)
    assert proc.poll() is None, "the run ended before the dashboard was killed"
    os.kill(dash[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["no_contact_ticks"] == 0 and m["path_error_rms_mm"] < 0.15
    assert _procs_with(ns) == []


def test_a_dashboard_dead_before_it_runs_does_not_hold_the_robot(tmp_path: Path) -> None:
    """The robot side waits for the dashboard to run, not for one that died at its start."""
    ns = f"ft-dd/{uuid.uuid4().hex}"
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "plate_line", "--out", str(out),
         "--namespace", ns, "--no-report", *SHORT],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    dash = _dashboard_pids(ns, poll_s=0.005)
    os.kill(dash[0], signal.SIGKILL)  # still importing: it has not said it runs
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "the dashboard exited at its start" in err, err
    assert (out / "logs" / "robot_sim.log").exists()
    assert json.loads((out / "metrics.json").read_text())["no_contact_ticks"] == 0
    assert _procs_with(ns) == []


def test_dashboard_started_late_picks_up_path_and_state(tmp_path: Path) -> None:
    """A dashboard started while a run goes on gets the path from the planner's queryable and
    the states from then on (not the ones before it joined)."""
    from common.config import load_scenario

    ns = f"ft-dl/{uuid.uuid4().hex}"
    port = free_port()
    out = tmp_path / "run"
    auth = str(Secrets.create(tmp_path / "secrets").directory)  # the run's and the dashboard's
    proc = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "plate_line", "--out", str(out),
         "--namespace", ns, "--no-report", "--no-dashboard", "--listen",
         f"tcp/127.0.0.1:{port}", "--auth", auth,
         # a slow trace (~45 s of sim time, 10-20 s of wall time in lockstep): still going
         # when the dashboard, started late, is up
         "--set", "path.speed=0.004"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(6.0)  # the run is under way
    rrd = tmp_path / "late.rrd"
    dash_log = tmp_path / "dashboard.log"
    dash = subprocess.Popen(
        [sys.executable, "-m", "dashboards", "--namespace", ns, "--scenario", "plate_line",
         "--save", str(rrd), "--connect", f"tcp/127.0.0.1:{port}", "--log-level", "INFO",
         "--auth", auth],
        cwd=ROOT, stderr=dash_log.open("w"),
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and "dashboard: running" not in dash_log.read_text():
        time.sleep(0.1)
    assert proc.poll() is None, "the run ended before the late dashboard was up"
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    dash.send_signal(signal.SIGTERM)
    dash.wait(timeout=20)
    rows = rrd_rows(rrd)
    assert rows["/world/path"] == 1, rows  # from the planner's queryable
    assert rows["/world/robot/link1"] > 10, rows
    m = json.loads((out / "metrics.json").read_text())
    states = m["total_ticks"] / load_scenario(str(out / "scenario.toml")).run.control_ticks
    assert rows["/world/robot/link1"] < 0.9 * states, (rows, states)  # it missed the start


def _all_with(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker.encode() in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def _dashboard_pids(ns: str, poll_s: float = 0.1, timeout_s: float = 60.0) -> list[int]:
    """The run's dashboard processes (of namespace ``ns``) once one is there."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        dash = [
            p for p in _all_with(ns) if b"-m\0dashboards" in Path(f"/proc/{p}/cmdline").read_bytes()
        ]
        if dash:
            return dash
        time.sleep(poll_s)
    raise AssertionError(f"no dashboard of {ns} within {timeout_s:.0f} s")


def _wait_for_viewer_server(grpc_port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not _viewer_servers(grpc_port):
        time.sleep(0.1)
    assert _viewer_servers(grpc_port), "the viewer's server never started"


def _viewer_servers(grpc_port: int) -> list[int]:
    """Processes serving Rerun's web viewer on ``grpc_port``."""
    return [
        pid for pid, cmd in command_lines()
        if "--serve-web" in cmd.split() and str(grpc_port) in cmd.split()
    ]  # fmt: skip


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_or_killed_dashboard_leaves_no_viewer_server(tmp_path: Path, how: int) -> None:
    """The web viewer's server (Rerun's binary, a child of the dashboard) goes with the
    dashboard, stopped or killed: nothing is left serving its ports."""
    grpc_port, web_port = free_ports(2)
    auth = str(Secrets.create(tmp_path / "secrets").directory)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    dash = subprocess.Popen(
        [sys.executable, "-m", "dashboards", "--namespace", f"ft-dv/{uuid.uuid4().hex}",
         "--scenario", "plate_line", "--serve", "--grpc-port", str(grpc_port),
         "--web-port", str(web_port), "--auth", auth, "--log-level", "WARNING"],
        cwd=ROOT, env=env,
    )  # fmt: skip
    try:
        _wait_for_viewer_server(grpc_port)
        time.sleep(1.0)
        dash.send_signal(how)
        dash.wait(timeout=30)
    finally:
        if dash.poll() is None:  # a failed check leaves nothing running
            dash.kill()
            dash.wait()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and _viewer_servers(grpc_port):
        time.sleep(0.1)
    assert _viewer_servers(grpc_port) == [], "the viewer's server outlived the dashboard"


def test_the_viewer_url_names_the_endpoint_its_server_announces_a_dead_server_is_named() -> None:
    """The web viewer's owner waits for its server to say it listens for gRPC and hosts its
    page (a page opened before fails to fetch and never retries) and takes the gRPC endpoint
    from that line (Rerun 0.47: /relay, before: /proxy; the lines in ANSI colours); a server
    that exits first fails with its output, also one whose page's port was in use after it
    said it listens for gRPC (Rerun 0.47's order)."""
    from collections import deque

    from common.errors import ServiceError
    from dashboards.viewer import server_endpoint

    def serving(script: str) -> subprocess.Popen[str]:
        return subprocess.Popen(
            ["sh", "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )

    line = (
        "\x1b[32m INFO\x1b[0m re_relay_server: Listening for gRPC connections on 127.0.0.1:4. "
        "Connect by running `rerun --connect rerun+http://127.0.0.1:4/relay`"
    )
    page = "INFO re_sdk::web_viewer: Hosting a web-viewer at http://127.0.0.1:5"
    seen: list[str] = []
    t0 = time.monotonic()
    server = serving(
        f"echo 'Telemetry initialized'; printf '%b\\n' '{line}'; echo '{page}'; sleep 5"
    )
    assert server_endpoint(server, deque(maxlen=5), seen.append) == "relay"
    assert time.monotonic() - t0 < 4.0  # at its lines, not at a timeout
    assert seen[0] == "Telemetry initialized" and "\x1b" not in seen[1], seen
    server.kill()
    dead = serving("echo 'Error: address already in use'; exit 3")
    with pytest.raises(ServiceError, match="exited 3: Error: address already in use"):
        server_endpoint(dead, deque(maxlen=5))
    busy = serving(
        f"printf '%b\\n' '{line}'; sleep 0.2; "
        "echo 'Error: Failed to create server: Address already in use (os error 98)'; exit 1"
    )
    with pytest.raises(ServiceError, match="exited 1: .*Address already in use"):
        server_endpoint(busy, deque(maxlen=5))


def test_a_served_dashboard_keeps_its_viewer_after_the_runs_stop_until_ctrl_c(
    tmp_path: Path,
) -> None:
    """``--serve``: at the run's stop the dashboard leaves Zenoh but its web viewer stays up
    (a page open on it keeps the run; a server gone would leave it on "Data source
    failed"), until Ctrl-C, which closes it and leaves nothing serving its ports."""
    from common.keys import Keys
    from common.messages import RunControl, now_ns
    from common.transport import ZenohArgs, open_session

    grpc_port, web_port, zport = free_ports(3)
    ns = f"ft-dk/{uuid.uuid4().hex}"
    auth = str(Secrets.create(tmp_path / "secrets").directory)
    launcher = open_session(
        ZenohArgs(listen=(f"tcp/127.0.0.1:{zport}",), auth=auth).secured("launcher", ns)
    )
    dash = subprocess.Popen(
        [sys.executable, "-m", "dashboards", "--namespace", ns, "--scenario", "plate_line",
         "--serve", "--grpc-port", str(grpc_port), "--web-port", str(web_port), "--auth", auth,
         "--connect", f"tcp/127.0.0.1:{zport}", "--log-level", "INFO"],
        cwd=ROOT, env=dict(os.environ, RERUN_ANALYTICS="0"), stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _wait_for_viewer_server(grpc_port)
        time.sleep(2.0)  # the dashboard's session is up
        stop = RunControl(tick=0, stamp=0.0, wall_ns=now_ns(), command="stop").encode()
        keys = Keys(ns)
        for _ in range(20):
            launcher.put(keys.run_control, stop)
            time.sleep(0.1)
        time.sleep(3.0)
        assert dash.poll() is None, "the dashboard exited with the run: its viewer with it"
        assert _viewer_servers(grpc_port), "the viewer's server went with the run"
        dash.send_signal(signal.SIGINT)
        dash.wait(timeout=30)
    finally:
        launcher.close()
        if dash.poll() is None:
            dash.kill()
            dash.wait()
    assert dash.stderr is not None
    err = dash.stderr.read()
    assert dash.returncode == 0, err[-2000:]
    assert "the run ended: the web viewer keeps it at http://127.0.0.1:" in err, err[-2000:]
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and _viewer_servers(grpc_port):
        time.sleep(0.1)
    assert _viewer_servers(grpc_port) == []


def test_the_demos_viewer_stays_until_enter_at_a_terminal_and_not_without_one() -> None:
    """After the run the demo keeps its web viewer up at a terminal until Enter (``make
    demo`` then ends without make's "Interrupt"), and not at all without a terminal and
    ``--linger``; the viewer is stopped by the demo afterwards, not here."""
    import pty
    import threading

    from dashboards.viewer import WebViewer
    from forcetrace.commands import _keep_viewer

    viewer = WebViewer(grpc_port=1, web_port=2)
    viewer.server = subprocess.Popen(["sleep", "30"], text=True)
    viewer.page_url = "http://127.0.0.1:2/?url=x"
    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "r") as tty:
            threading.Timer(1.0, lambda: os.write(master, b"\n")).start()
            t0 = time.monotonic()
            _keep_viewer(viewer, 10.0, tty)  # (at most 10 s: no hang if Enter is missed)
            waited = time.monotonic() - t0
        assert 0.9 < waited < 5.0, waited
        t0 = time.monotonic()
        with open(os.devnull) as null:
            _keep_viewer(viewer, None, null)
        assert time.monotonic() - t0 < 0.5
        assert viewer.alive
    finally:
        viewer.server.kill()
        viewer.server.wait()
        os.close(master)
