"""Pure controller core: hybrid force-motion control (eqs. 1-27) with null-space probe
alignment (eqs. 39-49), on Pinocchio kinematics of the same Panda.

Phases: ``approach`` (resolved rate to the first contact point plus the stand-off d along the
nominal normal, eqs. 5-8) -> ``seek`` (admittance along -N until contact) -> ``press`` (hold
the point, settle the force) -> ``trace`` (hybrid force-motion along the path) -> ``retract``
(along the normal) -> ``done`` (zero velocity).

The control law each tick, with n the normal in use (estimated, or the nominal normal of the
first path point when ``task.normal_update = false``):
    Omega_f = n n^T, Omega_m = I - Omega_f                              (eqs. 9, 10)
    x_cnt_hat = x_ee - r n            x_ee: ball centre with the tip deflection   (eq. 6)
    e_m = Omega_m (x_cnt_des - x_cnt_hat)                              (eqs. 7, 8, 23)
    v_des = v_path + K_ee e_m         unprojected: Algorithm 1's v_hat             (eq. 3)
    v_adm = -K_adm (f_des - f_n) n                                     (eqs. 11, 12)
    v_cmd = Omega_m v_des + Omega_f v_adm                              (eq. 24)
    xi_m = K_i Omega_m int(e_m)       precision term, integral reading of eq. 17
    xi_f = K_f Omega_f e_f,  e_f = -K_adm int(f_des - f_n) n           (eqs. 19, 22)
    dq = J^+ (v_cmd + xi_m + xi_f) + (I - J^+ J) rho                   (eq. 25)
    rho = alpha grad g + k_posture (q0 - q),  grad g = -J_w^T [n_ee]x n      (eqs. 39, 49)
Readings of the ambiguous parts (paper-notes 1, 6, 7): the position error is fed back once,
inside v_des; e_f is the admittance's integrated position offset (integral force action);
K_adm = 0.01 (m/s)/N; J_w and n_ee in the world frame (LOCAL_WORLD_ALIGNED).
"""

from __future__ import annotations

import numpy as np

from common.config import Scenario
from common.geometry import angle_between_deg, cross3, norm3
from common.kinematics import ArmKinematics
from common.messages import (
    ControllerStatus,
    Estimate,
    JointVelocityCommand,
    RobotState,
    Setpoint,
    now_ns,
)
from services.estimator.core import surface_force_w

MAX_TIP_SPEED = 0.1  # m/s, cap on the Cartesian command
FORCE_INTEGRAL_MAX = 2.0  # N s
POSITION_INTEGRAL_MAX = 2e-4  # m s


class ControllerCore:
    def __init__(
        self, scenario: Scenario, start_point: np.ndarray, start_normal: np.ndarray
    ) -> None:
        self.sc = scenario
        self.cfg = scenario.controller
        self.dt = scenario.run.dt
        self.kin = ArmKinematics(scenario.probe)
        self.radius = scenario.probe.radius
        self.k_probe = scenario.probe.stiffness
        self.tool_mass = scenario.probe.mass + scenario.probe.ball_mass
        self.f_des = scenario.task.force
        self.normal_update = scenario.task.normal_update
        self.q0 = np.asarray(scenario.robot.q0, dtype=float)
        self.x0 = np.asarray(start_point, dtype=float)
        self.n0 = np.asarray(start_normal, dtype=float) / norm3(start_normal)
        self.phase = "approach"
        self.trace_tick = -1
        self._settled_since = -1
        self._f_int = 0.0
        self._e_int = np.zeros(3)
        self._retract_from: np.ndarray | None = None
        self._retract_normal = self.n0
        self._eye = np.eye(3)
        self._lambda2 = self.cfg.damping**2

    # ---------------------------------------------------------------------------------------
    def _pinv_solve(self, J: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J^+ v, J^+) with damped least squares, J 3x7."""
        JJt = J @ J.T + self._lambda2 * self._eye
        Jp = J.T @ np.linalg.inv(JJt)
        return Jp @ v, Jp

    def step(
        self, state: RobotState, est: Estimate | None, sp: Setpoint | None
    ) -> tuple[JointVelocityCommand, ControllerStatus]:
        cfg = self.cfg
        tick = state.tick
        q = state.q
        self.kin.update(q)
        p_tip, R_tip = self.kin.tip_pose()
        J6 = self.kin.tip_jacobian()
        Jv, Jw = J6[:3], J6[3:]
        a = R_tip[:, 2]  # probe axis n_ee, flange -> tip (world)
        f_s = surface_force_w(state.wrench_w, self.tool_mass)
        deflection = -float(np.dot(f_s, a)) / self.k_probe if cfg.compensate_deflection else 0.0
        x_ee = p_tip - deflection * a  # ball centre estimate

        # The normal in use (eq. 13: N = n_d).
        if self.phase == "trace" and self.normal_update and est is not None:
            n = est.n_hat
        elif self.phase in ("retract", "done"):
            n = self._retract_normal
        else:
            n = self.n0
        x_cnt_hat = x_ee - self.radius * n  # eq. 6 with d = -r
        f_n = float(np.dot(f_s, n))

        x_des = sp.x_des if (sp is not None and self.phase == "trace") else self.x0
        v_path = sp.v_des if (sp is not None and self.phase == "trace") else np.zeros(3)
        v_des = np.zeros(3)
        v_total = np.zeros(3)
        Omega_f = np.outer(n, n)
        Omega_m = self._eye - Omega_f

        if self.phase == "approach":
            target = self.x0 + self.n0 * (self.radius + cfg.approach_offset)  # eq. 8
            e = target - x_ee
            v_des = cfg.k_ee * e
            speed = norm3(v_des)
            if speed > cfg.approach_speed:
                v_des *= cfg.approach_speed / speed
            v_total = v_des
            aligned = angle_between_deg(a, -self.n0) < 0.5
            if norm3(e) < cfg.approach_tolerance and aligned:
                self.phase = "seek"
        elif self.phase in ("seek", "press", "trace"):
            e_m = Omega_m @ (x_des - x_cnt_hat)
            v_des = v_path + cfg.k_ee * e_m
            f_err = self.f_des - f_n
            v_adm = -cfg.k_adm * f_err * n
            if self.phase == "seek":
                v_adm_n = max(min(cfg.k_adm * f_err, cfg.seek_speed), -cfg.seek_speed)
                v_adm = -v_adm_n * n
                if f_n > cfg.contact_force:
                    self.phase = "press"
                    self._f_int = 0.0
                    self._settled_since = tick
            else:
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
                if abs(f_err) > 0.1 * self.f_des:
                    self._settled_since = tick
                elif (tick - self._settled_since) * self.dt >= cfg.settle_time:
                    self.phase = "trace"
                    self.trace_tick = tick
            elif self.phase == "trace" and sp is not None and sp.done:
                self.phase = "retract"
                self._retract_from = x_ee.copy()
                self._retract_normal = n.copy()
        elif self.phase == "retract":
            assert self._retract_from is not None
            target = self._retract_from + self._retract_normal * cfg.retract_distance
            e = target - x_ee
            v_des = cfg.k_ee * e
            speed = norm3(v_des)
            if speed > cfg.approach_speed:
                v_des *= cfg.approach_speed / speed
            v_total = v_des
            if norm3(e) < 5e-4:
                self.phase = "done"

        if self.phase == "done":
            dq = np.zeros(7)
            v_total = np.zeros(3)
        else:
            speed = norm3(v_total)
            if speed > MAX_TIP_SPEED:
                v_total = v_total * (MAX_TIP_SPEED / speed)
            # Task point: the probe's material point at the contact (x_ee - r n) when in
            # contact, the ball centre before. Rotating about the contact point does not make
            # the ball slide, so the null-space alignment cannot slip the contact.
            if cfg.task_point == "contact" and self.phase in ("press", "trace"):
                l = -self.radius * np.asarray(n)
                Jt = (
                    Jv - np.array([[0.0, -l[2], l[1]], [l[2], 0.0, -l[0]], [-l[1], l[0], 0.0]]) @ Jw
                )
            else:
                Jt = Jv
            dq_task, Jp = self._pinv_solve(Jt, v_total)
            n_align = self.n0 if self.phase in ("approach", "seek", "press") else n
            grad_g = -Jw.T @ cross3(a, n_align)  # eq. 49: -J_w^T [n_ee]x n
            alpha = cfg.alpha_free if self.phase == "approach" else cfg.alpha
            # posture: only the self-motion that moves neither the tip nor the probe axis
            posture = cfg.k_posture * (self.q0 - q)
            J6J6t = J6 @ J6.T + self._lambda2 * np.eye(6)
            posture = posture - J6.T @ np.linalg.solve(J6J6t, J6 @ posture)
            rho = alpha * grad_g + posture
            dq = dq_task + rho - Jp @ (Jt @ rho)  # eq. 25
            scale = np.max(np.abs(dq) / self.kin.dq_max)
            if scale > 1.0:
                dq = dq / scale
        # Commanded velocity of the probe's material point at the contact: the ball centre's
        # velocity plus the slip that rotating the probe about it causes (paper-notes 5).
        lever = -self.radius * np.asarray(n)
        omega = Jw @ dq
        v_contact = v_des + cross3(omega, lever)
        # Measured velocity of the same point, from the measured joint velocities.
        v_measured = Jv @ state.dq + cross3(Jw @ state.dq, lever)
        cmd = JointVelocityCommand(tick=tick, stamp=state.stamp, wall_ns=now_ns(), dq=dq)
        status = ControllerStatus(
            tick=tick, stamp=state.stamp, wall_ns=now_ns(), phase=self.phase, v_des=v_des,
            v_cmd=v_total, n_used=np.asarray(n, dtype=float).copy(),
            x_des=np.asarray(x_des, dtype=float).copy(), x_cnt_hat=x_cnt_hat,
            v_contact=v_contact, v_measured=v_measured, f_des=self.f_des,
            trace_tick=self.trace_tick,
            alignment_deg=angle_between_deg(a, -np.asarray(n)),
        )  # fmt: skip
        return cmd, status
