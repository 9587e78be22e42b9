"""Recorded runs: ``forcetrace export --mcap`` read back with the mcap libraries (topics,
schemas, counts, timestamps, values) and ``forcetrace replay`` reproducing the estimator."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.runfolder import read_samples_csv
from forcetrace.export import SCHEMAS, quaternion, robot_states

ROOT = Path(__file__).resolve().parent.parent
TOPICS = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/ft_sensor": "geometry_msgs/msg/WrenchStamped",
    "/tip_pose": "geometry_msgs/msg/PoseStamped",
    "/path": "visualization_msgs/msg/MarkerArray",
    "/normals": "visualization_msgs/msg/MarkerArray",
    "/errors/force": "std_msgs/msg/Float64",
    "/errors/lateral": "std_msgs/msg/Float64",
    "/errors/normal": "std_msgs/msg/Float64",
    "/forcetrace/robot_state": "forcetrace_msgs/msg/Packed",
    "/forcetrace/controller_status": "forcetrace_msgs/msg/Packed",
    "/forcetrace/truth": "forcetrace_msgs/msg/Packed",
    "/forcetrace/estimate": "forcetrace_msgs/msg/Packed",
}


def test_quaternion_round_trips_rotations() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        r = a * np.sign(np.linalg.det(a))
        q = quaternion(r)
        x, y, z, w = q["x"], q["y"], q["z"], q["w"]
        back = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        assert np.allclose(back, r, atol=1e-12)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short distributed lockstep run (its records hold the robot's states)."""
    run = tmp_path_factory.mktemp("recorded") / "run"
    ns = f"ft-rec/{uuid.uuid4().hex}"
    res = _cli("run", "plate_line", "--set", "path.end=[-0.035, 0.0]", "--out", str(run),
               "--no-report", "--no-dashboard", "--namespace", ns)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return run


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.run(
        [sys.executable, "-m", "forcetrace", *args], cwd=ROOT, env=env, capture_output=True,
        text=True, timeout=300,
    )  # fmt: skip


@pytest.mark.integration
def test_exported_mcap_reads_back_with_every_topic_count_stamp_and_value(
    recorded: Path, tmp_path: Path
) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    run = recorded
    mcap_file = tmp_path / "run.mcap"
    res = _cli("export", str(run), "--mcap", str(mcap_file))
    assert res.returncode == 0, res.stderr
    states = robot_states(run)
    cols = read_samples_csv(run / "samples.csv")
    n_states, n_samples = len(states), len(cols["tick"])
    assert n_states > 250 and n_samples > 250  # a state (and a sample row) per control period
    with mcap_file.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert {t: summary.schemas[c.schema_id].name for t, c in by_topic.items()} == TOPICS
        assert all(summary.schemas[c.schema_id].encoding == "ros2msg" for c in by_topic.values())
        counts = {t: summary.statistics.channel_message_counts[c.id] for t, c in by_topic.items()}
        for t in ("/joint_states", "/tip_pose"):
            assert counts[t] == n_states, (t, counts)
        # every sensor sample the states carried, each at its own servo tick
        assert counts["/ft_sensor"] == sum(len(s.samples_wrench_s) for s in states), counts
        for t in ("/errors/force", "/errors/lateral", "/errors/normal"):
            assert counts[t] == n_samples, (t, counts)
        assert counts["/path"] == 1 and 0 < counts["/normals"] <= n_samples // 20 + 1
        joint, force, tip = [], [], []
        for _schema, channel, message, msg in reader.iter_decoded_messages(
            topics=["/joint_states", "/errors/force", "/tip_pose"]
        ):
            if channel.topic == "/joint_states":
                joint.append((message.log_time, list(msg.position), msg.header.stamp.nanosec))
            elif channel.topic == "/errors/force":
                force.append((message.log_time, msg.data))
            else:
                p = msg.pose.position
                tip.append((message.log_time, [p.x, p.y, p.z]))
    by_tick = {s.tick: s for s in states}
    for t_ns, q, _nsec in joint[::97]:
        assert t_ns % 1_000_000 == 0
        assert np.array_equal(q, by_tick[t_ns // 1_000_000].q)
    assert [t for t, *_ in joint] == sorted(t for t, *_ in joint)
    expected = cols["f_n_true"] - cols["f_des"]
    got = np.array([v for _, v in force])
    assert np.array_equal(got, expected)
    assert [t for t, _ in force] == [int(k) * 1_000_000 for k in cols["tick"]]
    for t_ns, p in tip[::211]:
        assert np.allclose(p, by_tick[t_ns // 1_000_000].tip_pos_w, atol=0, rtol=0)
    assert set(SCHEMAS) == set(TOPICS.values())


@pytest.mark.integration
def test_replay_reproduces_the_estimators_samples_exactly(recorded: Path, tmp_path: Path) -> None:
    """Lockstep replay: the estimator, its own process, fed the recorded State(k) and
    Status(k-1) through Zenoh, gives the recorded Estimate(k) in every field but the wall
    clock, for every tick; its errors against the recorded truth are written; with
    --controller the controller's core runs open loop on the same states and estimates."""
    out = tmp_path / "replay"
    res = _cli("replay", str(recorded), "--out", str(out), "--controller")
    assert res.returncode == 0, res.stderr
    fig = json.loads((out / "replay.json").read_text())
    n = len(robot_states(recorded))
    # the controller's core open loop on the same states and the replayed estimates: every
    # status as recorded and every command as the robot applied it (measured: 5,372 of 5,372)
    from services.replay.core import Recording

    n_status = len(Recording.from_run(recorded).statuses)
    # the whole run up to its "done" (a status per control period: 1173 at 200 Hz)
    assert n_status > 1000
    assert fig["controller_identical_statuses"] == fig["controller_compared_statuses"] == n_status
    # every command against the next state's dq_applied: the last status may have no next
    # state recorded (the run stops robot_sim and the controller in either order)
    assert fig["controller_commands_as_applied"] == fig["controller_commands"] >= n_status - 1
    assert fig["controller_final_phase"] == "done"
    # every state the controller answered (robot_sim may have sent a period or two more)
    answered = len(Recording.from_run(recorded).answered_ticks())
    assert n - 3 <= answered <= n
    assert fig["states_replayed"] == answered and fig["estimates"] == answered
    # every estimate the recorded run has (its estimator may stop before the last states')
    recorded_estimates = len(Recording.from_run(recorded).estimates)
    assert fig["identical_estimates"] == fig["compared_estimates"] == recorded_estimates
    assert recorded_estimates >= n - 5
    original = json.loads((recorded / "metrics.json").read_text())
    assert fig["estimator_normal_error_rms_deg"] < 3 * original["normal_error_rms_deg"] + 0.1
    est = np.loadtxt(out / "estimates.csv", delimiter=",", skiprows=1)
    assert est.shape == (answered, 14)  # a row per state replayed
    rec_samples = read_samples_csv(recorded / "samples.csv")
    new_samples = read_samples_csv(out / "samples.csv")
    for col in ("mu_hat", "f_n_hat", "n_raw_x", "n_raw_z", "x_cnt", "f_n_true"):
        assert np.array_equal(rec_samples[col], new_samples[col], equal_nan=True), col


def test_replay_refuses_a_folder_without_records(tmp_path: Path) -> None:
    (tmp_path / "scenario.toml").write_text("")
    res = _cli("replay", str(tmp_path), "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    assert "recording" in res.stderr and "records" in res.stderr


@pytest.mark.integration
def test_replay_from_the_exported_mcap_alone(recorded: Path, tmp_path: Path) -> None:
    """The MCAP carries the scenario and forcetrace's own messages: replaying the file alone
    reproduces every recorded estimate; a log of JointState/WrenchStamped only is refused."""
    from mcap_ros2.writer import Writer

    from forcetrace.export import SCHEMAS

    mcap_file = tmp_path / "run.mcap"
    assert _cli("export", str(recorded), "--mcap", str(mcap_file)).returncode == 0
    out = tmp_path / "replay"
    res = _cli("replay", str(mcap_file), "--out", str(out))
    assert res.returncode == 0, res.stderr
    fig = json.loads((out / "replay.json").read_text())
    assert (
        fig["identical_estimates"] == fig["compared_estimates"] >= len(robot_states(recorded)) - 5
    )
    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as fh:
        w = Writer(fh)
        js = w.register_msgdef("sensor_msgs/msg/JointState", SCHEMAS["sensor_msgs/msg/JointState"])
        for k in range(10):
            w.write_message("/joint_states", js, {
                "header": {"stamp": {"sec": 0, "nanosec": k}, "frame_id": ""}, "name": [],
                "position": [0.0] * 7, "velocity": [0.0] * 7, "effort": [],
            }, log_time=k)  # fmt: skip
        w.finish()
    res = _cli("replay", str(foreign), "--out", str(tmp_path / "r2"))
    assert res.returncode == 2 and "controller status" in res.stderr, res.stderr


def _foreign_log(run: Path, file: Path, wrench_every: int = 2) -> int:
    """Another tool's log of ``run``: only JointState (joints in another order, by name) and
    WrenchStamped (every ``wrench_every`` servo ticks' sample: a 500 Hz sensor), epoch
    stamps; the other
    topics are not written. Returns the number of joint states."""
    from mcap_ros2.writer import Writer

    from forcetrace.export import JOINTS, SCHEMAS

    states = robot_states(run)
    t0 = 1_765_000_000 * 10**9
    order = [6, 0, 5, 1, 4, 2, 3]
    with file.open("wb") as fh:
        w = Writer(fh)
        js = w.register_msgdef("sensor_msgs/msg/JointState", SCHEMAS["sensor_msgs/msg/JointState"])
        ws = w.register_msgdef(
            "geometry_msgs/msg/WrenchStamped", SCHEMAS["geometry_msgs/msg/WrenchStamped"]
        )
        for s in states:
            t = t0 + s.tick * 10**6
            stamp = {"sec": t // 10**9, "nanosec": t % 10**9}
            w.write_message("/franka/joint_states", js, {
                "header": {"stamp": stamp, "frame_id": ""}, "name": [JOINTS[i] for i in order],
                "position": [float(s.q[i]) for i in order],
                "velocity": [float(s.dq[i]) for i in order], "effort": [],
            }, log_time=t)  # fmt: skip
            n = len(s.samples_wrench_s)  # every sensor sample the state carries
            for i, sample in enumerate(s.samples_wrench_s):
                tick = s.tick - n + 1 + i
                if tick % wrench_every:
                    continue
                ts = t0 + tick * 10**6
                f = [float(v) for v in sample]
                w.write_message("/ft", ws, {
                    "header": {"stamp": {"sec": ts // 10**9, "nanosec": ts % 10**9},
                               "frame_id": "ft"},
                    "wrench": {"force": dict(zip("xyz", f[:3], strict=True)),
                               "torque": dict(zip("xyz", f[3:], strict=True))},
                }, log_time=ts)  # fmt: skip
        w.finish()
    return len(states)


def _rosbag2(run: Path, folder: Path) -> None:
    """The same log as a rosbag2 folder (sqlite3 storage, joints in order, a 500 Hz sensor),
    written with rosbags as ``ros2 bag record`` would."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from forcetrace.export import JOINTS

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    JS, WS = T["sensor_msgs/msg/JointState"], T["geometry_msgs/msg/WrenchStamped"]
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Wrench, Vec = T["geometry_msgs/msg/Wrench"], T["geometry_msgs/msg/Vector3"]
    t0 = 1_765_000_000 * 10**9
    with Writer(folder, version=8) as w:
        cj = w.add_connection("/joint_states", JS.__msgtype__, typestore=store)
        cw = w.add_connection("/wrench", WS.__msgtype__, typestore=store)
        for s in robot_states(run):
            t = t0 + s.tick * 10**6
            h = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="")
            js = JS(header=h, name=list(JOINTS), position=np.asarray(s.q, dtype=np.float64),
                    velocity=np.asarray(s.dq, dtype=np.float64), effort=np.zeros(0))  # fmt: skip
            w.write(cj, t, store.serialize_cdr(js, JS.__msgtype__))
            n = len(s.samples_wrench_s)  # every other servo tick's sensor sample: 500 Hz
            for i, sample in enumerate(s.samples_wrench_s):
                tick = s.tick - n + 1 + i
                if tick % 2:
                    continue
                ts = t0 + tick * 10**6
                hs = Header(stamp=Time(sec=ts // 10**9, nanosec=ts % 10**9), frame_id="")
                f = [float(v) for v in sample]
                ws = WS(header=hs, wrench=Wrench(force=Vec(x=f[0], y=f[1], z=f[2]),
                                                 torque=Vec(x=f[3], y=f[4], z=f[5])))  # fmt: skip
                w.write(cw, ts, store.serialize_cdr(ws, WS.__msgtype__))


@pytest.mark.integration
def test_replay_of_another_tools_joint_and_wrench_log(recorded: Path, tmp_path: Path) -> None:
    """A log of JointState + WrenchStamped only (joints renamed in another order, a 500 Hz
    sensor, epoch stamps), with the scenario it was recorded with: the controller status is
    derived from the log (services/replay/foreign.py) and the estimator, its own process,
    converges to the normal. Measured against the recorded truth over the recorded trace:
    normal error RMS 3.9 deg, max 7.3, over the last fifth 0.038 deg (live: 0.45 deg RMS).
    The miss is the derived press: a log has no phases, so the press runs on until the slip
    is sustained, through the start's stick, where the friction at the cone's edge tilts the
    force up to atan(mu) and the pose fit starts 7 deg off (with MuJoCo's softer friction the
    whole trace was 0.086 deg). Bounds: the whole 1.5x (a known miss), the last fifth 3x.
    Without --scenario it
    is refused, naming what it lacks. The same log as a rosbag2 folder (sqlite3 storage)
    gives the same estimates to the byte."""
    from common.messages import ControllerStatus, GroundTruth
    from forcetrace.replay import _decode_all
    from services.replay.core import Recording

    log = tmp_path / "foreign.mcap"
    n = _foreign_log(recorded, log)
    res = _cli("replay", str(log), "--out", str(tmp_path / "refused"))
    assert res.returncode == 2 and "--scenario" in res.stderr, res.stderr
    out = tmp_path / "replay"
    res = _cli("replay", str(log), "--scenario", str(recorded / "scenario.toml"), "--out", str(out))
    assert res.returncode == 0, res.stderr
    fig = json.loads((out / "replay.json").read_text())
    assert fig["derived_status"] is True and fig["failure"] is None
    assert n - 2 <= fig["states_replayed"] == fig["estimates"] <= n
    rec = Recording.from_run(recorded)
    truth = _decode_all(rec.truth, GroundTruth)
    statuses = _decode_all(rec.statuses, ControllerStatus)
    est = np.loadtxt(out / "estimates.csv", delimiter=",", skiprows=1)
    ang = []
    for row in est:  # the log starts at the run's tick 0: the ticks are the run's
        k = int(row[0])
        t, st = truth.get(k), statuses.get(k)
        if t is not None and st is not None and st.phase == "trace" and t.in_contact:
            ang.append(np.degrees(np.arccos(np.clip(row[1:4] @ t.normal_w, -1.0, 1.0))))
    assert len(ang) > 250  # the trace's control periods
    assert np.sqrt(np.mean(np.square(ang))) <= 1.5 * 3.89
    assert np.max(ang) <= 1.5 * 7.33
    tail = np.asarray(ang[-len(ang) // 5 :])
    assert np.sqrt(np.mean(np.square(tail))) <= 3 * 0.038
    # the same log as a rosbag2 folder (sqlite3): the same estimates, to the byte
    bag = tmp_path / "bag"
    _rosbag2(recorded, bag)
    res = _cli("replay", str(bag), "--scenario", str(recorded / "scenario.toml"),
               "--out", str(tmp_path / "bag-replay"))  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "bag-replay" / "estimates.csv").read_bytes() == (
        out / "estimates.csv"
    ).read_bytes()


def test_export_and_replay_work_on_an_inprocess_run_and_a_sweep_point(tmp_path: Path) -> None:
    """Every run folder records the states and statuses as sent, however it ran: the export
    (log times at the run's own dt, here 2 ms) and the replay work on an in-process run and
    on a sweep's point."""
    from mcap.reader import make_reader

    run = tmp_path / "run"
    short = ["--set", "path.end=[-0.035, 0.0]", "--set", "run.dt=0.002",
             "--set", "run.control_rate=250"]  # fmt: skip  # (a divisor of the 500 Hz servo)
    res = _cli("run", "plate_line", "--inprocess", *short, "--out", str(run), "--no-report")
    assert res.returncode == 0, res.stderr
    sweep = tmp_path / "sweep"
    res = _cli("sweep", "plate_line", *short, "--grid", "task.force=2.5", "--workers", "1",
               "--out", str(sweep))  # fmt: skip
    assert res.returncode == 0, res.stderr
    points = sorted(p for p in (sweep / "runs").iterdir() if p.is_dir())
    assert len(points) == 1
    for folder in (run, points[0]):
        mcap_file = tmp_path / f"{folder.name}.mcap"
        res = _cli("export", str(folder), "--mcap", str(mcap_file))
        assert res.returncode == 0, res.stderr
        ticks = [int(r) for r in read_samples_csv(folder / "samples.csv")["tick"]]
        with mcap_file.open("rb") as fh:
            stamps = [m.log_time for _s, _c, m in make_reader(fh).iter_messages(["/joint_states"])]
        assert stamps[0] == 0 and stamps[-1] == ticks[-1] * 2_000_000  # tick x run.dt
        res = _cli("replay", str(folder), "--out", str(tmp_path / f"{folder.name}-replay"))
        assert res.returncode == 0, res.stderr
        replayed, _, identical, compared = _replay_counts(res.stdout)
        assert replayed == len(stamps) and identical == compared == replayed, res.stdout


def _replay_counts(stdout: str) -> tuple[int, int, int, int]:
    """(states replayed, estimates, identical, compared) from the replay's summary line."""
    import re

    m = re.search(r"replayed (\d+) states: (\d+) estimates, (\d+) of (\d+) identical", stdout)
    assert m, stdout
    a, b, c, d = (int(g) for g in m.groups())
    return a, b, c, d
