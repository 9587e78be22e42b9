"""``forcetrace export RUN --mcap FILE``: a run folder as MCAP with ROS 2 schemas (CDR), for
Foxglove, PlotJuggler and ``ros2 bag``. Written with the ``mcap`` and ``mcap-ros2-support``
libraries; the message definitions are ROS 2's own (embedded, so no ROS install is needed to
read the file).

Topics (log time = simulation time, tick x dt, from 0):

=====================  ==================================  ===============================
topic                  schema                              from
=====================  ==================================  ===============================
``/joint_states``      ``sensor_msgs/msg/JointState``      every RobotState (q, dq)
``/ft_sensor``         ``geometry_msgs/msg/WrenchStamped`` every sensor sample (sensor frame)
``/tip_pose``          ``geometry_msgs/msg/PoseStamped``   every RobotState (T_world_tip)
``/path``              ``visualization_msgs/msg/MarkerArray``  once: the path, a line strip
``/normals``           ``visualization_msgs/msg/MarkerArray``  every ``every``-th sample: true
                                                           (green) and estimated (red) normal
``/errors/force``      ``std_msgs/msg/Float64``            each sample: f_n_true - f_des [N]
``/errors/lateral``    ``std_msgs/msg/Float64``            each sample: contact to path [mm]
``/errors/normal``     ``std_msgs/msg/Float64``            each sample: angle(n_hat, n_true) [deg]
``/forcetrace/*``      ``forcetrace_msgs/msg/Packed``      robot_state, controller_status,
                                                           truth, estimate as sent (msgpack):
                                                           what ``forcetrace replay`` reads
=====================  ==================================  ===============================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.config import load_scenario
from common.errors import ForcetraceError
from common.geometry import matrix_to_quat_wxyz
from common.messages import RobotState
from common.records import PACKED, by_tick, read_record
from common.runfolder import point_to_polyline, read_samples_csv

SEP = "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_DURATION = "MSG: builtin_interfaces/Duration\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
_POSE = "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n"
_WRENCH = "MSG: geometry_msgs/Wrench\nVector3 force\nVector3 torque\n"
_COLOR = "MSG: std_msgs/ColorRGBA\nfloat32 r\nfloat32 g\nfloat32 b\nfloat32 a\n"
_MARKER = (
    "MSG: visualization_msgs/Marker\nint32 ARROW=0\nint32 LINE_STRIP=4\nint32 ADD=0\n"
    "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
    "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n"
    "builtin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n"
    "std_msgs/ColorRGBA[] colors\nstring text\nstring mesh_resource\n"
    "bool mesh_use_embedded_materials\n"
)


def _msgdef(main: str, *deps: str) -> str:
    return main + "".join(SEP + d for d in deps)


SCHEMAS = {
    "sensor_msgs/msg/JointState": _msgdef(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n",
        _HEADER,
        _TIME,
    ),  # fmt: skip
    "geometry_msgs/msg/WrenchStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Wrench wrench\n", _HEADER, _TIME, _WRENCH, _VEC3
    ),
    "geometry_msgs/msg/PoseStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n", _HEADER, _TIME, _POSE, _POINT, _QUAT
    ),
    "visualization_msgs/msg/MarkerArray": _msgdef(
        "visualization_msgs/Marker[] markers\n",
        _MARKER,
        _HEADER,
        _TIME,
        _POSE,
        _POINT,
        _QUAT,
        _VEC3,
        _COLOR,
        _DURATION,
    ),  # fmt: skip
    "std_msgs/msg/Float64": "float64 data\n",
    # forcetrace's own messages as sent (msgpack, validated on decode), so a replay from the
    # file feeds the estimator exactly what it saw; other tools may ignore these topics
    "forcetrace_msgs/msg/Packed": "string type\nuint8[] data\n",
}
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
BASE_FRAME = "panda_link0"
IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
SENSOR_FRAME = "ft_sensor"


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def _header(t_ns: int, frame: str) -> dict[str, Any]:
    return {"stamp": _stamp(t_ns), "frame_id": frame}


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quaternion(r: np.ndarray) -> dict[str, float]:
    """The ROS (x, y, z, w) fields of a rotation matrix's unit quaternion."""
    w, x, y, z = (float(v) for v in matrix_to_quat_wxyz(np.asarray(r, dtype=float)))
    return {"x": x, "y": y, "z": z, "w": w}


def _marker(
    t_ns: int, ns: str, mid: int, mtype: int, color: tuple[float, ...],
    points: list[np.ndarray], scale: tuple[float, float, float],
) -> dict[str, Any]:  # fmt: skip
    return {
        "header": _header(t_ns, BASE_FRAME), "ns": ns, "id": mid, "type": mtype, "action": 0,
        "pose": {"position": _xyz(np.zeros(3)), "orientation": IDENTITY},
        "scale": _xyz(np.array(scale)),
        "color": dict(zip("rgba", color, strict=True)),
        "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
        "points": [_xyz(p) for p in points], "colors": [], "text": "", "mesh_resource": "",
        "mesh_use_embedded_materials": False,
    }  # fmt: skip


def robot_states(run: Path) -> list[RobotState]:
    """The robot's states from ``records/robot_sim.msgpack``, one per tick, in order."""
    out = by_tick(read_record(run / "records" / "robot_sim.msgpack"), RobotState)
    return [out[k] for k in sorted(out)]


def export_mcap(run: Path, file: Path, every: int = 20) -> dict[str, int]:
    """Write ``file`` from the run folder ``run`` (distributed or in-process: both record
    the same); log times are tick x the run's own ``run.dt``. Returns the message count per
    topic."""
    from mcap_ros2.writer import Writer

    if not (run / "samples.csv").is_file():
        raise ForcetraceError(f"{run} is not a run folder (no samples.csv)")
    cols = read_samples_csv(run / "samples.csv")
    states = robot_states(run)
    if not states:
        raise ForcetraceError(
            f"{run}/records/robot_sim.msgpack holds no robot states (a run folder written "
            "before runs recorded their states, or a run stopped before its first tick)"
        )
    dt = load_scenario(str(run / "scenario.toml")).run.dt
    path_pts = np.load(run / "path.npz")["points"]
    counts: dict[str, int] = {}
    dt_ns = int(round(dt * 1e9))
    file.parent.mkdir(parents=True, exist_ok=True)
    with file.open("wb") as fh:
        w = Writer(fh)
        schema = {name: w.register_msgdef(name, text) for name, text in SCHEMAS.items()}

        def put(topic: str, kind: str, msg: dict[str, Any], t_ns: int) -> None:
            w.write_message(topic, schema[kind], msg, log_time=t_ns, publish_time=t_ns)
            counts[topic] = counts.get(topic, 0) + 1

        line = _marker(0, "path", 0, 4, (0.2, 0.4, 1.0, 1.0), list(path_pts), (0.001, 0.0, 0.0))
        put("/path", "visualization_msgs/msg/MarkerArray", {"markers": [line]}, 0)
        for s in states:
            t = s.tick * dt_ns
            put("/joint_states", "sensor_msgs/msg/JointState", {
                "header": _header(t, BASE_FRAME), "name": JOINTS,
                "position": [float(v) for v in s.q], "velocity": [float(v) for v in s.dq],
                "effort": [],
            }, t)  # fmt: skip
            n = len(s.samples_wrench_s)  # every sensor sample, at its own servo tick
            for i, ws in enumerate(s.samples_wrench_s):
                ts = (s.tick - n + 1 + i) * dt_ns
                put("/ft_sensor", "geometry_msgs/msg/WrenchStamped", {
                    "header": _header(ts, SENSOR_FRAME),
                    "wrench": {"force": _xyz(ws[:3]), "torque": _xyz(ws[3:])},
                }, ts)  # fmt: skip
            put("/tip_pose", "geometry_msgs/msg/PoseStamped", {
                "header": _header(t, BASE_FRAME),
                "pose": {"position": _xyz(s.tip_pos_w), "orientation": quaternion(s.tip_rot_w)},
            }, t)  # fmt: skip
        from services.replay.core import Recording

        # the resolved scenario, so a replay of the file alone configures the estimator
        w.add_metadata("forcetrace", {"scenario.toml": (run / "scenario.toml").read_text()})
        rec = Recording.from_run(run)
        for topic, payloads in (
            ("/forcetrace/robot_state", rec.states),
            ("/forcetrace/controller_status", rec.statuses),
            ("/forcetrace/truth", rec.truth),
            ("/forcetrace/estimate", rec.estimates),
        ):
            for k in sorted(payloads):
                put(topic, "forcetrace_msgs/msg/Packed",
                    {"type": PACKED[topic], "data": payloads[k]}, k * dt_ns)  # fmt: skip
        _put_errors(put, cols, path_pts, dt_ns, every)
        w.finish()
    return counts


def _put_errors(put: Any, cols: dict[str, np.ndarray], path_pts: np.ndarray, dt_ns: int,
                every: int) -> None:  # fmt: skip
    """The per-sample error topics and, every ``every`` samples, the normals' markers."""
    ticks = cols["tick"].astype(np.int64)
    cnt = np.stack([cols["x_cnt"], cols["y_cnt"], cols["z_cnt"]], axis=1)
    n_true = np.stack([cols["n_true_x"], cols["n_true_y"], cols["n_true_z"]], axis=1)
    n_hat = np.stack([cols["n_hat_x"], cols["n_hat_y"], cols["n_hat_z"]], axis=1)
    lateral = point_to_polyline(cnt, path_pts) * 1e3
    cosang = np.clip(np.sum(n_true * n_hat, axis=1), -1.0, 1.0)
    normal_err = np.degrees(np.arccos(cosang))
    force_err = cols["f_n_true"] - cols["f_des"]
    for i, k in enumerate(ticks):
        t = int(k) * dt_ns
        for topic, v in (("/errors/force", force_err[i]), ("/errors/lateral", lateral[i]),
                         ("/errors/normal", normal_err[i])):  # fmt: skip
            put(topic, "std_msgs/msg/Float64", {"data": float(v)}, t)
        if i % every == 0 and np.all(np.isfinite(cnt[i])) and np.all(np.isfinite(n_true[i])):
            tip = cnt[i]
            markers = [
                _marker(t, ns, mid, 0, color, [tip, tip + 0.02 * n], (0.001, 0.002, 0.003))
                for mid, (ns, color, n) in enumerate((
                    ("normal_true", (0.1, 0.8, 0.1, 1.0), n_true[i]),
                    ("normal_estimated", (0.9, 0.1, 0.1, 1.0), n_hat[i]),
                ))
            ]  # fmt: skip
            put("/normals", "visualization_msgs/msg/MarkerArray", {"markers": markers}, t)
