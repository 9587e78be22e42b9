"""Pure controller core: hybrid force-motion control (eqs. 1-27) with null-space probe
alignment (eqs. 39-49), on Pinocchio kinematics of the same Panda.

Phases, each with a limit, so none can hang (a phase that cannot complete sets ``fault``,
retracts if the probe may touch the part, and ends in ``failed``):

- ``approach``: a joint-space move to the stand-off configuration (limit-aware IK of the
  first path point plus the stand-off d along the nominal normal, eqs. 5-8; via a clearance
  point when the straight joint path would pass near the part), then a short Cartesian
  fine approach. Joint space is a box, so the move stays inside the joint limits.
- ``tare``: held still in the air; the sensor offset is measured with the tool's weight
  removed for the current orientation (:class:`common.tool.Tare`) and subtracted from then on;
  the readings' spread gives the sensor noise used by the thresholds below.
- ``seek``: admittance along -N until the (lightly filtered) normal force exceeds the contact
  threshold, within ``seek_distance`` beyond the nominal surface.
- ``press``: hold the point until the low-passed normal force stays within the tolerance for
  ``settle_time``.
- ``trace``: hybrid force-motion along the path, until the planner says done.
- ``retract``: along the normal, then ``done`` (or ``failed`` after a fault).

The control law in contact, with n the normal in use (``task.normal_source``: the estimate,
the nominal part's normal at the desired point, or the first point's nominal normal held):
    Omega_f = n n^T, Omega_m = I - Omega_f                              (eqs. 9, 10)
    x_cnt_hat = x_ee - r n            x_ee: ball centre with the tip deflection   (eq. 6)
    e_m = Omega_m (x_cnt_des - x_cnt_hat)                              (eqs. 7, 8, 23)
    v_des = v_path + K_ee e_m         unprojected: Algorithm 1's v_hat             (eq. 3)
    v_adm = -K_adm (f_des - f_n) n                                     (eqs. 11, 12)
    v_cmd = Omega_m v_des + Omega_f v_adm                              (eq. 24)
    xi_m = K_i Omega_m int(e_m)       precision term, integral reading of eq. 17
    xi_f = K_f Omega_f e_f,  e_f = -K_adm int(f_des - f_n) n           (eqs. 19, 22)
    dq = J^+ (v_cmd + xi_m + xi_f) + (I - J^+ J) rho                   (eq. 25)
    rho = alpha grad g + posture,  grad g = -J_w^T [n_ee]x n                 (eqs. 39, 49)
Readings of the ambiguous parts (paper-notes 1, 6, 7): the position error is fed back once,
inside v_des; e_f is the admittance's integrated position offset (integral force action);
K_adm = 0.01 (m/s)/N; J_w and n_ee in the world frame (LOCAL_WORLD_ALIGNED).
"""

from __future__ import annotations

import math

import numpy as np

from common.approach import JointMove, plan_approach
from common.config import Scenario
from common.errors import KinematicsError
from common.geometry import angle_between_deg, cross3, norm3, perpendicular_basis, skew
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
from common.tool import ComAcceleration, Tare, ToolModel
from common.trajectory import Trajectory

MAX_TIP_SPEED = 0.1  # m/s, cap on the Cartesian command
FORCE_INTEGRAL_MAX = 2.0  # N s
POSITION_INTEGRAL_MAX = 2e-4  # m s
JOINT_TRACK_GAIN = 10.0  # 1/s, joint-space approach: feedback on the reference
CONTACT_FILTER_TAU = 0.01  # s, low-pass of the normal force for the contact test
LIMIT_ZONE = 0.15  # rad from a joint limit where the null-space term pushes away from it
LIMIT_GAIN = 2.0  # 1/s
RETRACT_TOLERANCE = 5e-4  # m
ALIGN_DAMPING = 0.02  # damped least squares of the alignment task (rad/s scale)
COLLISION_FORCE = 5.0  # N: a change of the reading this large in the approach is a collision
COLLISION_REF_TICKS = 100  # the approach's reference reading is taken after this many ticks
COLLISION_TAU = 0.03  # s, low-pass of the reading for the collision test
PREDICT_MAX_TICKS = 5  # the estimated normal is extrapolated this many ticks at most


def inv_sym3(m: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 3x3 matrix by cofactors (a third of what
    ``np.linalg.inv`` costs at this size; the damped J J^T of the task is never singular)."""
    (a, b, c), (_, d, e), (_, _, f) = m.tolist()
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    inv_det = 1.0 / (a * A + b * B + c * C)
    return np.array([[A, B, C], [B, D, E], [C, E, F]]) * inv_det


def inv_sym2(m: np.ndarray, damping2: float) -> np.ndarray:
    """(m + damping2 I)^-1 of a symmetric 2x2 matrix, closed form."""
    (a, b), (_, c) = m.tolist()
    a += damping2
    c += damping2
    inv_det = 1.0 / (a * c - b * b)
    return np.array([[c, -b], [-b, a]]) * inv_det


class LowPass:
    """First-order low-pass of a scalar (time constant ``tau`` [s], step ``dt``)."""

    def __init__(self, tau: float, dt: float) -> None:
        self.a = dt / (tau + dt) if tau > 0 else 1.0
        self.value: float | None = None

    def __call__(self, x: float) -> float:
        self.value = x if self.value is None else self.value + self.a * (x - self.value)
        return self.value

    def reset(self, x: float | None = None) -> None:
        self.value = x


class ControllerCore:
    def __init__(
        self,
        scenario: Scenario,
        start_point: np.ndarray,
        start_normal: np.ndarray,
        trace_duration: float | None = None,
    ) -> None:
        self.sc = scenario
        self.cfg = cfg = scenario.controller
        self.dt = scenario.run.dt
        self.kin = ArmKinematics(scenario.probe)
        self.tool = ToolModel(scenario.probe)
        self._com_acc = ComAcceleration(self.tool, scenario.probe.length, self.dt)
        self.surface = Surface(scenario.workpiece)  # the nominal part: all the controller knows
        self.radius = scenario.probe.radius
        self.k_probe = scenario.probe.stiffness
        self.f_des = scenario.task.force
        self.normal_source = scenario.task.normal_source
        self.q0 = np.asarray(scenario.robot.q0, dtype=float)
        self.q_posture = self.q0.copy()
        self.x0 = np.asarray(start_point, dtype=float)
        self.n0 = np.asarray(start_normal, dtype=float) / norm3(start_normal)
        self.x_standoff = self.x0 + self.n0 * (self.radius + cfg.approach_offset)  # eq. 8
        self.trace_limit = (
            1.2 * trace_duration + cfg.trace_time_margin if trace_duration is not None else None
        )
        self.phase = "approach"
        self.fault = ""
        self.trace_tick = -1
        self._phase_tick = 0
        self._move: JointMove | None = None
        self._hold_q: np.ndarray | None = None
        self._tare = Tare(self.tool)
        self._approach_ref_s: np.ndarray | None = None  # reading minus weight at the start
        self._load_lp: np.ndarray | None = None  # low-passed reading minus weight [N]
        self._first_tick = 0
        self._a_collision = self.dt / (COLLISION_TAU + self.dt)
        # the force limit in contact: beyond it the probe is stuck or on the wrong side
        self.max_force = cfg.max_force or max(3.0 * self.f_des, self.f_des + 5.0)
        self.offset_s = np.zeros(6)
        self.force_noise = 0.0  # N, per-axis sensor noise measured at the tare
        self._f_contact = LowPass(CONTACT_FILTER_TAU, self.dt)
        self._f_settle = LowPass(cfg.settle_tau, self.dt)
        self._settled_since = -1
        self._f_int = 0.0
        self._e_int = np.zeros(3)
        self._retract_from: np.ndarray | None = None
        self._retract_normal = self.n0
        self._seek_from: np.ndarray | None = None
        self._omega_ff = np.zeros(3)  # rad/s, the nominal normal's turn rate (feed-forward)
        self._traj_time: float | None = None  # s into the trajectory of this tick's setpoint
        self._align_half_t = 0.0  # s, half the feed-forward's window (set with the trajectory)
        self._n_nom_prev: np.ndarray | None = None
        self._eye = np.eye(3)
        self._eye6 = np.eye(6)
        self._eye7 = np.eye(7)
        self._inv_dq_max = 1.0 / self.kin.dq_max
        self.feedback_speed_max = max(0.5 * scenario.path.speed, 0.002)  # m/s
        self._lambda2 = cfg.damping**2

    # --- phase machine ---------------------------------------------------------------------
    def _enter(self, phase: str, tick: int) -> None:
        self.phase = phase
        self._phase_tick = tick

    def _elapsed(self, tick: int) -> float:
        return (tick - self._phase_tick) * self.dt

    def _fail(self, tick: int, reason: str, x_ee: np.ndarray, n: np.ndarray) -> None:
        """Record the fault; retract along ``n`` if the probe may touch the part (also from a
        retract that is itself pressing too hard), else stop."""
        if self.fault:
            return
        self.fault = reason
        if self.phase in ("seek", "press", "trace", "retract"):
            self._retract_from = x_ee.copy()
            self._retract_normal = np.asarray(n, dtype=float).copy()
            self._enter("retract", tick)
        else:
            self._enter("failed", tick)

    def _joint_at_limit(self, q: np.ndarray) -> str:
        margin = np.minimum(q - self.kin.q_min, self.kin.q_max - q)
        j = int(np.argmin(margin))
        return f"joint {j + 1} is {math.degrees(margin[j]):.1f} deg from its limit"

    # --- approach --------------------------------------------------------------------------
    def _plan_approach(self, q: np.ndarray) -> JointMove:
        """Joint-space move from ``q`` to the stand-off configuration (KinematicsError if
        the stand-off pose is unreachable or no path clear of the part is found)."""
        move = plan_approach(
            self.kin, self.surface, q, self.x_standoff, self.n0, self.radius,
            self.cfg.approach_offset, self.cfg.approach_speed,
        )  # fmt: skip
        self.q_posture = move.waypoints[-1].copy()  # the posture the trace starts from
        return move

    _plan_error = ""
    _time_debt_ticks = 0.0  # trace ticks the trajectory clock was held back (arm behind)
    _robot_held = False
    _estimate_held = False  # the motion is held for a late estimate (controller.estimate_hold)
    _last_tick = -1

    def _trajectory_setpoint(self, tick: int) -> Setpoint:
        """The trajectory's setpoint for ``tick`` on a clock that stands still while the
        robot holds the arm (a stale-command stop: a paused or late service; the ticks this
        controller did not see because it was itself paused count too), so the trace
        resumes from where the arm is instead of chasing where the clock says. In a normal
        trace the clock is the tick count, exactly. (A clock slowed by the measured lag was
        tried: a biased contact estimate, e.g. a fixed normal, reads as lag and stalled it.)"""
        assert self.trajectory is not None
        if self._robot_held and self._last_tick >= 0:
            self._time_debt_ticks += max(tick - self._last_tick, 1)
        self._last_tick = tick
        t = (tick - self.trace_tick) * self.dt
        if self._time_debt_ticks:
            t -= self._time_debt_ticks * self.dt
        self._traj_time = t
        return self.trajectory.setpoint_at(tick, t)

    def prepare(self, q: np.ndarray) -> None:
        """Plan the approach from the arm's configuration ``q`` [rad] (seconds of IK): a node
        calls it on the first state, before its loop, so the plan never holds up a tick;
        otherwise the first tick of the approach does."""
        if self._move is not None or self._plan_error:
            return
        try:
            self._move = self._plan_approach(np.asarray(q, dtype=float))
        except KinematicsError as exc:
            self._plan_error = str(exc)

    # --- one tick --------------------------------------------------------------------------
    @classmethod
    def from_path(cls, scenario: Scenario, path: PathMsg) -> ControllerCore:
        """A controller that interpolates the planner's timed trajectory itself (no per-tick
        setpoint messages): ``step(state, est)``."""
        core = cls(scenario, path.points[0], path.start_normal, path.duration)
        core.trajectory = Trajectory(path, scenario.run.dt)
        v_top = float(np.max(path.v)) if len(path.v) else 0.0
        if v_top > 0:
            core._align_half_t = 0.5 * scenario.controller.align_window / v_top
        return core

    trajectory: Trajectory | None = None

    def step(
        self, state: RobotState, est: Estimate | None, sp: Setpoint | None = None
    ) -> tuple[JointVelocityCommand, ControllerStatus]:
        """Command and status of ``state.tick`` from the newest estimate (``est``: Estimate
        of tick k-1 in lockstep, the newest in real time; None before the first) and the
        setpoint (from the trajectory when none is given; only the trace phase uses it)."""
        cfg = self.cfg
        tick = state.tick
        # the robot held the arm (a stale-command stop): it did not execute our commands, so
        # neither the integrators nor the trajectory clock may run on meanwhile
        # an estimate late by more than estimate_hold in the trace holds the motion too
        age = (tick - (est.tick if est is not None else -1)) * self.dt
        self._estimate_held = self.phase == "trace" and age > cfg.estimate_hold
        self._robot_held = state.stale or self._estimate_held
        if sp is None and self.trajectory is not None and self.phase == "trace":
            sp = self._trajectory_setpoint(tick)
        q = state.q
        self.kin.update(q)
        p_tip, R_tip = self.kin.tip_pose()
        J6 = self.kin.tip_jacobian()
        Jv, Jw = J6[:3], J6[3:]
        a = R_tip[:, 2]  # probe axis n_ee, flange -> tip (world)
        tared = self.phase not in ("approach", "tare")
        acc = self._com_acc.update(tick, state.tip_pos_w, state.tip_rot_w) if cfg.inertia else None
        f_s = self.tool.surface_force_w(state.wrench_w, state.tip_rot_w, self.offset_s, acc)
        # before the tare the reading holds the unknown offset: no deflection estimate
        deflection = (
            -float(np.dot(f_s, a)) / self.k_probe if (cfg.compensate_deflection and tared) else 0.0
        )
        x_ee = p_tip - deflection * a  # ball centre estimate

        est_n = self._predicted_normal(tick, est)
        n = self._normal_in_use(est_n, sp)
        self._check_force(tick, state, f_s, x_ee, n)
        self._check_estimate_age(tick, est, x_ee, n)
        n = self._normal_in_use(est_n, sp)  # a fault may have changed the phase
        x_cnt_hat = x_ee + ToolModel.lever(n, self.radius)  # eq. 6 with d = -r
        f_n = float(np.dot(f_s, n))
        in_trace = self.phase == "trace" and sp is not None
        self._update_feedforward(sp if in_trace else None)
        x_des = sp.x_des if in_trace else self.x0
        v_path = sp.v_des if in_trace and not self._estimate_held else np.zeros(3)

        dq_joint: np.ndarray | None = None  # a joint-space command (approach, tare)
        v_des = np.zeros(3)
        v_total = np.zeros(3)
        if self.phase == "approach":
            dq_joint, v_des = self._approach(tick, q, x_ee, a)
            v_total = v_des
        elif self.phase == "tare":
            dq_joint = self._tare_step(tick, q, state)
        elif self.phase in ("seek", "press", "trace"):
            v_des, v_total = self._contact_law(tick, n, x_des, x_cnt_hat, v_path, f_n, x_ee, sp)
        elif self.phase == "retract":
            v_des = self._retract_velocity(tick, x_ee, n)
            v_total = v_des

        if self.phase in ("done", "failed"):
            dq = np.zeros(7)
            v_total = np.zeros(3)
            v_des = np.zeros(3)
        elif dq_joint is not None:
            dq = dq_joint
        else:
            dq = self._solve(q, J6, Jv, Jw, a, n, v_total)
        # Commanded velocity of the probe's material point at the contact: the ball centre's
        # velocity plus the slip that rotating the probe about it causes (paper-notes 5).
        lever = ToolModel.lever(n, self.radius)
        omega = Jw @ dq
        v_contact = v_des + cross3(omega, lever)
        # Measured velocity of the same point, from the measured joint velocities.
        v_measured = Jv @ state.dq + cross3(Jw @ state.dq, lever)
        cmd = JointVelocityCommand(tick=tick, stamp=state.stamp, wall_ns=now_ns(), dq=dq)
        status = ControllerStatus.unchecked(
            tick=tick, stamp=state.stamp, wall_ns=now_ns(), phase=self.phase, v_des=v_des,
            v_cmd=v_total, n_used=np.asarray(n, dtype=float).copy(),
            x_des=np.asarray(x_des, dtype=float).copy(), x_cnt_hat=x_cnt_hat,
            v_contact=v_contact, v_measured=v_measured, f_des=self.f_des,
            trace_tick=self.trace_tick,
            alignment_deg=angle_between_deg(a, -np.asarray(n)),
            wrench_offset_s=self.offset_s.copy(), fault=self.fault,
            n_nom=np.asarray(sp.n_nom if in_trace else self.n0, dtype=float).copy(),
        )  # fmt: skip
        return cmd, status

    def _update_feedforward(self, sp: Setpoint | None) -> None:
        """omega_ff = n x dn/dt of the nominal normal along the path (zero out of the trace).

        With the trajectory at hand, dn/dt is the central difference of its normal over the
        time the path's top speed takes for ``controller.align_window`` metres (0.33 s for
        5 mm at 15 mm/s, 50 ms at 100 mm/s): the turn averaged over the window, exact on a
        steady turn, and a ramp that starts half a window early where the part's curvature
        steps (a fillet meeting a flat: G1, not G2), so the wrist is not asked for a
        velocity step."""
        if sp is None:
            self._omega_ff = np.zeros(3)
            self._n_nom_prev = None
            self._traj_time = None
            return
        target: np.ndarray | None = None
        traj = self.trajectory
        if traj is not None and self._traj_time is not None and self._align_half_t > 0:
            t0 = max(self._traj_time - self._align_half_t, 0.0)
            t1 = min(self._traj_time + self._align_half_t, traj.duration)
            if t1 > t0:
                n0 = traj.sample(traj.profile.at(t0)[0])[2]
                n1 = traj.sample(traj.profile.at(t1)[0])[2]
                target = cross3(sp.n_nom, (n1 - n0) / (t1 - t0))
        elif self._n_nom_prev is not None:
            target = cross3(sp.n_nom, (sp.n_nom - self._n_nom_prev) / self.dt)
        if target is not None:
            # bounded angular acceleration: a curvature step (a fillet's tangent edges, G1
            # but not G2) would otherwise ask the wrist for a velocity step
            step = target - self._omega_ff
            limit = self.cfg.align_accel * self.dt
            norm = norm3(step)
            self._omega_ff = target if norm <= limit else self._omega_ff + step * (limit / norm)
        self._n_nom_prev = np.asarray(sp.n_nom, dtype=float).copy()

    def _check_estimate_age(
        self, tick: int, est: Estimate | None, x_ee: np.ndarray, n: np.ndarray
    ) -> None:
        """In contact the estimate must be fresh: an estimator that stalled or died ends the
        trace (retract), named, instead of the probe following a frozen normal."""
        if self.fault or self.phase not in ("seek", "press", "trace"):
            return
        age = (tick - (est.tick if est is not None else -1)) * self.dt
        if age > self.cfg.estimate_timeout:
            self._fail(
                tick, f"{self.phase}: no estimate for {age * 1e3:.0f} ms "
                f"(controller.estimate_timeout {self.cfg.estimate_timeout * 1e3:.0f} ms): the "
                "estimator stalled", x_ee, n,
            )  # fmt: skip

    def _check_force(
        self, tick: int, state: RobotState, f_s: np.ndarray, x_ee: np.ndarray, n: np.ndarray
    ) -> None:
        """Faults no phase may ignore: a collision on the way in (the untared reading moved
        by more than COLLISION_FORCE since the approach began), a contact force beyond
        ``max_force`` (stuck, or touching the part from the wrong side). The retract then
        goes along the measured force: away from whatever pushes the probe."""
        if self.fault:
            return
        if self.phase in ("approach", "tare"):
            # low-passed: an inertial spike (a stale-command stop decelerates the probe at
            # up to ~100 m/s^2 for a tick or two) is not a collision; a contact persists
            load = (state.wrench_s - self.tool.weight_load_s(state.tip_rot_w))[:3]
            if self._load_lp is None:
                self._load_lp = load.copy()
                self._first_tick = tick
            self._load_lp += self._a_collision * (load - self._load_lp)
            if self._approach_ref_s is None:
                # the reference: after the start-up transient (the arm settling on its
                # servo, the tip spring on its stop)
                if tick - self._first_tick >= COLLISION_REF_TICKS:
                    self._approach_ref_s = self._load_lp.copy()
                return
            change = float(np.linalg.norm(self._load_lp - self._approach_ref_s))
            if change > COLLISION_FORCE:
                self._fail(tick, f"{self.phase}: unexpected contact ({change:.1f} N) before "
                           "the stand-off point", x_ee, n)  # fmt: skip
            return
        if self.phase in ("seek", "press", "trace", "retract"):
            f = norm3(f_s)
            if f > self.max_force:
                away = f_s / f
                self._fail(tick, f"{self.phase}: contact force {f:.1f} N over the limit "
                           f"{self.max_force:.1f} N", x_ee, away)  # fmt: skip

    def _predicted_normal(self, tick: int, est: Estimate | None) -> np.ndarray | None:
        """The estimated normal brought to ``tick``: the estimate is of an older tick (k-1 in
        lockstep, the estimator runs beside the controller), so it is extrapolated along its
        own rate between the last two estimates (at most PREDICT_MAX_TICKS ahead)."""
        if est is None:
            return None
        prev = self._est_prev
        if prev is None or est.tick > prev[0]:
            if prev is not None and est.tick > prev[0]:
                self._est_rate = (est.n_hat - prev[1]) / (est.tick - prev[0])
            self._est_prev = (est.tick, est.n_hat)
        if not self.cfg.predict_estimate or self._est_rate is None:
            return est.n_hat
        lag = min(tick - est.tick, PREDICT_MAX_TICKS)
        if lag <= 0:
            return est.n_hat
        n = est.n_hat + lag * self._est_rate
        return n / norm3(n)

    _est_prev: tuple[int, np.ndarray] | None = None
    _est_rate: np.ndarray | None = None

    def _normal_in_use(self, est_n: np.ndarray | None, sp: Setpoint | None) -> np.ndarray:
        """The normal N of eq. 13 for this tick (``est_n``: the estimate brought to it)."""
        if self.phase == "trace":
            if self.normal_source == "estimate" and est_n is not None:
                return est_n
            if self.normal_source == "nominal" and sp is not None:
                return sp.n_nom
            return self.n0
        if self.phase in ("retract", "done", "failed"):
            return self._retract_normal
        return self.n0

    def _approach(
        self, tick: int, q: np.ndarray, x_ee: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """Joint-space move, then the Cartesian fine approach (returns dq or None, v_des)."""
        cfg = self.cfg
        if self._move is None:
            self.prepare(q)
        if self._move is None:
            self._fail(tick, f"approach: the stand-off pose is unreachable ({self._plan_error})",
                       x_ee, a)  # fmt: skip
            return np.zeros(7), np.zeros(3)
        t = self._elapsed(tick)
        e = self.x_standoff - x_ee
        if t < self._move.duration:
            q_ref, dq_ref = self._move.at(t + self.dt)
            return dq_ref + JOINT_TRACK_GAIN * (q_ref - q), np.zeros(3)
        v_des = cfg.k_ee * e
        speed = norm3(v_des)
        if speed > cfg.approach_speed:
            v_des *= cfg.approach_speed / speed
        aligned = angle_between_deg(a, -self.n0) < 0.5
        if norm3(e) < cfg.approach_tolerance and aligned:
            self._hold_q = q.copy()
            self._enter("tare" if cfg.tare else "seek", tick)
            self._seek_from = x_ee.copy()
        elif t > max(cfg.approach_time_max, self._move.duration + 5.0):
            self._fail(
                tick, f"approach: stopped {norm3(e) * 1e3:.1f} mm from the stand-off point "
                f"after {t:.1f} s ({self._joint_at_limit(q)})", x_ee, self.n0,
            )  # fmt: skip
        return None, v_des

    def _tare_step(self, tick: int, q: np.ndarray, state: RobotState) -> np.ndarray:
        """Hold still; average the readings from half ``tare_time`` on, until ``tare_time``
        and until the offset's standard error is within ``tare_tolerance`` (a noisy or
        slow sensor averages longer), at most until ``tare_time_max``."""
        cfg = self.cfg
        t = self._elapsed(tick)
        if t >= 0.5 * cfg.tare_time:
            self._tare.add(state.wrench_s, state.tip_rot_w)
        if (
            t >= cfg.tare_time
            and self._tare.count > 0
            and (t >= cfg.tare_time_max or self._tare.standard_error <= cfg.tare_tolerance)
        ):
            self.offset_s = self._tare.offset_s
            self.force_noise = self._tare.force_noise
            self._enter("seek", tick)
        assert self._hold_q is not None
        return JOINT_TRACK_GAIN * (self._hold_q - q)

    def _filtered_threshold(self, tau: float) -> float:
        """Noise of the normal force after a low-pass of ``tau`` [N] (white noise)."""
        if tau <= 0:
            return self.force_noise
        return self.force_noise * math.sqrt(self.dt / (2.0 * tau))

    def _contact_law(
        self, tick: int, n: np.ndarray, x_des: np.ndarray, x_cnt_hat: np.ndarray,
        v_path: np.ndarray, f_n: float, x_ee: np.ndarray, sp: Setpoint | None,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Seek, press and trace: the hybrid law; returns (v_des, v_total)."""
        cfg = self.cfg
        Omega_f = n[:, None] * n[None, :]
        Omega_m = self._eye - Omega_f
        e_m = Omega_m @ (x_des - x_cnt_hat)
        # the position feedback's own speed is capped: after a hold it closes the gap at
        # most at half the path speed, no lurch (a normal trace needs ~0.2 mm/s of it)
        fb = cfg.k_ee * e_m
        fb_speed = norm3(fb)
        if fb_speed > self.feedback_speed_max:
            fb = fb * (self.feedback_speed_max / fb_speed)
        v_des = v_path + fb
        f_err = self.f_des - f_n
        v_adm = -cfg.k_adm * f_err * n
        f_contact = self._f_contact(f_n)
        f_settle = self._f_settle(f_n)
        if self.phase == "seek":
            v_adm_n = max(min(cfg.k_adm * f_err, cfg.seek_speed), -cfg.seek_speed)
            v_adm = -v_adm_n * n
            threshold = max(cfg.contact_force, 5.0 * self._filtered_threshold(CONTACT_FILTER_TAU))
            start = self._seek_from if self._seek_from is not None else x_ee
            travel = float(np.dot(start - x_ee, self.n0))
            seek_time_max = 2.0 * (cfg.approach_offset + cfg.seek_distance) / cfg.seek_speed + 2.0
            if f_contact > min(threshold, 0.5 * self.f_des + 0.25):
                self._enter("press", tick)
                self._f_int = 0.0
                self._settled_since = tick
            elif travel > cfg.approach_offset + cfg.seek_distance:
                self._fail(
                    tick, f"seek: no contact within {cfg.seek_distance * 1e3:.0f} mm beyond "
                    f"the nominal surface (travelled {travel * 1e3:.1f} mm)", x_ee, n,
                )  # fmt: skip
            elif self._elapsed(tick) > seek_time_max:
                self._fail(tick, f"seek: no contact after {self._elapsed(tick):.1f} s", x_ee, n)
        elif not self._robot_held:  # no wind-up while the robot holds the arm
            self._f_int = min(
                max(self._f_int + f_err * self.dt, -FORCE_INTEGRAL_MAX), FORCE_INTEGRAL_MAX
            )
            self._e_int = Omega_m @ (self._e_int + e_m * self.dt)
            nrm = norm3(self._e_int)
            if nrm > POSITION_INTEGRAL_MAX:
                self._e_int *= POSITION_INTEGRAL_MAX / nrm
        e_f = -cfg.k_adm * self._f_int * n
        xi_f = cfg.k_f * (Omega_f @ e_f)
        xi_m = cfg.k_i * self._e_int
        v_cmd = Omega_m @ v_des + Omega_f @ v_adm  # eq. 24
        v_total = v_cmd + xi_m + xi_f  # eq. 25's v_cmd + xi_h
        if self.phase == "press":
            tol = max(
                cfg.settle_tolerance * self.f_des, 4.0 * self._filtered_threshold(cfg.settle_tau)
            )
            if abs(self.f_des - f_settle) > tol:
                self._settled_since = tick
            elif (tick - self._settled_since) * self.dt >= cfg.settle_time:
                self._enter("trace", tick)
                self.trace_tick = tick
            if self.phase == "press" and self._elapsed(tick) > cfg.press_time_max:
                self._fail(
                    tick, f"press: the normal force did not settle within "
                    f"{cfg.press_time_max:.1f} s (low-passed {f_settle:.3f} N, wanted "
                    f"{self.f_des:.3f} +- {tol:.3f} N)", x_ee, n,
                )  # fmt: skip
        elif self.phase == "trace":
            if sp is not None and sp.done:
                self._retract_from = x_ee.copy()
                self._retract_normal = np.asarray(n, dtype=float).copy()
                self._enter("retract", tick)
            elif (
                self.trace_limit is not None
                and self._elapsed(tick) - self._time_debt_ticks * self.dt > self.trace_limit
            ):
                self._fail(
                    tick, f"trace: not done after {self._elapsed(tick):.1f} s (planned "
                    f"{(self.trace_limit - cfg.trace_time_margin) / 1.2:.1f} s)", x_ee, n,
                )  # fmt: skip
        return v_des, v_total

    def _retract_velocity(self, tick: int, x_ee: np.ndarray, n: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        assert self._retract_from is not None
        target = self._retract_from + self._retract_normal * cfg.retract_distance
        e = target - x_ee
        v_des = cfg.k_ee * e
        speed = norm3(v_des)
        if speed > cfg.approach_speed:
            v_des *= cfg.approach_speed / speed
        if norm3(e) < RETRACT_TOLERANCE:
            self._enter("failed" if self.fault else "done", tick)
        elif self._elapsed(tick) > cfg.retract_time_max:
            self.fault = (self.fault + "; " if self.fault else "") + (
                f"retract: {norm3(e) * 1e3:.1f} mm short after {cfg.retract_time_max:.1f} s"
            )
            self._enter("failed", tick)
        return v_des

    def _solve(
        self, q: np.ndarray, J6: np.ndarray, Jv: np.ndarray, Jw: np.ndarray, a: np.ndarray,
        n: np.ndarray, v_total: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """Joint velocities: the 3-D task by damped least squares, alignment and posture in
        its null space (eq. 25), scaled into the joint velocity limits."""
        cfg = self.cfg
        speed = norm3(v_total)
        if speed > MAX_TIP_SPEED:
            v_total = v_total * (MAX_TIP_SPEED / speed)
        # Task point: the probe's material point at the contact (x_ee - r n) when in
        # contact, the ball centre before. Rotating about the contact point does not make
        # the ball slide, so the null-space alignment cannot slip the contact.
        if cfg.task_point == "contact" and self.phase in ("press", "trace"):
            Jt = Jv - skew(ToolModel.lever(n, self.radius)) @ Jw
        else:
            Jt = Jv
        Jp = Jt.T @ inv_sym3(Jt @ Jt.T + self._lambda2 * self._eye)
        dq_task = Jp @ v_total
        n_align = self.n0 if self.phase in ("approach", "seek", "press") else n
        # posture: toward the stand-off configuration and away from the joint limits, only
        # in the self-motion that moves neither the tip nor the probe axis
        posture = cfg.k_posture * (self.q_posture - q)
        lo = q - self.kin.q_min
        hi = self.kin.q_max - q
        posture += LIMIT_GAIN * (
            np.maximum(LIMIT_ZONE - lo, 0.0) - np.maximum(LIMIT_ZONE - hi, 0.0)
        )
        J6J6t = J6 @ J6.T + self._lambda2 * self._eye6
        posture = posture - J6.T @ np.linalg.solve(J6J6t, J6 @ posture)
        if cfg.alignment == "task" and self.phase != "approach":
            # Alignment as a task of its own, below the contact point's: the two tilts of the
            # probe (its rotation about its own axis is free) toward -n, with the nominal
            # normal's rate as feed-forward; solved in the null space of the primary task,
            # which holds the contact point, so the rotation does not slip the ball.
            null1 = self._eye7 - Jp @ Jt
            B = perpendicular_basis(a)
            J2 = B.T @ Jw  # 2x7
            omega = self._omega_ff + cfg.k_align * cross3(a, -np.asarray(n_align))
            J2N = J2 @ null1
            J2Np = J2N.T @ inv_sym2(J2N @ J2N.T, ALIGN_DAMPING**2)
            dq = dq_task + J2Np @ (B.T @ omega - J2 @ dq_task)
            dq = dq + (null1 - J2Np @ J2N) @ posture
        else:
            grad_g = -Jw.T @ cross3(a, n_align)  # eq. 49: -J_w^T [n_ee]x n
            alpha = cfg.alpha_free if self.phase == "approach" else cfg.alpha
            rho = alpha * grad_g + posture
            dq = dq_task + rho - Jp @ (Jt @ rho)  # eq. 25
        scale = float((np.abs(dq) * self._inv_dq_max).max())
        if scale > 1.0:
            dq = dq / scale
        return dq
