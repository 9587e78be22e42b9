"""The Franka driver (services/franka): its pure core, and end to end against the test bench
(franky-sim's FR3 with the part, the probe and a Net F/T stream: ``forcetrace bench-robot``),
the planner, estimator and controller unchanged; a bad address and a silent sensor named."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.config import load_scenario
from common.kinematics import ArmKinematics

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from forcetrace.benchrobot import stop_after  # noqa: E402
from services.franka.core import FrankaCore  # noqa: E402


def test_fr3_model_matches_franky_sims_urdf_limits() -> None:
    sc = load_scenario("plate_real", ["robot.model=fr3"])
    kin = ArmKinematics(sc.probe, "fr3")
    assert kin.arm.flange == "link8"
    np.testing.assert_allclose(kin.q_max[[3, 5]], [-0.1169, 4.6216])
    np.testing.assert_allclose(kin.dq_max[:4], 2.62)


def test_core_clamps_batches_and_guards() -> None:
    sc = load_scenario("plate_real", ["robot.model=fr3", "mode=realtime", "run.control_rate=250"])
    core = FrankaCore(sc)
    q0 = np.asarray(sc.robot.q0)
    # a command over the limits is scaled as a whole: the direction kept
    dq = core.clamp(np.array([10.0, 0, 0, 0, 0, 0, 1.0]))
    assert core.last_clamped and abs(dq[0] - core.dq_max[0]) < 1e-12
    assert abs(dq[6] / dq[0] - 0.1) < 1e-12
    s0 = core.state(1000, q0, np.zeros(7), [np.array([0, 0, 1.0, 0, 0, 0])])
    assert s0.tick == 0 and len(s0.samples_wrench_s) == 1
    # 4 ms later on the robot's clock: 4 samples; 3 came, the first tick holds the last one
    ws = [np.array([0, 0, v, 0, 0, 0]) for v in (2.0, 3.0, 4.0)]
    s1 = core.state(1004, q0, np.zeros(7), ws)
    assert s1.tick == 4 and len(s1.samples_wrench_s) == 4
    np.testing.assert_allclose(s1.samples_wrench_s[:, 2], [1.0, 2.0, 3.0, 4.0])
    assert core.held_samples == 1
    s1.check()
    # the world-frame samples are the sensor-frame ones turned by the sensor's rotation
    R = core.kin.sensor_rotation()
    np.testing.assert_allclose(s1.samples_wrench_w[-1, :3], R @ s1.samples_wrench_s[-1, :3])
    assert core.fault == ""
    core.state(1008, q0, np.zeros(7), [np.array([0, 0, 500.0, 0, 0, 0])] * 4)
    assert "robot.max_force" in core.fault


def test_the_robot_s_flange_pose_is_compared_with_the_model() -> None:
    import pinocchio as pin

    sc = load_scenario("plate_real", ["robot.model=fr3", "mode=realtime"])
    core = FrankaCore(sc)
    q = np.asarray(sc.robot.q0)
    pin.framesForwardKinematics(core.kin.model, core.kin.data, q)
    T = core.kin.data.oMf[core.kin.model.getFrameId("link8")].homogeneous.copy()
    assert core.flange_mismatch(q, T) == pytest.approx((0.0, 0.0), abs=1e-6)
    T[:3, 3] += [0.002, 0.0, 0.0]
    dp, angle = core.flange_mismatch(q, T)
    assert dp == pytest.approx(0.002) and angle == pytest.approx(0.0, abs=1e-6)
    # the Panda and the FR3 share their kinematic parameters (not their joint limits): the
    # arm itself is told from the URDF the robot reports (test_the_robot_s_own_model_...)
    panda = ArmKinematics(sc.probe, "panda")
    pin.framesForwardKinematics(panda.model, panda.data, q)
    T_panda = panda.data.oMf[panda.model.getFrameId("panda_link8")].homogeneous
    assert core.flange_mismatch(q, T_panda)[0] < 1e-9


def _free_udp() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "forcetrace", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )


def _start_bench(*extra: str) -> subprocess.Popen[str]:
    """``forcetrace bench-robot plate_real`` as its own process (the robot's machine)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "bench-robot", "plate_real", *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    # franky-sim builds its scene, then the bench says where it serves
    deadline = time.monotonic() + 60
    assert proc.stdout is not None
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if "bench: FR3 at" in line:  # from here on its output is read and dropped
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc
    proc.kill()
    raise AssertionError("the bench did not start:\n" + "".join(seen[-20:]))


@pytest.fixture(scope="module")
def bench():  # type: ignore[no-untyped-def]
    proc = _start_bench()
    yield proc
    proc.terminate()
    proc.wait(timeout=10)


# the driver's own checks: without the survey circle (the lockstep tiers and bench_franka
# measure it), each run's ~4 s of circle and second touch at franky-sim's half-speed clock
FRANKA = [
    "--robot", "franka", "--robot-address", "127.0.0.1", "--set", "robot.model=fr3",
    "--set", "controller.survey_radius=0",
]  # fmt: skip


@pytest.mark.realtime
def test_plate_real_traces_through_the_driver_against_franky_sim(bench, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "run"
    res = _cli(
        "run",
        "plate_real",
        *FRANKA,
        "--ft",
        "netft://127.0.0.1",
        "--truth",
        "127.0.0.1:49153",
        "--out",
        str(out),
        "--no-report",
        "--set",
        "path.end=[-0.02, 0.0]",
        "--namespace",
        f"ft-franka/{uuid.uuid4().hex}",
    )
    assert res.returncode == 0, res.stdout + res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["coverage"] >= 0.98, m
    # the first 40 mm of the path; measured on the 2-vCPU VM: lateral 0.047-0.055 mm, force
    # 0.022-0.024 N, normal 0.73-0.91 deg (the targets: 0.2 mm, 0.1 N, 1.5 deg)
    assert m["lateral_error_rms_mm"] <= 0.2, m
    assert m["force_error_rms_n"] <= 0.1, m
    assert m["normal_error_rms_deg"] <= 1.5, m
    summary = json.loads((out / "records" / "franka.json").read_text())
    assert summary["failure"] == "" and summary["motions"] > 1000, summary
    # the states carry the robot's own mode and errors
    from common.messages import RobotState
    from common.records import by_tick, read_record

    states = by_tick(read_record(out / "records" / "franka.msgpack"), RobotState)
    modes = {st.robot_mode for st in states.values()}
    assert "Move" in modes and modes <= {"Idle", "Move"}, modes
    assert all(st.robot_errors == "" for st in states.values())
    # the robot's own kinematics and robot.model's agree (checked at connection)
    log = (out / "logs" / "franka.log").read_text()
    assert "flange pose and robot.model's differ by 0.000 mm" in log, log[-2000:]


@pytest.mark.realtime
def test_a_silent_sensor_is_named(bench, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    port = silent.getsockname()[1]
    t0 = time.monotonic()
    try:
        res = _cli(
            "run",
            "plate_real",
            *FRANKA,
            "--ft",
            f"netft://127.0.0.1:{port}",
            "--set",
            "sensor.timeout=1.0",
            "--out",
            str(tmp_path / "run"),
            "--no-report",
            "--namespace",
            f"ft-franka/{uuid.uuid4().hex}",
        )
    finally:
        silent.close()
    assert res.returncode != 0
    assert f"127.0.0.1:{port}" in res.stdout + res.stderr and "no RDT record" in (
        res.stdout + res.stderr
    )
    assert time.monotonic() - t0 < 20  # measured ~4 s (sensor.timeout 1 s)


@pytest.mark.realtime
def test_a_bad_address_is_named_never_a_hang(tmp_path: Path) -> None:
    t0 = time.monotonic()
    res = _cli(
        "run",
        "plate_real",
        "--robot",
        "franka",
        "--robot-address",
        "127.0.0.77",
        "--set",
        "robot.model=fr3",
        "--ft",
        f"netft://127.0.0.1:{_free_udp()}",
        "--out",
        str(tmp_path / "run"),
        "--no-report",
        "--namespace",
        f"ft-franka/{uuid.uuid4().hex}",
    )
    assert res.returncode in (1, 2), res.stdout + res.stderr
    assert "127.0.0.77" in res.stdout + res.stderr
    assert time.monotonic() - t0 < 20  # measured 4.4 s on the 2-vCPU VM (target 10 s)


class OlderFirmware:
    """An arm's FCI that speaks another protocol version than this libfranka: it answers
    libfranka's Connect (a 12-byte header, then its version and UDP port) with status
    kIncompatibleLibraryVersion (1) and its own version, as a robot with older system
    software does, on ``host``:1337."""

    def __init__(self, host: str, version: int = 9) -> None:
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind((host, 1337))
        self.srv.listen(1)
        self.srv.settimeout(60.0)
        self.version, self.client_version = version, -1
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        import struct

        try:
            conn, _ = self.srv.accept()
        except OSError:
            return
        with conn:
            command, command_id, size = struct.unpack("<III", conn.recv(12))
            assert command == 0  # Connect
            self.client_version = struct.unpack("<HH", conn.recv(size - 12)[:4])[0]
            conn.sendall(
                struct.pack("<III", command, command_id, 12 + 8)
                + struct.pack("<BH5x", 1, self.version)  # status (uint8), version (uint16)
            )
            time.sleep(2.0)

    def close(self) -> None:
        self.srv.close()


@pytest.mark.realtime
def test_a_robot_of_another_protocol_version_is_named(tmp_path: Path) -> None:
    """Older system software on the arm: the run ends within seconds, exit 1 or 2, naming
    the address and libfranka's incompatible version (the robot's and its own)."""
    robot = OlderFirmware("127.0.0.78")
    t0 = time.monotonic()
    try:
        res = _cli("run", "plate_real", "--robot", "franka", "--robot-address", "127.0.0.78",
                   "--set", "robot.model=fr3", "--ft", f"netft://127.0.0.1:{_free_udp()}",
                   "--out", str(tmp_path / "run"), "--no-report",
                   "--namespace", f"ft-franka/{uuid.uuid4().hex}")  # fmt: skip
    finally:
        robot.close()
    out = res.stdout + res.stderr
    assert res.returncode in (1, 2), out
    assert "127.0.0.78" in out and "Incompatible library version" in out, out
    assert "server version: 9" in out, out
    assert robot.client_version > 0  # libfranka did connect and name its own version
    assert time.monotonic() - t0 < 20  # target 10 s


@pytest.mark.realtime
def test_an_address_that_never_answers_is_named_in_seconds(tmp_path: Path) -> None:
    t0 = time.monotonic()
    res = _cli("run", "plate_real", "--robot", "franka", "--robot-address", "10.255.255.1",
               "--set", "robot.model=fr3", "--ft", f"netft://127.0.0.1:{_free_udp()}",
               "--out", str(tmp_path / "run"), "--no-report",
               "--namespace", f"ft-franka/{uuid.uuid4().hex}")  # fmt: skip
    assert res.returncode in (1, 2), res.stdout + res.stderr
    assert "10.255.255.1" in res.stdout + res.stderr
    assert time.monotonic() - t0 < 20  # measured 7.5 s under load (a 3 s connect timeout)


def test_the_stop_is_counted_in_the_robot_s_ticks_and_needs_steps_on_both_sides() -> None:
    """A bench whose steps bunch in wall time: the stop in its own ticks (2 ms), the wall's
    figure with the lag (38.5 ms); a log that ends before the kill measures nothing."""
    log = {
        "robot_ms": np.array([100.0, 101.0, 102.0, 103.0, 104.0, 105.0]),
        "wall_s": np.array([0.000, 0.001, 0.002, 0.040, 0.041, 0.042]),
        "speed_share": np.array([0.5, 0.5, 0.3, 0.2, 0.005, 0.0]),
        "f_n": np.array([2.0, 2.0, 2.1, 1.9, 1.0, 0.5]),
    }
    stop = stop_after(log, t_kill=0.0015)
    assert stop.robot_ms == 2.0 and stop.wall_s == pytest.approx(0.0385)
    assert stop.peak_force_n == 2.1
    with pytest.raises(ValueError, match="0 after it"):
        stop_after(log, t_kill=1.0)


@pytest.mark.realtime
def test_a_killed_controller_stops_the_arm_within_100_ms(tmp_path: Path) -> None:
    """The controller killed mid-trace: franky-sim's joints below 1 % of their speed limits
    within 100 ms, the contact force at most 1.5 x the set force, the run ends non-zero
    naming the controller."""
    log_file = tmp_path / "motion.npz"
    # a bench of its own on another loopback address (the module's holds 127.0.0.1's ports)
    host = "127.0.0.2"
    bench_proc = _start_bench("--log", str(log_file), "--host", host)
    out = tmp_path / "run"
    ns = f"ft-franka/{uuid.uuid4().hex}"
    run = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "plate_real", "--robot", "franka",
         "--robot-address", host, "--set", "robot.model=fr3", "--ft", f"netft://{host}",
         "--set", "controller.survey_radius=0",
         "--truth", f"{host}:49153", "--out", str(out), "--no-report", "--namespace", ns],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )  # fmt: skip
    try:
        ctl_log = out / "logs" / "controller.log"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if ctl_log.is_file() and "phase trace" in ctl_log.read_text(errors="replace"):
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the trace did not start")
        time.sleep(1.0)
        pid = next(
            int(p) for p in os.listdir("/proc") if p.isdigit()
            and b"services.controller" in _cmdline(p) and ns.encode() in _cmdline(p)
        )  # fmt: skip
        t_kill = time.monotonic()
        os.kill(pid, 9)
        _, stderr = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        bench_proc.terminate()
        bench_proc.wait(timeout=20)
    assert run.returncode == 1, stderr[-2000:]
    assert "service 'controller' failed" in stderr, stderr[-2000:]
    z = np.load(log_file)
    # the stop in the robot's own servo ticks (the bench's clock lags the wall's under load)
    stop = stop_after(z, t_kill)
    # measured on the 2-vCPU VM: see docs/franka.md
    assert stop.robot_ms <= 100, stop
    assert stop.wall_s <= 0.5, stop  # the wall clock, with the bench's lag
    assert stop.peak_force_n <= 1.5 * 2.0
    before = (z["wall_s"] < t_kill) & (z["wall_s"] > t_kill - 1.0)
    assert float(z["f_n"][before].mean()) > 1.5  # it was tracing, in contact


@pytest.mark.realtime
def test_the_arm_s_own_estimate_as_the_sensor_traces(bench, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """``sensor.source = "robot"``: no wrist sensor, the arm's estimated external wrench
    (the bench's O_F_ext_hat_K: the contact, plus offsets that change with the pose and
    noise) is the force the estimator and the controller read."""
    out = tmp_path / "run"
    res = _cli("run", "plate_real", *FRANKA, "--set", "sensor.source=robot",
               "--truth", "127.0.0.1:49153", "--out", str(out), "--no-report",
               "--set", "path.end=[-0.02, 0.0]",
               "--namespace", f"ft-franka/{uuid.uuid4().hex}")  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["coverage"] >= 0.98 and m["no_contact_ticks"] == 0, m
    # measured on the 2-vCPU VM: lateral 0.032 mm, force 0.033 N, normal 1.21 deg
    assert m["lateral_error_rms_mm"] <= 0.1, m
    assert m["force_error_rms_n"] <= 0.1, m
    assert m["normal_error_rms_deg"] <= 3.0, m
    log = (out / "logs" / "franka.log").read_text()
    assert "Net F/T" not in log, log[-2000:]


@pytest.mark.realtime
def test_the_arm_s_force_reflex_stops_a_press_the_sensor_does_not_see(tmp_path: Path) -> None:
    """A sensor scale ten times too large (``sensor.counts_per_force``): the wrist sensor
    reads a tenth of the force, so the controller and the guard see nothing wrong while the
    probe presses ever harder; the reflex in libfranka's real-time thread (a franky
    reaction on the arm's own estimate) stops the motion, and the run ends naming it."""
    log_file = tmp_path / "motion.npz"
    host = "127.0.0.3"
    bench_proc = _start_bench("--log", str(log_file), "--host", host)
    out = tmp_path / "run"
    try:
        res = _cli("run", "plate_real", "--robot", "franka", "--robot-address", host,
                   "--set", "robot.model=fr3", "--ft", f"netft://{host}",
                   "--set", "sensor.counts_per_force=1e7", "--truth", f"{host}:49153",
                   "--out", str(out), "--no-report",
                   "--namespace", f"ft-franka/{uuid.uuid4().hex}")  # fmt: skip
    finally:
        bench_proc.terminate()
        bench_proc.wait(timeout=20)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "the arm's force reflex stopped the motion" in res.stderr, res.stderr[-2000:]
    summary = json.loads((out / "records" / "franka.json").read_text())
    assert summary["reflexes"] >= 1, summary
    z = np.load(log_file)
    # the reflex at 13 N (plate_real's 2 N: the guard's 10 N and 3 N for the estimate's
    # offsets); measured on the 2-vCPU VM: the contact force at most 12.6-13.1 N, every
    # joint below 1 % of its speed limit 33 ms after the force passed 12 N
    peak = float(z["f_n"].max())
    assert 10.0 < peak <= 16.0, peak
    t_peak = float(z["wall_s"][int(np.argmax(z["f_n"]))])
    moving = (z["wall_s"] > t_peak + 0.1) & (z["speed_share"] >= 0.01)
    assert not moving.any(), float(z["wall_s"][moving].min()) - t_peak


def _cmdline(pid: str) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


@pytest.mark.realtime
def test_the_robot_s_own_model_is_checked(bench, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """franky-sim reports an FR3: a scenario that says Panda is refused, both named."""
    res = _cli("run", "plate_real", "--robot", "franka", "--robot-address", "127.0.0.1",
               "--ft", "netft://127.0.0.1", "--out", str(tmp_path / "run"), "--no-report",
               "--namespace", f"ft-franka/{uuid.uuid4().hex}")  # fmt: skip
    assert res.returncode != 0
    text = res.stdout + res.stderr
    assert "reports an fr3" in text and "'panda'" in text, text[-2000:]
