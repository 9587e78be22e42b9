"""Pure controller core: hybrid force-motion control (eqs. 1-27) with probe alignment
(eqs. 39-49), on Pinocchio kinematics of the same Panda.

A lifecycle as in ros2_controllers: the constructor configures (gains, models, the phase
registry), :meth:`ControllerCore.activate` plans the approach from the arm's first state
(seconds of IK, before the loop), and :meth:`ControllerCore.update` runs one tick:

    sense   the tip's pose and Jacobian, the contact force (tared, the tool's weight and
            inertia removed), the ball centre with the tip's deflection, the estimate
    monitor faults no phase may ignore (:mod:`.monitors`)
    phase   the current phase's motion (:mod:`.phases`; the law in contact: :mod:`.law`)
    solve   joint velocities from the task stack (:mod:`.tasks`)
    emit    the command and the status

The normal in use (``task.normal_source``): the estimate, the nominal part's normal at the
desired point, or the first point's nominal normal held.
"""

from __future__ import annotations

import math

import numpy as np

from common.approach import path_targets
from common.config import Scenario
from common.geometry import angle_between_deg, cross3, norm3
from common.kinematics import ArmKinematics
from common.messages import (
    ControllerStatus,
    Estimate,
    JointVelocityCommand,
    PathMsg,
    RobotState,
    Setpoint,
    now_ns,
)
from common.surfaces import Surface
from common.tool import ComAcceleration, ToolModel, tip_deflection
from services.controller.law import HybridLaw, LowPass
from services.controller.monitors import CollisionMonitor, EstimateAgeMonitor, ForceMonitor
from services.controller.phases import CONTACT_FILTER_TAU, PHASES, Motion, Phase
from services.controller.reference import TraceReference
from services.controller.state import ControllerState, TickData
from services.controller.tasks import Jacobians, ServoLead, Solver

PREDICT_MAX_TICKS = 5  # the estimated normal is extrapolated this many ticks at most
TERMINAL = ("done", "failed")


def estimate_periods(scenario: Scenario) -> int:
    """How many control periods old the estimate a command takes is: ``run.estimate_lag``
    in lockstep (exactly), 1 in real time (the newest; usually the previous state's)."""
    return scenario.run.estimate_lag if scenario.mode == "lockstep" else 1


class NormalPredictor:
    """The estimated normal brought to the current tick: the estimate is of an older tick
    (run.estimate_lag periods in lockstep: the estimator runs beside the controller), so it
    is extrapolated along its own rate between the last two estimates (at most
    ``max_ticks``)."""

    def __init__(self, enabled: bool, max_ticks: int = PREDICT_MAX_TICKS) -> None:
        self.enabled = enabled
        self.max_ticks = max_ticks
        self._prev: tuple[int, np.ndarray] | None = None
        self._rate: np.ndarray | None = None

    def __call__(self, tick: int, est: Estimate | None) -> np.ndarray | None:
        if est is None:
            return None
        prev = self._prev
        if prev is None or est.tick > prev[0]:
            if prev is not None and est.tick > prev[0]:
                self._rate = (est.n_cmd - prev[1]) / (est.tick - prev[0])
            self._prev = (est.tick, est.n_cmd)
        if not self.enabled or self._rate is None:
            return est.n_cmd
        lag = min(tick - est.tick, self.max_ticks)
        if lag <= 0:
            return est.n_cmd
        n = est.n_cmd + lag * self._rate
        return n / norm3(n)


class ForceWindow:
    """The mean reading [N, N m; world] of the sensor samples of the last ``window_s``
    (every sample the states carried, one per servo tick, a held one as often as it is
    held): at a control rate below the sensor's the force loop then reads less of one
    sample's noise, at a lag of half the window."""

    def __init__(self, window_s: float, dt: float) -> None:
        self.ticks = max(1, int(round(window_s / dt)))
        # the window's samples, oldest first, in the last ``_count`` rows (a shifted buffer:
        # the same rows in the same order as a deque's, a fraction of its cost to average)
        self._buf = np.zeros((self.ticks, 6))
        self._count = 0

    def mean(self, state: RobotState) -> np.ndarray:
        samples = state.samples_wrench_w
        if self.ticks == 1 or len(samples) == 0:
            return state.wrench_w
        new = samples[-self.ticks :]
        k = len(new)
        buf = self._buf
        if k < self.ticks:
            buf[:-k] = buf[k:]
        buf[-k:] = new
        self._count = n = min(self._count + k, self.ticks)
        return np.add.reduce(buf[-n:], axis=0) / n  # np.mean's sum and division


def force_window_s(scenario: Scenario) -> float:
    """The force loop's window [s]: ``controller.force_window``, shortened to the time the
    probe takes to travel ``controller.force_window_travel`` at the planned ``path.speed``."""
    cfg = scenario.controller
    speed = scenario.path.speed
    if cfg.force_window_travel > 0.0 and speed > 0.0:
        return min(cfg.force_window, cfg.force_window_travel / speed)
    return cfg.force_window


class ControllerCore:
    def __init__(
        self,
        scenario: Scenario,
        start_point: np.ndarray,
        start_normal: np.ndarray,
        trace_duration: float | None = None,
    ) -> None:
        """Configure: ``start_point`` [m] and ``start_normal`` (world) of the path, and the
        trace's planned duration [s] (its time limit; None: none)."""
        self.sc = scenario
        self.cfg = cfg = scenario.controller
        self.dt = scenario.run.dt  # s, the servo tick: times are ticks x dt
        # s, the control period: what every per-update filter and integrator steps by
        self.dt_c = scenario.run.control_dt
        self.step_ticks = scenario.run.control_ticks
        self.kin = ArmKinematics(scenario.probe, scenario.robot.model)
        self.tool = ToolModel(scenario.probe)
        self._com_acc = ComAcceleration(self.tool, scenario.probe.length, self.dt, self.step_ticks)
        self._force_window = ForceWindow(force_window_s(scenario), self.dt)
        self.surface = Surface(scenario.workpiece)  # the nominal part: all the controller knows
        self.radius = scenario.probe.radius
        self.k_probe = scenario.probe.stiffness
        self.f_des = scenario.task.force
        self._mu = scenario.workpiece.friction  # the CAD's until measured
        self.normal_source = scenario.task.normal_source
        self.q0 = np.asarray(scenario.robot.q0, dtype=float)
        self.workspace_margin = scenario.robot.workspace_margin  # m: the robot's own box
        self.x0 = np.asarray(start_point, dtype=float)
        self.n0 = np.asarray(start_normal, dtype=float) / norm3(start_normal)
        self.x_standoff = self.x0 + self.n0 * (self.radius + cfg.approach_offset)  # eq. 8
        self.trace_limit = (
            1.2 * trace_duration + cfg.trace_time_margin if trace_duration is not None else None
        )
        self.st = ControllerState(
            retract_normal=self.n0, q_posture=self.q0.copy(), touch_point=self.x0.copy(),
            touch_normal=self.n0.copy(), touch_nominal=self.n0.copy(),
        )  # fmt: skip
        self.retare_s = np.zeros(0)  # m: where the trace lifts off for a re-tare
        # (ball centre, axis) along the path: the stand-off configuration must leave the
        # joints room for them (None: the configuration nearest the start)
        self.path_targets: list[tuple[np.ndarray, np.ndarray]] | None = None
        self.phases: dict[str, Phase] = {name: cls() for name, cls in PHASES.items()}
        # the force limit in contact: beyond it the probe is stuck or on the wrong side
        max_force = cfg.max_force or max(3.0 * self.f_des, self.f_des + 5.0)
        # an estimate is one control period old at best (the estimator runs beside); in
        # lockstep exactly run.estimate_lag periods
        self.estimate_periods = estimate_periods(scenario)
        self.estimate_lag = self.estimate_periods * self.dt_c - self.dt
        self.monitors = (
            CollisionMonitor(self.tool, self.dt_c), ForceMonitor(max_force),
            EstimateAgeMonitor(cfg.estimate_timeout + self.estimate_lag, self.dt),
        )  # fmt: skip
        self.f_contact = LowPass(CONTACT_FILTER_TAU, self.dt_c)
        self.f_settle = LowPass(cfg.settle_tau, self.dt_c)
        feedback_speed_max = max(0.5 * scenario.path.speed, 0.002)  # m/s
        self.law = HybridLaw(cfg, self.dt_c, self.f_des, feedback_speed_max)
        robot = scenario.robot
        lead = (
            ServoLead(self.kin, robot.servo_kp, robot.servo_kd, robot.armature, self.tool,
                      scenario.probe.length, self.dt_c)
            if cfg.servo_lead else None
        )  # fmt: skip
        self.solver = Solver(cfg, self.kin, self.radius, lead)
        self.reference = TraceReference(cfg, self.dt, self.dt_c, scenario.path.accel)
        self.predict = NormalPredictor(
            cfg.predict_estimate, max(PREDICT_MAX_TICKS, self.estimate_periods * self.step_ticks)
        )

    @classmethod
    def from_path(cls, scenario: Scenario, path: PathMsg) -> ControllerCore:
        """A controller that interpolates the planner's timed trajectory itself (no per-tick
        setpoint messages)."""
        core = cls(scenario, path.points[0], path.start_normal, path.duration)
        core.reference.follow(path)
        core.retare_s = np.asarray(path.retare_s, dtype=float).copy()
        core.path_targets = path_targets(path.points, path.normals, core.radius)
        return core

    # --- the phase machine ------------------------------------------------------------------
    @property
    def phase(self) -> str:
        return self.st.phase

    @phase.setter
    def phase(self, name: str) -> None:  # tests put the controller in a phase
        self.st.phase = name

    @property
    def current(self) -> Phase:
        return self.phases[self.st.phase]

    def phase_object(self, name: str) -> Phase:
        return self.phases[name]

    @property
    def fault(self) -> str:
        return self.st.fault

    @property
    def trace_tick(self) -> int:
        return self.st.trace_tick

    @trace_tick.setter
    def trace_tick(self, tick: int) -> None:
        self.st.trace_tick = tick

    @property
    def offset_s(self) -> np.ndarray:
        return self.st.offset_s

    @property
    def force_noise(self) -> float:
        return self.st.force_noise

    def enter(self, phase: str, tick: int) -> None:
        self.st.phase = phase
        self.st.phase_tick = tick

    def elapsed(self, tick: int) -> float:
        return (tick - self.st.phase_tick) * self.dt

    def fail(self, tick: int, reason: str, x_ee: np.ndarray, n: np.ndarray) -> None:
        """Record the fault; retract along ``n`` if the probe may touch the part (also from
        a retract that is itself pressing too hard), else stop."""
        st = self.st
        if st.fault:
            return
        st.fault = reason
        if self.current.in_contact:
            st.retract_from = x_ee.copy()
            st.retract_normal = np.asarray(n, dtype=float).copy()
            self.enter("retract", tick)
        else:
            self.enter("failed", tick)

    def joint_at_limit(self, q: np.ndarray) -> str:
        margin = np.minimum(q - self.kin.q_min, self.kin.q_max - q)
        j = int(np.argmin(margin))
        return f"joint {j + 1} is {math.degrees(margin[j]):.1f} deg from its limit"

    def filtered_threshold(self, tau: float) -> float:
        """Noise of the normal force after a low-pass of ``tau`` [s], in N (white noise)."""
        if tau <= 0:
            return self.st.force_noise
        return self.st.force_noise * math.sqrt(self.dt_c / (2.0 * tau))

    # --- lifecycle --------------------------------------------------------------------------
    def activate(self, q: np.ndarray) -> None:
        """Plan the approach from the arm's configuration ``q`` [rad] (seconds of IK): a node
        calls it on the first state, before its loop, so the plan never holds up a tick;
        otherwise the first tick of the approach does."""
        self.phases["approach"].prepare(self, q)  # type: ignore[attr-defined]

    def update(
        self, state: RobotState, est: Estimate | None, sp: Setpoint | None = None
    ) -> tuple[JointVelocityCommand, ControllerStatus]:
        """Command and status of ``state.tick`` from the newest estimate (``est``: that of
        the state ``run.estimate_lag`` periods before in lockstep, the newest in real time;
        None before the first) and the setpoint (from the trajectory when none is given;
        only the trace uses it)."""
        s = self._sense(state, est, sp)
        self._monitor(s, est)
        self._reference(s)
        motion = self.current.run(self, s)
        if self.st.phase in TERMINAL:
            motion = Motion(np.zeros(7), np.zeros(3), np.zeros(3))
        dq = motion.dq_joint if motion.dq_joint is not None else self._solve(s, motion)
        return self._emit(state, s, motion, dq)

    # --- the tick's stages ------------------------------------------------------------------
    def _sense(self, state: RobotState, est: Estimate | None, sp: Setpoint | None) -> TickData:
        cfg, st, tick = self.cfg, self.st, state.tick
        # the robot held the arm (a stale-command stop): it did not execute our commands, so
        # neither the integrators nor the trajectory clock may run on meanwhile; an estimate
        # late by more than estimate_hold in the trace holds the motion too
        age = (tick - (est.tick if est is not None else -1)) * self.dt
        st.estimate_held = st.phase == "trace" and age - self.estimate_lag > cfg.estimate_hold
        st.robot_held = state.stale or st.estimate_held
        if sp is None and self.reference.trajectory is not None and st.phase == "trace":
            sp = self.reference.setpoint(tick, st.trace_tick, st.robot_held)
        q = state.q
        self.kin.update(q)
        p_tip, R_tip = self.kin.tip_pose()
        J6 = self.kin.tip_jacobian()
        J = Jacobians(J6, J6[:3], J6[3:], R_tip[:, 2])  # a: the probe axis n_ee (world)
        tared = st.phase not in ("approach", "tare")
        acc = self._com_acc.update(tick, state.tip_pos_w, state.tip_rot_w) if cfg.inertia else None
        wrench_w = self._force_window.mean(state)
        f_s = self.tool.surface_force_w(wrench_w, state.tip_rot_w, st.offset_s, acc)
        # before the tare the reading holds the unknown offset: no deflection estimate
        deflection = (
            tip_deflection(f_s, J.a, self.k_probe) if (cfg.compensate_deflection and tared) else 0.0
        )
        x_ee = p_tip - deflection * J.a  # ball centre estimate
        if est is not None and est.valid and est.mu_bar > 0.0:
            self._mu = float(est.mu_bar)  # the friction the estimator measures
        n_fast = est.n_hat if est is not None else None
        return TickData(tick, state, q, J, f_s, x_ee, self.predict(tick, est), n_fast, sp)

    def _monitor(self, s: TickData, est: Estimate | None) -> None:
        n = self.current.normal(self, s.est_n, s.sp)
        for monitor in self.monitors:  # the first fault ends the checks
            if self.st.fault:
                return
            fault = monitor.check(self.st.phase, s, est)
            if fault is not None:
                self.fail(s.tick, fault.reason, s.x_ee, n if fault.away is None else fault.away)

    def _reference(self, s: TickData) -> None:
        """The normal in use (a fault may have changed the phase), the contact point and
        the setpoint of this tick."""
        s.n = n = self.current.normal(self, s.est_n, s.sp)
        s.x_cnt_hat = s.x_ee + ToolModel.lever(n, self.radius)  # eq. 6 with d = -r
        s.f_n = float(np.dot(s.f_s, n))
        s.in_trace = in_trace = self.st.phase == "trace" and s.sp is not None
        self.reference.update_feedforward(s.sp if in_trace else None)
        s.x_des = s.sp.x_des if in_trace else self.st.touch_point  # type: ignore[union-attr]
        held = self.st.estimate_held
        s.v_path = s.sp.v_des if in_trace and not held else np.zeros(3)  # type: ignore[union-attr]

    def _solve(self, s: TickData, motion: Motion) -> np.ndarray:
        phase = self.st.phase
        n_align = self.st.touch_normal if phase in ("approach", "seek", "press") else s.n
        load = self._load(s) if self.cfg.servo_lead_load else None
        return self.solver.solve(
            s.q, s.J, s.n, motion.v_total, n_align, self.st.q_posture, self.reference.omega_ff,
            phase, s.v_path, load,
        )  # fmt: skip

    def _load(self, s: TickData) -> tuple[np.ndarray, np.ndarray]:
        """The part's force on the probe [N, world] the servo lead leads the joints' yield
        to, and its lever from the tip [m, world]: the model's, not the reading's (the set
        force along the normal in use and Coulomb's friction against the planned slip, mu
        the estimator's): led from the measured force, the lead closed a loop through the
        contact's own stiffness where the ball sticks, which at 10-15 N stirred the motion
        (generator seed 31 at 15 N: the estimate 0.6 -> 2.1 deg)."""
        f = self.law.f_des * s.n
        speed = norm3(s.v_path)
        if speed > 1e-9:
            f = f - (self._mu * self.law.f_des / speed) * s.v_path
        return f, s.x_cnt_hat - s.x_ee

    def _emit(
        self, state: RobotState, s: TickData, motion: Motion, dq: np.ndarray
    ) -> tuple[JointVelocityCommand, ControllerStatus]:
        # Commanded velocity of the probe's material point at the contact: the ball centre's
        # velocity plus the slip that rotating the probe about it causes (docs/design.md).
        n, Jv, Jw = s.n, s.J.Jv, s.J.Jw
        lever = ToolModel.lever(n, self.radius)
        v_contact = motion.v_des + cross3(Jw @ dq, lever)
        # Measured velocity of the same point, from the measured joint velocities.
        v_measured = Jv @ state.dq + cross3(Jw @ state.dq, lever)
        st, sp = self.st, s.sp
        cmd = JointVelocityCommand(tick=s.tick, stamp=state.stamp, wall_ns=now_ns(), dq=dq)
        status = ControllerStatus.unchecked(
            tick=s.tick, stamp=state.stamp, wall_ns=now_ns(), phase=st.phase,
            v_des=motion.v_des, v_cmd=motion.v_total, n_used=np.asarray(n, dtype=float).copy(),
            x_des=np.asarray(s.x_des, dtype=float).copy(), x_cnt_hat=s.x_cnt_hat,
            v_contact=v_contact, v_measured=v_measured, f_des=self.f_des,
            trace_tick=st.trace_tick, alignment_deg=angle_between_deg(s.J.a, -np.asarray(n)),
            wrench_offset_s=st.offset_s.copy(), fault=st.fault,
            n_nom=np.asarray(sp.n_nom if s.in_trace else st.touch_nominal, dtype=float).copy(),  # type: ignore[union-attr]
        )  # fmt: skip
        return cmd, status
