"""Another tool's log as a recording: ``sensor_msgs/JointState`` + ``geometry_msgs/
WrenchStamped`` (an MCAP, e.g. from ``ros2 bag record -s mcap``, Foxglove or our own export
stripped to those two topics), replayed through the estimator.

Such a log has no controller status, which the estimator needs every tick (its tare offset,
the contact point's velocity, the phase, the normal in use). This module derives one per tick
from the log itself and the scenario (``--scenario``: the probe, the nominal part, dt), as a
controller would have reported it:

- the arm's state at each tick of ``run.dt`` from the first common time of both streams:
  joints interpolated linearly (velocities too when the log has them, else differenced), the
  wrench held from its last sample (a sensor slower than 1 kHz is held, as robot_sim does);
  the tip pose and the sensor's orientation from the same Pinocchio model as the controller;
- ``approach`` until the arm first holds still (tip below ``STILL_SPEED``) for
  ``controller.tare_time``, ``tare`` over that hold (the probe must be in the air then, as in
  our runs: the sensor offset with the tool's weight removed, :class:`common.tool.Tare`, from
  its second half); then ``seek`` until the tared normal force exceeds
  ``controller.contact_force``, ``press`` while in contact and still, ``trace`` from the
  first motion in contact on, ``retract`` once the contact is lost after it;
- the contact point: the ball centre (tip compensated by the spring's deflection) less r
  along the nominal part's normal at the closest point (which is also the normal in use); its
  slip velocity by central differences of the arm's contact point over
  ``VELOCITY_HALF_WINDOW`` ticks either side, in the tangent plane (the controller's
  commanded velocity leads the measured one; a centred difference does not lag).

Ground truth is absent, so ``replay.json`` has the estimator's output, not its errors.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Scenario
from common.errors import ConfigError
from common.geometry import angle_between_deg
from common.kinematics import ArmKinematics
from common.messages import ControllerStatus, RobotState
from common.surfaces import Surface
from common.tool import Tare, ToolModel, tip_deflection

JOINT_SCHEMA = "sensor_msgs/msg/JointState"
WRENCH_SCHEMA = "geometry_msgs/msg/WrenchStamped"
PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
SLIP_HOLD = 0.02  # s of slip that starts the trace
VELOCITY_HALF_WINDOW = 5  # ticks either side of the contact point's velocity difference
STILL_SPEED = 1e-3  # m/s: the tip is held still (the tare) below this


def _t_ns(msg: Any, log_time: int) -> int:
    """The message's header stamp [ns] (its log time when the stamp is zero)."""
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is not None:
        t = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        if t > 0:
            return t
    return int(log_time)


def is_rosbag2(path: str | Path) -> bool:
    """Whether ``path`` is a rosbag2 folder (its metadata.yaml; sqlite3 or MCAP storage)."""
    return Path(path).is_dir() and (Path(path) / "metadata.yaml").is_file()


def _mcap_source(file: Path) -> tuple[dict[str, list[str]], Any]:
    """(topics by schema name, a function yielding (topic, log_time_ns, message) of topics)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    try:
        with file.open("rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception as exc:
        raise ConfigError("recording", f"{file}: not a readable MCAP file ({exc})") from None
    if summary is None:
        raise ConfigError("recording", f"{file}: an MCAP without a summary")
    by_schema: dict[str, list[str]] = {}
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        if schema is not None:
            by_schema.setdefault(schema.name, []).append(ch.topic)

    def messages(topics: list[str]) -> Any:
        with file.open("rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _s, ch, m, msg in reader.iter_decoded_messages(topics=topics):
                yield ch.topic, m.log_time, msg

    return by_schema, messages


def _rosbag2_source(folder: Path) -> tuple[dict[str, list[str]], Any]:
    """The same for a rosbag2 folder, read with ``rosbags`` (sqlite3 or MCAP storage; the
    messages' types from the bag or ROS 2 Humble's)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    try:
        with Reader(folder) as reader:
            by_schema: dict[str, list[str]] = {}
            for c in reader.connections:
                by_schema.setdefault(c.msgtype, []).append(c.topic)
    except Exception as exc:
        raise ConfigError("recording", f"{folder}: not a readable rosbag2 ({exc})") from None
    store = get_typestore(Stores.ROS2_HUMBLE)

    def messages(topics: list[str]) -> Any:
        with Reader(folder) as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            for c, t_ns, raw in reader.messages(connections=conns):
                yield c.topic, t_ns, store.deserialize_cdr(raw, c.msgtype)

    return by_schema, messages


def read_streams(
    file: Path, joint_topic: str | None = None, wrench_topic: str | None = None
) -> dict[str, np.ndarray]:
    """Joint and wrench samples of an MCAP file or a rosbag2 folder: ``t_q`` [s], ``q``
    (n x 7) [rad], ``dq`` (n x 7 or empty), ``t_w`` [s], ``w`` (m x 6) [N, N m] (the sensor
    frame). The topics are found by type when not named; ConfigError names what is missing."""
    by_schema, messages = _rosbag2_source(file) if is_rosbag2(file) else _mcap_source(file)

    def pick(given: str | None, schema: str, flag: str) -> str:
        topics = sorted(by_schema.get(schema, []))
        if given:
            if given not in topics:
                raise ConfigError(flag, f"{file} has no {schema} topic {given!r} ({topics})")
            return given
        if len(topics) != 1:
            raise ConfigError(
                flag, f"{file}: {len(topics)} {schema} topics ({topics}); name one with {flag}"
            )
        return topics[0]

    jt = pick(joint_topic, JOINT_SCHEMA, "--joint-topic")
    wt = pick(wrench_topic, WRENCH_SCHEMA, "--wrench-topic")
    tq, q, dq, tw, w = [], [], [], [], []
    order: list[int] | None = None
    for topic, log_time, msg in messages([jt, wt]):
        if topic == jt:
            names = list(msg.name)
            if order is None:
                missing = [j for j in PANDA_JOINTS if j not in names]
                if missing and len(names) == 7:
                    order = list(range(7))  # unnamed or renamed: taken in order
                elif missing:
                    raise ConfigError("recording", f"{jt}: no {', '.join(missing)} in {names}")
                else:
                    order = [names.index(j) for j in PANDA_JOINTS]
            pos = list(msg.position)
            tq.append(_t_ns(msg, log_time) * 1e-9)
            q.append([pos[i] for i in order])
            vel = list(msg.velocity)
            if len(vel) == len(pos):
                dq.append([vel[i] for i in order])
        else:
            f, t = msg.wrench.force, msg.wrench.torque
            tw.append(_t_ns(msg, log_time) * 1e-9)
            w.append([f.x, f.y, f.z, t.x, t.y, t.z])
    if len(tq) < 2 or len(tw) < 2:
        raise ConfigError(
            "recording", f"{file}: {len(tq)} joint states on {jt}, {len(tw)} wrenches on {wt}"
        )
    out = {
        "t_q": np.asarray(tq), "q": np.asarray(q, dtype=float),
        "dq": np.asarray(dq, dtype=float) if len(dq) == len(tq) else np.zeros((0, 7)),
        "t_w": np.asarray(tw), "w": np.asarray(w, dtype=float),
    }  # fmt: skip
    for key in ("q", "dq", "w"):
        if not np.isfinite(out[key]).all():
            raise ConfigError("recording", f"{file}: non-finite values in the {key} samples")
    return out


def _held(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sample-and-hold: the last sample at or before each t (the first before the start)."""
    idx = np.clip(np.searchsorted(t_src, t, side="right") - 1, 0, len(t_src) - 1)
    return values[idx]


def _interp(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, t_src, values[:, j]) for j in range(values.shape[1])], axis=1)


def derive(sc: Scenario, streams: dict[str, np.ndarray]) -> tuple[list[RobotState], list[
        ControllerStatus]]:  # fmt: skip
    """Per tick of ``sc.run.dt``: the robot's state and the status a controller would have
    reported (see the module's docstring)."""
    dt = sc.run.dt
    order_q = np.argsort(streams["t_q"], kind="stable")
    order_w = np.argsort(streams["t_w"], kind="stable")
    t_q, q_s = streams["t_q"][order_q], streams["q"][order_q]
    t_w, w_s = streams["t_w"][order_w], streams["w"][order_w]
    t0, t1 = max(t_q[0], t_w[0]), min(t_q[-1], t_w[-1])
    n = int(math.floor((t1 - t0) / dt)) + 1
    if n < 2 * VELOCITY_HALF_WINDOW + 2:
        raise ConfigError("recording", f"the joint and wrench streams overlap {t1 - t0:.3f} s")
    t = t0 + dt * np.arange(n)
    q = _interp(t_q, q_s, t)
    if len(streams["dq"]):
        dq = _interp(t_q, streams["dq"][order_q], t)
    else:
        dq = np.gradient(q, dt, axis=0)
    wrench_s = _held(t_w, w_s, t)
    tool = ToolModel(sc.probe)
    states = _states(sc, q, dq, wrench_s)
    tips = np.asarray([st.tip_pos_w for st in states])
    rots = [st.tip_rot_w for st in states]
    tare_start, tare_end = _first_hold(tips, dt, sc.controller.tare_time)
    tare = Tare(tool)
    for k in range(tare_start + (tare_end - tare_start) // 2, tare_end):  # the second half
        tare.add(wrench_s[k], rots[k])
    offset = tare.offset_s
    cnt, normals, f_n = _contacts(sc, states, tool, offset)
    # the slip velocity: of the arm's contact point (the tip less r along the normal; the
    # spring's deflection, noisy with the force, is left out), in the tangent plane
    h = VELOCITY_HALF_WINDOW
    p_arm = tips - sc.probe.radius * normals
    vel = np.zeros_like(cnt)
    vel[h:-h] = (p_arm[2 * h :] - p_arm[: -2 * h]) / (2 * h * dt)
    vel -= np.sum(vel * normals, axis=1, keepdims=True) * normals
    statuses: list[ControllerStatus] = []
    trace_tick = -1
    # the trace begins where the slip is sustained (SLIP_HOLD s above estimator.v_eps), not
    # at the contact's own transient (the arm braking against the part)
    hold = max(int(round(SLIP_HOLD / dt)), 1)
    fast = np.linalg.norm(vel, axis=1) > sc.estimator.v_eps
    sustained = np.convolve(fast.astype(int), np.ones(hold, dtype=int), "full")[hold - 1 :]
    for k in range(n):
        if k < tare_start:
            phase = "approach"
        elif k < tare_end:
            phase = "tare"
        elif f_n[k] > sc.controller.contact_force:  # in contact: held still, then moving
            moving = bool(sustained[k] >= hold)  # slipping from k for SLIP_HOLD on
            if trace_tick < 0 and moving:
                trace_tick = k
            phase = "trace" if trace_tick >= 0 else "press"
        else:
            phase = "seek" if trace_tick < 0 else "retract"
        m = normals[k]
        statuses.append(ControllerStatus(
            tick=k, stamp=k * dt, wall_ns=0, phase=phase, v_des=vel[k], v_cmd=vel[k],
            n_used=m, x_des=cnt[k], x_cnt_hat=cnt[k], v_contact=vel[k],
            v_measured=vel[k], f_des=sc.task.force, trace_tick=trace_tick,
            alignment_deg=angle_between_deg(rots[k][:, 2], -m),
            wrench_offset_s=offset if k >= tare_end else np.zeros(6), fault="", n_nom=m,
        ))  # fmt: skip
    return _per_period(states, statuses, sc.run.control_ticks)


def _per_period(
    states: list[RobotState], statuses: list[ControllerStatus], n: int
) -> tuple[list[RobotState], list[ControllerStatus]]:
    """What the robot sends at a control rate of ``n`` servo ticks: a state every n ticks
    carrying the samples since the previous one, and the status of the same ticks."""
    if n == 1:
        return states, statuses
    out = []
    for k in range(0, len(states), n):
        batch = states[max(k - n + 1, 0) : k + 1]
        out.append(dataclasses.replace(
            states[k],
            samples_wrench_s=np.array([s.wrench_s for s in batch]),
            samples_wrench_w=np.array([s.wrench_w for s in batch]),
            samples_tip_pos_w=np.array([s.tip_pos_w for s in batch]),
            samples_tip_rot_w=np.array([s.tip_rot_w for s in batch]),
        ))  # fmt: skip
    return out, statuses[::n]


def _states(sc: Scenario, q: np.ndarray, dq: np.ndarray, wrench_s: np.ndarray) -> list[RobotState]:
    """The robot's state of each tick from the joints and the sensor's wrench, the tip and
    sensor poses from the same Pinocchio model as the controller's."""
    kin = ArmKinematics(sc.probe, sc.robot.model)
    dt = sc.run.dt
    states: list[RobotState] = []
    for k in range(len(q)):
        p, R = kin.forward(q[k])  # frame placements only: no Jacobians needed here
        R_ws = kin.sensor_rotation()
        ws = wrench_s[k]
        states.append(RobotState.single(
            tick=k, stamp=k * dt, wall_ns=0, q=q[k], dq=dq[k], dq_applied=dq[k],
            wrench_s=ws, wrench_w=np.concatenate([R_ws @ ws[:3], R_ws @ ws[3:]]),
            tip_pos_w=p, tip_rot_w=R,
        ))  # fmt: skip
    return states


def _first_hold(tips: np.ndarray, dt: float, tare_time: float) -> tuple[int, int]:
    """(first, end) tick of the first time the tip holds still for ``tare_time`` [s] (the
    tare, in the air); ConfigError when it never does."""
    n = len(tips)
    speed = np.zeros(n)
    speed[1:] = np.linalg.norm(np.diff(tips, axis=0), axis=1) / dt
    n_tare = max(int(round(tare_time / dt)), 2)
    run_len = 0
    for k in range(n):
        run_len = run_len + 1 if speed[k] < STILL_SPEED else 0
        if run_len >= n_tare:
            return k - n_tare + 1, k + 1
    raise ConfigError(
        "recording", f"the arm never holds still ({STILL_SPEED * 1e3:g} mm/s) for "
        f"controller.tare_time ({tare_time} s) in the air: no tare of the sensor",
    )  # fmt: skip


def _contacts(
    sc: Scenario, states: list[RobotState], tool: ToolModel, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tick: the contact point [m] (the ball centre from the tared force along the
    probe, less r along the nominal part's normal there), that normal, the normal force."""
    surface = Surface(sc.workpiece)
    r, k_probe = sc.probe.radius, sc.probe.stiffness
    cnt, normals, f_n = [], [], []
    for st in states:
        f = tool.surface_force_w(st.wrench_w, st.tip_rot_w, offset, None)
        a = st.tip_rot_w[:, 2]
        ball = st.tip_pos_w - tip_deflection(f, a, k_probe) * a
        _, m_wp = surface.closest_point_normal_wp(surface.to_wp(ball))
        m = surface.R_base_wp @ m_wp
        cnt.append(ball - r * m)
        normals.append(m)
        f_n.append(float(np.dot(f, m)))
    return np.asarray(cnt), np.asarray(normals), np.asarray(f_n)
