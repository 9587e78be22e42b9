"""Controller core on the real Panda model (Pinocchio) and the real simulator (MuJoCo)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.approach import plan_approach
from common.config import Scenario, SensorConfig, load_scenario
from common.errors import KinematicsError
from common.geometry import angle_between_deg, perpendicular_basis
from common.kinematics import ArmKinematics
from common.messages import Estimate, RobotState, now_ns
from common.surfaces import Surface
from services.controller.core import ControllerCore
from services.controller.tasks import Jacobians
from services.planner.core import PlannerCore
from services.robot_sim.core import SimCore
from tests.helpers import period


def _controller(sc: Scenario) -> tuple[ControllerCore, PlannerCore]:
    planner = PlannerCore(sc)
    path = planner.path.to_msg()
    return ControllerCore(sc, path.points[0], path.start_normal, path.duration), planner


def _estimate(tick: int, n: np.ndarray) -> Estimate:
    return Estimate(
        tick=tick, stamp=0.0, wall_ns=now_ns(), n_hat=n, n_cmd=n, n_raw=n, f_s_w=np.zeros(3),
        f_n=0.0, mu_bar=0.0, mu_k=0.0, valid=False,
    )  # fmt: skip


def test_joint_move_reaches_the_stand_off_pose_within_the_limits() -> None:
    sc = load_scenario("dome_arc")
    ctl, _ = _controller(sc)
    q0 = np.array(sc.robot.q0)
    ctl.activate(q0)
    move = ctl.phase_object("approach").move
    assert move is not None
    q_ref, dq_ref = move.at(0.0)
    assert np.allclose(q_ref, q0) and np.allclose(dq_ref, 0.0)
    q_end, dq_end = move.at(move.duration + 1.0)
    p, R = ctl.kin.forward(q_end)
    assert np.linalg.norm(p - ctl.x_standoff) < 1e-8
    assert angle_between_deg(R[:, 2], -ctl.n0) < 1e-5
    speeds = []
    for t in np.linspace(0.0, move.duration, 200):
        q, dq = move.at(t)
        assert np.all(q >= ctl.kin.q_min) and np.all(q <= ctl.kin.q_max)
        speeds.append(np.max(np.abs(dq) / ctl.kin.dq_max))
    assert max(speeds) <= 0.5 + 1e-6  # JOINT_SPEED_SHARE at the peak


def test_an_approach_from_under_the_part_is_refused() -> None:
    sc = load_scenario("plate_line", ["workpiece.position=[0.55, 0.0, 0.2]"])
    kin = ArmKinematics(sc.probe)
    surface = Surface(sc.workpiece)
    point = surface.to_base(surface.project_wp(-0.06, 0.0))
    n = surface.R_base_wp @ surface.normal_wp(-0.06, 0.0)
    with pytest.raises(KinematicsError, match="under the part"):
        plan_approach(kin, surface, np.array(sc.robot.q0), point + n * 0.015, n, 0.005, 0.01, 0.1)


def test_tare_measures_the_bias_and_the_noise() -> None:
    bias = (1.2, -0.8, 1.5, 0.02, -0.01, 0.03)
    sc = load_scenario("dome_arc", [f"sensor.bias={list(bias)}", "sensor.noise=0.1"])
    ctl, planner = _controller(sc)
    sim = SimCore(sc)
    status = None
    for _ in range(8000):
        st = sim.state()
        sp = planner.setpoint(st.tick, -1)
        cmd, status = ctl.update(st, _estimate(st.tick, ctl.n0), sp)
        if status.phase == "seek":
            break
        period(sim, cmd.dq)
    assert status is not None and status.phase == "seek"
    assert np.allclose(ctl.offset_s[:3], bias[:3], atol=0.03)
    assert np.allclose(status.wrench_offset_s, ctl.offset_s)
    assert ctl.force_noise == pytest.approx(0.1, rel=0.25)


def _in_contact_state(ctl: ControllerCore, sim: SimCore, force_w: np.ndarray) -> RobotState:
    """A state at the stand-off configuration whose reading says ``force_w`` (tared)."""
    ctl.activate(np.array(ctl.sc.robot.q0))
    move = ctl.phase_object("approach").move
    assert move is not None
    q = move.waypoints[-1]
    sim.set_configuration(q)
    st = sim.state()
    R = st.tip_rot_w
    wrench_s = np.concatenate([R.T @ (force_w + ctl.tool.mass * np.array([0, 0, -9.81])), [0] * 3])
    wrench_w = np.concatenate([R @ wrench_s[:3], R @ wrench_s[3:]])
    n = len(st.samples_wrench_s)  # every sample of the state says it
    return dataclasses.replace(
        st, wrench_s=wrench_s, wrench_w=wrench_w,
        samples_wrench_s=np.tile(wrench_s, (n, 1)), samples_wrench_w=np.tile(wrench_w, (n, 1)),
    )  # fmt: skip


def test_a_force_over_the_limit_retracts_along_the_force_and_fails() -> None:
    sc = load_scenario("plate_line")
    ctl, planner = _controller(sc)
    sim = SimCore(sc)
    ctl.phase = "trace"
    ctl.trace_tick = 0
    push = np.array([3.0, 0.0, 8.0])  # 8.5 N against a 7 N limit, tilted
    st = _in_contact_state(ctl, sim, push)
    _, status = ctl.update(st, _estimate(st.tick, ctl.n0), planner.setpoint(st.tick, 0))
    assert status.phase == "retract" and "contact force 8.5 N over the limit 7.0 N" in status.fault
    assert np.allclose(ctl.st.retract_normal, push / np.linalg.norm(push))
    ok = _in_contact_state(ctl, sim, np.array([0.0, 0.0, 2.0]))
    ctl2, _ = _controller(sc)
    ctl2.phase = "trace"
    _, s2 = ctl2.update(ok, _estimate(ok.tick, ctl2.n0), planner.setpoint(ok.tick, 0))
    assert s2.phase == "trace" and s2.fault == ""


@pytest.mark.parametrize("alignment", ["task", "nullspace"])
def test_alignment_moves_neither_the_contact_point_nor_the_force_direction(alignment) -> None:
    """In the trace, the alignment (task or the paper's gradient) acts in the null space of
    the contact point's task: J_t dq is the commanded contact velocity with or without it,
    to first order, while the probe turns toward -n."""
    sc = load_scenario("dome_arc", [f"controller.alignment={alignment}"])
    ctl, planner = _controller(sc)
    sim = SimCore(sc)
    st = _in_contact_state(ctl, sim, 2.0 * ctl.n0)
    ctl.kin.update(st.q)
    J6 = ctl.kin.tip_jacobian()
    Jv, Jw = J6[:3], J6[3:]
    p, R = ctl.kin.tip_pose()
    a = R[:, 2]
    tilted = np.array([np.sin(0.1), 0.0, np.cos(0.1)])  # the normal 5.7 deg off the probe
    ctl.phase = "trace"
    v = np.array([0.015, 0.0, 0.0])
    J = Jacobians(J6, Jv, Jw, a)
    dq = ctl.solver.solve(st.q, J, tilted, v, tilted, ctl.st.q_posture, np.zeros(3), "trace")
    lever = -ctl.radius * tilted
    skew = np.array([[0, -lever[2], lever[1]], [lever[2], 0, -lever[0]], [-lever[1], lever[0], 0]])
    Jt = Jv - skew @ Jw
    assert np.linalg.norm(Jt @ dq - v) < 1e-3 * np.linalg.norm(v)  # measured 2e-4 (DLS)
    omega = Jw @ dq
    # the probe turns toward -n: its axis' rate points from a to -n
    da = np.cross(omega, a)
    assert float(da @ (-tilted - a)) > 0.0


def test_tilt_basis_is_orthonormal_and_normal_to_the_axis() -> None:
    for a in (np.array([0, 0, 1.0]), np.array([0.99, 0.1, 0.0]) / np.linalg.norm([0.99, 0.1])):
        B = perpendicular_basis(a)
        assert np.allclose(B.T @ B, np.eye(2)) and np.allclose(B.T @ a, 0.0)


def test_force_step_response_rise_time_and_overshoot() -> None:
    """The press on a plate, from the contact to the settled force: the normal force rises
    to 90 % of 2 N in 0.175-0.178 s at 1000, 500, 250 and 200 Hz, overshoots by 5.4-6.3 %
    and is within the press's settle tolerance (5 %, 0.1 N) of 2 N over the last 0.1 s before
    the trace: 0.002 N at 1000-250 Hz, 0.063 N at 200 Hz, where the overshoot's peak stays
    inside the tolerance once low-passed and the trace starts 0.22 s sooner (bounds ~3x the
    rise and overshoot; the settled force: the tolerance the press promises)."""
    sc = load_scenario("plate_line", ["sensor.noise=0.0", "sensor.torque_noise=0.0"])
    ctl, planner = _controller(sc)
    sim = SimCore(sc)
    forces, phases = [], []
    for _ in range(6000):
        st = sim.state()
        cmd, status = ctl.update(st, _estimate(st.tick, ctl.n0), planner.setpoint(st.tick, -1))
        forces.append(sim.truth().f_n)
        phases.append(status.phase)
        if status.phase == "trace":
            break
        period(sim, cmd.dq)
    f = np.array(forces)
    start = phases.index("press")
    step = f[start:]
    dt = sc.run.control_dt  # a row per control period
    rise = int(np.argmax(step >= 0.9 * 2.0)) * dt
    overshoot = (step.max() - 2.0) / 2.0
    assert 0.0 < rise < 0.5  # measured 0.175 s (0.178 at 1 kHz)
    assert overshoot < 0.2  # measured 0.054 (0.062 at 1 kHz)
    assert abs(step[-int(0.1 / dt) :].mean() - 2.0) < sc.controller.settle_tolerance * 2.0


def test_sensor_noise_is_unknown_to_the_core() -> None:
    """What the controller knows comes from the scenario's nominal sections only."""
    sc = dataclasses.replace(Scenario(), sensor=SensorConfig(noise=0.3, bias=(1.0,) * 6))
    ctl, _ = _controller(sc)
    assert ctl.force_noise == 0.0 and not ctl.offset_s.any()  # until the tare measures them


def test_the_controller_interpolates_the_trajectory_as_the_planner_would() -> None:
    """The per-tick setpoint no longer crosses the network: the controller's own
    interpolation of the planner's timed trajectory equals the planner's setpoint, bit for
    bit, at every tick of a trace (through a msgpack round trip of the trajectory)."""
    from common.messages import PathMsg
    from common.trajectory import Trajectory

    sc = load_scenario("sine_surface")
    planner = PlannerCore(sc)
    traj = Trajectory(PathMsg.decode(planner.path.to_msg().encode()), sc.run.dt)
    trace_tick = 1234
    n_ticks = int(planner.path.duration / sc.run.dt) + 20
    for tick in list(range(trace_tick - 3, trace_tick + n_ticks, 7)):
        a, b = traj.setpoint(tick, trace_tick), planner.setpoint(tick, trace_tick)
        assert a == b, tick
    end = traj.setpoint(trace_tick + n_ticks, trace_tick)
    assert end.done and np.allclose(end.x_des, planner.path.points[-1]) and end.s == traj.length
    mid = traj.setpoint(trace_tick + n_ticks // 2, trace_tick)
    assert 0.0 < mid.s < traj.length and np.linalg.norm(mid.v_des) > 0.5 * sc.path.speed


@pytest.mark.parametrize("lag", [1, 2, 4])
def test_an_estimate_periods_old_drives_the_same_trace(lag: int) -> None:
    """The controller takes the estimate of the state ``run.estimate_lag`` periods before
    (the estimator runs beside it): a whole in-process dome_arc run completes with the
    accuracy of the integration bar (3x measured) at every allowed lag."""
    from common.runfolder import compute_metrics, samples_columns
    from forcetrace.inprocess import run_inprocess

    sc = load_scenario("dome_arc", overrides=[f"run.estimate_lag={lag}"])
    res = run_inprocess(sc)
    assert res.failure is None
    m = compute_metrics(samples_columns(res.samples), res.path, sc.run.dt)
    assert m["lateral_error_rms_mm"] <= 3 * 0.0112 and m["normal_error_rms_deg"] <= 3 * 0.271
    assert m["no_contact_ticks"] == 0


def test_a_stalled_estimator_ends_the_trace_named() -> None:
    """In contact, an estimate older than controller.estimate_timeout (250 ms) is a fault:
    the probe retracts and the run fails naming the estimator, instead of tracing on a
    frozen normal."""
    sc = load_scenario("plate_line")
    planner = PlannerCore(sc)
    ctl = ControllerCore.from_path(sc, planner.path.to_msg())
    sim = SimCore(sc)
    est = None
    frozen_at = None
    for _ in range(30000):
        st = sim.state()
        cmd, status = ctl.update(st, est)
        if status.phase == "trace" and frozen_at is None and st.tick - ctl.trace_tick > 200:
            frozen_at = st.tick  # the estimator stops here: est keeps its last tick
        if frozen_at is None:
            est = _estimate(st.tick, ctl.n0)
        if status.fault:
            break
        period(sim, cmd.dq)
    assert frozen_at is not None and "estimate_timeout" in status.fault, status.fault
    assert status.phase == "retract"
    # caught at the timeout (and the control period an estimate is old at best), not later
    timeout_ticks = round(sc.controller.estimate_timeout / sc.run.dt)
    assert timeout_ticks <= st.tick - frozen_at <= timeout_ticks + 3 + 2 * sc.run.control_ticks


def test_a_late_estimate_holds_the_motion_then_the_trace_resumes() -> None:
    """An estimate older than controller.estimate_hold (10 ms) in the trace stops the motion
    along the path (the tip slows to a standstill, the force loop goes on); when estimates
    come again within estimate_timeout the trace resumes and completes, no contact lost."""
    sc = load_scenario("plate_line", ["controller.survey_radius=0"])  # its fake estimates
    planner = PlannerCore(sc)
    ctl = ControllerCore.from_path(sc, planner.path.to_msg())
    sim = SimCore(sc)
    est = None
    gap = None  # the ticks of a 40 ms gap in the estimates
    speeds: dict[int, float] = {}
    prev = None
    for _ in range(40000):
        st = sim.state()
        cmd, status = ctl.update(st, est)
        if status.phase in ("done", "failed"):
            break
        if status.phase == "trace" and gap is None and st.tick - ctl.trace_tick > 1500:
            gap = (st.tick, st.tick + 40)
        if gap is None or not gap[0] <= st.tick < gap[1]:
            est = _estimate(st.tick, ctl.n0)
        truth = sim.truth()
        if prev is not None:
            speeds[st.tick] = float(np.linalg.norm(truth.ball_pos_w - prev)) / sc.run.control_dt
        prev = truth.ball_pos_w.copy()
        assert status.phase != "trace" or truth.in_contact
        period(sim, cmd.dq)
    assert gap is not None and status.phase == "done", status.fault
    v = sc.path.speed
    ticks = sorted(speeds)  # one per control period
    before = [k for k in ticks if k < gap[0]][-2]
    assert speeds[before] == pytest.approx(v, rel=0.1)  # tracing before the gap
    # held from 10 ms into the gap (plus the control period an estimate is old at best):
    # the tip below 30 % of the path speed ~20 ms into it (measured 20 ms at 250 Hz, 17 at
    # 1 kHz; the target: stopped within 20 ms of the hold) and staying there
    in_gap = [k for k in ticks if gap[0] <= k < gap[1]]
    slow = next(k for k in in_gap if speeds[k] < 0.3 * v) - gap[0]
    assert 10 <= slow <= 20 + 2 * sc.run.control_ticks
    assert max(speeds[k] for k in in_gap if k >= gap[0] + slow) < 0.3 * v
    after = [k for k in ticks if gap[1] <= k < gap[1] + 400]
    assert max(speeds[k] for k in after) < 1.5 * v  # no lurch after


def test_after_a_hold_the_trace_resumes_from_the_arm_without_a_lurch() -> None:
    """0.5 s of stale-command stop mid-trace (a paused service): the trajectory clock
    follows the arm, so the trace resumes from where the arm is: no contact lost, the tip
    never faster than 1.5 x the path speed, and the trace completes (the reported lurch was
    116 mm/s at 15 mm/s after a 7.5 mm gap)."""
    sc = load_scenario("plate_line", ["controller.survey_radius=0"])  # its fake estimates
    planner = PlannerCore(sc)
    ctl = ControllerCore.from_path(sc, planner.path.to_msg())
    sim = SimCore(sc)
    est: Estimate | None = None
    hold = None
    balls, contact = [], []
    status = None
    for _ in range(40000):
        st = sim.state()
        cmd, status = ctl.update(st, est)
        est = _estimate(st.tick, ctl.n0)
        if status.phase in ("done", "failed"):
            break
        if status.phase == "trace":
            truth = sim.truth()
            balls.append(truth.ball_pos_w.copy())
            contact.append(truth.in_contact)
            if hold is None and st.tick - ctl.trace_tick == 1000:
                hold = st.tick
        held = hold is not None and hold <= st.tick < hold + 500
        period(sim, np.zeros(7), stale=True) if held else period(sim, cmd.dq)
    assert status is not None and status.phase == "done", status.fault
    assert hold is not None and all(contact)
    b = np.array(balls)
    span = max(10 // sc.run.control_ticks, 1)  # rows: one per control period
    speed = np.linalg.norm(b[span:] - b[:-span], axis=1) / (span * sc.run.control_dt)
    assert speed.max() <= 1.5 * sc.path.speed, speed.max()
    assert ctl.reference.time_debt_ticks > 300  # the clock waited for the arm most of the hold


@pytest.mark.parametrize("noise, rate", [(0.0, 1000.0), (0.05, 1000.0), (0.15, 250.0)])
def test_the_tare_averages_until_the_offset_is_known_to_its_tolerance(
    noise: float, rate: float
) -> None:
    """The tare goes on past controller.tare_time (0.3 s) until the offset's standard error
    is within controller.tare_tolerance (0.01 N): an ideal sensor stops at 0.3 s, a noisy
    one at 250 Hz (each reading held 4 ticks) averages ~1 s; the offset is then known to
    the tolerance (0.15 N at 250 Hz over the fixed 0.15 s: ~0.025 N per axis)."""
    bias = (0.7, -0.9, 0.4, 0.02, -0.01, 0.03)
    sc = load_scenario(
        "plate_line", [f"sensor.bias={list(bias)}", f"sensor.noise={noise}", f"sensor.rate={rate}"]
    )
    ctl, planner = _controller(sc)
    sim = SimCore(sc)
    start = end = None
    for _ in range(12000):
        st = sim.state()
        cmd, status = ctl.update(st, _estimate(st.tick, ctl.n0), planner.setpoint(st.tick, -1))
        if status.phase == "tare" and start is None:
            start = st.tick
        if status.phase == "seek":
            end = st.tick
            break
        period(sim, cmd.dq)
    assert start is not None and end is not None
    took = (end - start) * sc.run.dt
    err = float(np.max(np.abs(ctl.offset_s[:3] - np.array(bias[:3]))))
    # measured: 0.300 s / 0.0001 N; 0.300 s / 0.0085 N; 1.169 s / 0.0124 N
    if noise < 0.1:
        assert took == pytest.approx(0.3, abs=0.002)
        assert err <= (0.001 if noise == 0.0 else 0.025)
    else:
        assert 0.6 <= took <= 2.0 and err <= 0.03


def test_the_force_loop_reads_the_mean_of_its_window_of_sensor_samples() -> None:
    """``controller.force_window``: the mean of the samples of the last 2 ms (across states),
    so at 250 Hz with a 1 kHz sensor the force loop reads sigma / sqrt(2) of one sample's
    noise; one tick (or a state without samples) is the newest reading itself."""
    from types import SimpleNamespace

    from services.controller.core import ForceWindow

    rng = np.random.default_rng(3)
    sigma = 0.1
    window = ForceWindow(0.002, 0.001)
    assert window.ticks == 2
    seen = []
    for _ in range(4000):
        samples = np.zeros((4, 6))
        samples[:, 2] = 2.0 + sigma * rng.standard_normal(4)
        state = SimpleNamespace(samples_wrench_w=samples, wrench_w=samples[-1])
        got = window.mean(state)  # type: ignore[arg-type]
        np.testing.assert_allclose(got, samples[-2:].mean(axis=0))
        seen.append(got[2])
    assert abs(float(np.std(seen)) - sigma / np.sqrt(2.0)) < 0.005
    # across states: at 1 kHz control (one sample a state) the window spans two states
    a, b = np.full((1, 6), 1.0), np.full((1, 6), 3.0)
    window.mean(SimpleNamespace(samples_wrench_w=a, wrench_w=a[-1]))  # type: ignore[arg-type]
    got = window.mean(SimpleNamespace(samples_wrench_w=b, wrench_w=b[-1]))  # type: ignore[arg-type]
    np.testing.assert_allclose(got, 2.0)
    one = ForceWindow(0.001, 0.001)
    np.testing.assert_allclose(one.mean(SimpleNamespace(samples_wrench_w=b, wrench_w=b[-1])), 3.0)  # type: ignore[arg-type]


def test_the_force_window_averages_its_samples_as_a_deque_would_to_the_bit() -> None:
    """The window is a shifted buffer (a fraction of the cost): over windows of 2-7 ticks and
    states of 1-5 samples it gives what numpy's mean of the same samples in a deque gives,
    bit for bit, so a run's force loop is unchanged by how the window is kept."""
    from collections import deque
    from types import SimpleNamespace

    from services.controller.core import ForceWindow

    rng = np.random.default_rng(11)
    for ticks in range(2, 8):
        window = ForceWindow(ticks * 0.001, 0.001)
        ref: deque[np.ndarray] = deque(maxlen=ticks)
        for _ in range(200):
            samples = rng.standard_normal((int(rng.integers(1, 6)), 6))
            got = window.mean(SimpleNamespace(samples_wrench_w=samples, wrench_w=samples[-1]))  # type: ignore[arg-type]
            ref.extend(samples[-ticks:])
            assert got.tobytes() == np.mean(ref, axis=0).tobytes()


def test_a_re_tare_in_the_air_removes_what_the_sensor_drifted_and_the_trace_goes_on() -> None:
    """controller.retare_interval 2.5 s on plate_line (8.2 s): 1 s into the trace the
    sensor's offset steps by 0.2 N along its axis (a drift, unknown to all). Until the first
    lift the true force is off by it; each lift tares the sensor in the air again and the
    trace resumes at the path point it left: the force back on its set-point, the estimated
    normal as before (the estimator keeps what it learnt of the part), the trace's clock
    held (its duration as planned, each resume's ramp from rest besides), no first-contact
    spike at a touch-down, no contact lost, the path covered."""
    from common.runfolder import Samples, compute_metrics, samples_columns
    from forcetrace.inprocess import RunResult, run_failure
    from services.estimator.core import EstimatorCore

    # the path's three lifts alone (the survey circle's own re-tare is another test's)
    sc = load_scenario(
        "plate_line", ["controller.retare_interval=2.5", "controller.survey_radius=0"]
    )
    planner = PlannerCore(sc)
    sc = sc.resolved(planner.path.duration)
    path = planner.path.to_msg()
    assert len(path.retare_s) == 3
    sim, est, ctl = SimCore(sc), EstimatorCore.from_scenario(sc), ControllerCore.from_path(sc, path)
    samples = Samples()
    status = estimate = None
    stepped = False
    kept: list[tuple[np.ndarray, np.ndarray]] = []  # the local filter's state: lift, tare
    lifted: np.ndarray | None = None
    while sim.tick < round(sc.run.max_time / sc.run.dt):
        state, truth = sim.state(), sim.truth()
        cmd, new_status = ctl.update(state, estimate)
        estimate = est.update(state, status)
        if status is not None and status.phase == "trace" and new_status.phase == "lift":
            lifted = est.method.x.copy()  # type: ignore[attr-defined]
        if lifted is not None and status is not None and status.phase == "tare":
            kept.append((lifted, est.method.x.copy()))  # type: ignore[attr-defined]
            lifted = None
        status = new_status
        samples.add(truth, estimate, status)
        if status.phase in ("done", "failed"):
            break
        if not stepped and status.phase == "trace" and state.tick - ctl.trace_tick > 1000:
            sim.sensor._bias = sim.sensor._bias + np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
            stepped = True
        sim.step_period(cmd.dq)
    res = RunResult(samples=samples, path=path, wall_s=1.0, failure=run_failure(status, 1e9))
    assert res.failure is None and status.phase == "done", status.fault
    c = samples_columns(samples)
    m = compute_metrics(c, path, sc.run.dt)
    assert m["retares"] == 3
    # the clock held over each lift, then back to speed from rest at path.accel: each
    # resume lags v / (2 a) behind the plan (measured 8.376 s against 8.150 + 3 x 0.075)
    ramp_lag = sc.path.speed / (2.0 * sc.path.accel)
    assert m["trace_time_s"] == pytest.approx(m["planned_trace_time_s"] + 3 * ramp_lag, rel=0.01)
    assert m["no_contact_ticks"] == 0 and m["coverage"] > 0.99
    trace = c["phase"] == "trace"
    rows = np.flatnonzero(trace)
    segments = np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1)
    assert len(segments) == 4
    f_err = c["f_n_true"] - c["f_des"]
    n_err = np.array([
        angle_between_deg(np.array([c[f"n_true_{a}"][k] for a in "xyz"]),
                          np.array([c[f"n_hat_{a}"][k] for a in "xyz"]))
        for k in rows
    ])  # fmt: skip
    n_err = dict(zip(rows.tolist(), n_err))
    first = segments[0]
    late = first[c["tick"][first] - c["tick"][first[0]] > 1500]  # the step's settled effect
    # measured: +0.197 N before the first lift; after each re-tare within 0.006 N
    assert abs(float(np.mean(f_err[late])) - 0.2) < 0.02
    for seg in segments[1:]:
        assert abs(float(np.mean(f_err[seg]))) < 0.02
        # measured: 0.07 N at most in the first half second as the speed ramps up, 0.16 N
        # where the press had left the force 0.04 N high (the trace's speed coming back at
        # once added 0.05-0.07 N; the touch-down pressed from 10 mm up at 2x f_des when the
        # contact test's filters still held the trace's force)
        assert float(np.max(np.abs(f_err[seg[: int(0.5 / sc.run.control_dt)]]))) < 0.25
        # measured: the normal within 0.03-0.16 deg in the first half second after touching
        # down
        head = seg[: int(0.5 / sc.run.control_dt)]
        assert max(n_err[k] for k in head) < 0.5
    # each touch-down presses like the first (measured: +0.33 N over f_des at most, each)
    press = np.flatnonzero(c["phase"] == "press")
    presses = np.split(press, np.flatnonzero(np.diff(press) > 1) + 1)
    assert len(presses) == 4
    peaks = [float(np.max(f_err[p])) for p in presses]
    assert max(peaks[1:]) < 1.5 * peaks[0] + 0.05, peaks
    from services.estimator.local import I_B

    # the local filter kept the part's height, slope, curvature, mu and give over each lift
    # and zeroed the sensor's drift at the re-tare
    assert len(kept) == 3
    for before, during in kept:
        assert np.array_equal(before[: I_B.start], during[: I_B.start])
        assert not during[I_B].any()


def test_the_force_window_shortens_with_the_planned_speed() -> None:
    """``controller.force_window`` (4 ms) at most, ``force_window_travel`` (0.2 mm) of travel
    at ``path.speed``: 2 ms at 100 mm/s, the full 4 ms at 15 mm/s; 0 travel: no bound."""
    from services.controller.core import force_window_s

    fast = load_scenario("sine_surface", ["path.speed=0.1"])
    assert force_window_s(fast) == pytest.approx(0.002)
    assert force_window_s(load_scenario("plate_line")) == pytest.approx(0.004)
    free = load_scenario("sine_surface", ["path.speed=0.1", "controller.force_window_travel=0"])
    assert force_window_s(free) == pytest.approx(0.004)


def _follow_joint_plan(lead: bool) -> tuple[float, float]:
    """robot_sim's servo (MuJoCo, the Panda) commanded at the control rate with a planned
    joint velocity that rises and falls (0.3 rad/s on every joint, sin^2 over 0.4 s, as the
    shoulder swings when the probe turns through a fillet), with or without
    :class:`ServoLead`: the worst joint error [rad] and tip error [m] against the plan."""
    from common.tool import ToolModel
    from services.controller.tasks import ServoLead

    sc = load_scenario("dome_arc", ["robot.workspace_margin=2.0"])
    sim, kin, tool = SimCore(sc), ArmKinematics(sc.probe), ToolModel(sc.probe)
    dt_c = sc.run.control_dt
    robot = sc.robot
    servo = ServoLead(
        kin, robot.servo_kp, robot.servo_kd, robot.armature, tool, sc.probe.length, dt_c
    )
    amplitude, duration = np.array([0.3, 0.3, -0.3, 0.3, 0.3, 0.3, 0.3]), 0.4
    q_plan = sim.state().q.copy()
    worst_q = worst_p = 0.0
    for k in range(int(0.8 / dt_c)):
        dq = amplitude * np.sin(np.pi * min(k * dt_c, duration) / duration) ** 2
        q = sim.state().q
        cmd = dq
        if lead:
            kin.update(q)
            J6 = kin.tip_jacobian()
            cmd = dq + servo(q, Jacobians(J6, J6[:3], J6[3:], kin.tip_pose()[1][:, 2]), dq)
        sim.step_period(cmd)
        q_plan = q_plan + dq * dt_c
        q = sim.state().q
        worst_q = max(worst_q, float(np.abs(q - q_plan).max()))
        worst_p = max(worst_p, float(np.linalg.norm(kin.forward(q)[0] - kin.forward(q_plan)[0])))
    return worst_q, worst_p


def _hold_under_a_rising_load(lead: bool) -> tuple[float, float]:
    """robot_sim's servo (MuJoCo, the Panda) holding the arm still, commanded at the control
    rate, while a force across the probe acts on its ball: 0 -> 2.5 N over 0.1 s, held 0.3 s
    (the friction mu f_n building as the ball starts to slide), with or without
    :class:`ServoLead` told the force: the ball's worst and last distance [m] from where it
    was held."""
    import mujoco

    from common.tool import ToolModel
    from services.controller.tasks import ServoLead

    sc = load_scenario("dome_arc", ["robot.workspace_margin=2.0"])
    sim, kin, tool = SimCore(sc), ArmKinematics(sc.probe), ToolModel(sc.probe)
    dt_c, robot = sc.run.control_dt, sc.robot
    servo = ServoLead(
        kin, robot.servo_kp, robot.servo_kd, robot.armature, tool, sc.probe.length, dt_c
    )
    m, d = sim.model, sim.data
    ball = int(m.geom_bodyid[m.geom("ball").id])
    q0 = sim.state().q.copy()
    kin.update(q0)
    p0, R0 = kin.tip_pose()
    across = perpendicular_basis(R0[:, 2])[:, 0]  # perpendicular to the probe's axis
    worst = last = 0.0
    for k in range(int(0.4 / dt_c)):
        f_w = 2.5 * min(k * dt_c / 0.1, 1.0) * across
        tip = d.site_xpos[m.site("ball_center").id]
        d.xfrc_applied[ball, :3] = f_w
        d.xfrc_applied[ball, 3:] = np.cross(tip - d.xipos[ball], f_w)  # the force at the tip
        q = sim.state().q
        cmd = np.zeros(7)
        if lead:
            kin.update(q)
            J6 = kin.tip_jacobian()
            J = Jacobians(J6, J6[:3], J6[3:], kin.tip_pose()[1][:, 2])
            cmd = servo(q, J, np.zeros(7), f_w, np.zeros(3))
        sim.step_period(cmd)
        last = float(np.linalg.norm(kin.forward(sim.state().q)[0] - p0))
        worst = max(worst, last)
    mujoco.mj_forward(m, d)
    return worst, last


def test_the_servo_lead_holds_the_ball_under_the_contact_s_force() -> None:
    """A force across the probe bends the arm through its joint servo's stiffness: 2.5 N
    at the ball moves it 0.55 mm (measured: worst 0.552, last 0.533 mm); told the force,
    ServoLead holds it within 0.01 mm (worst 0.0086 mm, last 0.03 um). Bounds: without, at
    least 0.2 mm (the simulated servo yields as a joint servo does); with, at least 20x
    less at worst and 300x less at the end."""
    yield_worst, yield_last = _hold_under_a_rising_load(lead=False)
    led_worst, led_last = _hold_under_a_rising_load(lead=True)
    assert yield_worst > 2e-4, yield_worst
    assert led_worst < yield_worst / 20.0, (yield_worst, led_worst)
    assert led_last < yield_last / 300.0, (yield_last, led_last)


def test_the_servo_lead_keeps_the_arm_on_an_accelerating_plan() -> None:
    """The joint servo trails an accelerating plan by M qdd / K (measured: 0.81 mrad, the
    tip 0.37 mm behind); led by ServoLead it follows within 0.22 mrad (tip 0.11 mm). Bounds:
    the lag without at least 0.5 mrad (the simulated servo lags as the real one does), with
    the lead at least 2.5x less on the joints and 2x less at the tip."""
    lag_q, lag_p = _follow_joint_plan(lead=False)
    led_q, led_p = _follow_joint_plan(lead=True)
    assert lag_q > 5e-4, lag_q
    assert led_q < lag_q / 2.5 and led_p < lag_p / 2.0, (lag_q, led_q, lag_p, led_p)


def test_the_surface_feedforward_keeps_the_motion_on_the_measured_surface() -> None:
    """Along the normal in use, the velocity that puts the tangential motion in the plane
    of the estimate's own normal; none where they agree or are far apart."""
    from services.controller.law import surface_feedforward

    n = np.array([0.0, 0.0, 1.0])
    v_t = np.array([0.02, 0.0, 0.0])  # m/s
    tilt = np.radians(2.0)
    n_fast = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])  # the surface rises along x
    v_ff = surface_feedforward(n, n_fast, v_t)
    assert abs(float(np.dot(v_t + v_ff, n_fast))) < 1e-15
    assert np.allclose(v_ff, [0.0, 0.0, 0.02 * np.tan(tilt)], atol=1e-15)
    assert not surface_feedforward(n, n, v_t).any()
    far = np.array([-np.sin(0.5), 0.0, np.cos(0.5)])  # 29 deg: not followed
    assert not surface_feedforward(n, far, v_t).any()
