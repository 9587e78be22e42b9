"""The joint-velocity solver as a stack of small tasks (eq. 25 with the alignment of eqs.
39-49): the contact point's velocity first, the probe's alignment with the normal in its
null space, the posture in what is left; then the joint velocity limits.

- :class:`ContactPointTask`: the 3-D velocity of the probe's material point at the contact
  (in contact) or of the ball centre (before), by damped least squares.
- :class:`AlignmentTask`: the probe's two tilts toward -n, with the nominal normal's turn
  rate fed forward (``controller.alignment = "task"``), or the paper's null-space gradient
  -J_w^T [n_ee]x n (``"nullspace"``, eq. 49).
- :class:`PostureTask`: toward the stand-off configuration and away from the joint limits,
  only in the self-motion that moves neither the tip nor the probe axis.
- :class:`ServoLead`: the arm's joint servo trails its reference by M(q) qdd / K where the
  motion accelerates, and yields by -J^T f / K to the contact's force f; the command leads
  by that lag's rate, the acceleration taken from the planned motion alone (the path's
  velocity and the alignment's fed-forward turn), so no feedback noise is differentiated,
  the force the contact's model (the controller's) passed through the servo's own time
  constant.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.config import ControllerConfig
from common.geometry import capped, cross3, perpendicular_basis, skew
from common.kinematics import ArmKinematics
from common.messages import SLIDING_PHASES
from common.tool import ToolModel

# the phases the contact task holds the point against the part in (pressing, sliding)
CONTACT_PHASES = ("press", *SLIDING_PHASES)

MAX_TIP_SPEED = 0.1  # m/s, cap on the Cartesian command
LIMIT_ZONE = 0.15  # rad from a joint limit where the posture pushes away from it
LIMIT_GAIN = 2.0  # 1/s
ALIGN_DAMPING = 0.02  # damped least squares of the alignment task (rad/s scale)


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


class Jacobians(NamedTuple):
    """The tip's Jacobian of this tick (world frame, LOCAL_WORLD_ALIGNED) and probe axis."""

    J6: np.ndarray  # 6x7
    Jv: np.ndarray  # 3x7, linear
    Jw: np.ndarray  # 3x7, angular
    a: np.ndarray  # probe axis n_ee, flange -> tip (world)


class ContactPointTask:
    """The primary task: the task point's velocity ``v`` [m/s] (capped at MAX_TIP_SPEED)."""

    def __init__(self, cfg: ControllerConfig, radius: float) -> None:
        self.cfg = cfg
        self.radius = radius
        self._lambda2 = cfg.damping**2
        self._eye = np.eye(3)

    def solve(
        self, J: Jacobians, n: np.ndarray, v: np.ndarray, in_contact: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dq_task, Jp, Jt): the joint velocity, the damped pseudo-inverse and the task's
        Jacobian. In contact the task point is the probe's material point at the contact
        (x_ee - r n): rotating about it does not make the ball slide, so the alignment
        below cannot slip the contact."""
        v = capped(v, MAX_TIP_SPEED)
        if self.cfg.task_point == "contact" and in_contact:
            Jt = J.Jv - skew(ToolModel.lever(n, self.radius)) @ J.Jw
        else:
            Jt = J.Jv
        Jp = Jt.T @ inv_sym3(Jt @ Jt.T + self._lambda2 * self._eye)
        return Jp @ v, Jp, Jt


class PostureTask:
    """Toward ``q_posture`` (gain ``controller.k_posture``) and away from the joint limits,
    projected out of the tip's 6-D motion."""

    def __init__(self, cfg: ControllerConfig, kin: ArmKinematics) -> None:
        self.cfg = cfg
        self.kin = kin
        self._lambda2 = cfg.damping**2
        self._eye6 = np.eye(6)

    def velocity(self, q: np.ndarray, q_posture: np.ndarray, J6: np.ndarray) -> np.ndarray:
        posture = self.cfg.k_posture * (q_posture - q)
        lo = q - self.kin.q_min
        hi = self.kin.q_max - q
        posture += LIMIT_GAIN * (
            np.maximum(LIMIT_ZONE - lo, 0.0) - np.maximum(LIMIT_ZONE - hi, 0.0)
        )
        J6J6t = J6 @ J6.T + self._lambda2 * self._eye6
        return posture - J6.T @ np.linalg.solve(J6J6t, J6 @ posture)


class ServoLead:
    """The lead [rad/s] that cancels the joint servo's lag behind a planned motion.

    A joint servo of stiffness K [N m/rad] and damping D [N m s/rad] (``robot.servo_kp``,
    ``robot.servo_kd``; on a Franka its own joint impedance) holds the arm on the planned
    q(t) only if its reference leads it by e with K e + D de/dt = M(q) qdd: M the arm's
    inertia with its rotors (``robot.armature``) and the tool as a point mass at its
    centre of mass. Turning the probe through a fillet asks the shoulder and the elbow for
    most of that acceleration (the flange swings around the ball), and the lag they leave
    moves the ball along the normal, which the force loop sees only as force. The part's
    force on the probe loads the joints too: with tau = J_c^T f (J_c the contact point's
    Jacobian), K e + D de/dt = M(q) qdd - tau, so the friction that builds up as the ball
    starts to slide (mu f_n across a 0.1 m probe) bends the arm by a tenth of a millimetre,
    through the servo's stiffness, along the normal as well. The lead is de/dt, with qdd
    the rate of the planned joint velocity ``dq_ff`` and tau passed through the servo's own
    time constant D / K; ``dt_c`` [s] is the control period, ``length`` [m] the probe's
    (sensor to tip)."""

    def __init__(
        self, kin: ArmKinematics, stiffness: float, damping: float, armature: float,
        tool: ToolModel, length: float, dt_c: float,
    ) -> None:  # fmt: skip
        self.kin = kin
        self.inv_k = 1.0 / stiffness
        self.armature = armature * np.eye(7)
        self.tool_mass = tool.mass
        self.com_from_tip = length - float(tool.com_s[2])  # m, back along the probe axis
        self.dt_c = dt_c
        self.a = dt_c / (damping / stiffness + dt_c)
        self.reset()

    def reset(self) -> None:
        """From rest: no planned motion yet, no lag."""
        self._dq_prev = np.zeros(7)
        self._qdd = np.zeros(7)
        self._tau = np.zeros(7)
        self._lag = np.zeros(7)

    def inertia(self, q: np.ndarray, J: Jacobians) -> np.ndarray:
        """M(q) [kg m^2] with the rotors and the tool (a point mass at its centre of mass,
        ``com_from_tip`` back from the tip along the probe axis; ``J``: the tip's)."""
        J_com = J.Jv - skew(-self.com_from_tip * J.a) @ J.Jw
        return self.kin.mass_matrix(q) + self.armature + self.tool_mass * (J_com.T @ J_com)

    def __call__(
        self, q: np.ndarray, J: Jacobians, dq_ff: np.ndarray,
        f_w: np.ndarray | None = None, lever_w: np.ndarray | None = None,
    ) -> np.ndarray:  # fmt: skip
        """The lead to add to this period's command, from the planned joint velocity
        ``dq_ff`` [rad/s] of this period (``J``: the tip's Jacobians at ``q``) and the
        part's force on the probe ``f_w`` [N, world] at ``lever_w`` [m, world] from the tip
        (None: no contact)."""
        self._qdd += self.a * ((dq_ff - self._dq_prev) / self.dt_c - self._qdd)
        self._dq_prev = dq_ff.copy()
        if f_w is not None and lever_w is not None:
            tau = J.Jv.T @ f_w + J.Jw.T @ cross3(lever_w, f_w)
            self._tau += self.a * (tau - self._tau)
        elif self._tau.any():
            self._tau -= self.a * self._tau  # off the part: the servo springs back
        if not self._qdd.any() and not self._lag.any() and not self._tau.any():
            return self._lag.copy()  # at rest, no plan and no load yet (approach, tare): none
        lag = self.inv_k * (self.inertia(q, J) @ self._qdd - self._tau)
        lead = (lag - self._lag) / self.dt_c
        self._lag = lag
        return lead


class AlignmentTask:
    """The probe axis toward -``n_align``: a task below the contact point's, or the paper's
    null-space gradient (eq. 49)."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self._eye7 = np.eye(7)
        # the last combine's maps of the alignment task (basis, 2x7 Jacobian, its
        # pseudo-inverse in the primary task's null space); None where it was not a task
        self.planned: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def combine(
        self, J: Jacobians, n_align: np.ndarray, omega_ff: np.ndarray, dq_task: np.ndarray,
        Jp: np.ndarray, Jt: np.ndarray, posture: np.ndarray, approach: bool,
    ) -> np.ndarray:  # fmt: skip
        """dq [rad/s]: the primary task's ``dq_task`` with the alignment and the posture in
        its null space (``approach``: before contact)."""
        cfg = self.cfg
        self.planned = None
        if cfg.alignment == "task" and not approach:
            # the two tilts of the probe (its rotation about its own axis is free) toward
            # -n, with the nominal normal's rate as feed-forward, in the null space of the
            # primary task, which holds the contact point
            null1 = self._eye7 - Jp @ Jt
            B = perpendicular_basis(J.a)
            J2 = B.T @ J.Jw  # 2x7
            omega = omega_ff + cfg.k_align * cross3(J.a, -np.asarray(n_align))
            J2N = J2 @ null1
            J2Np = J2N.T @ inv_sym2(J2N @ J2N.T, ALIGN_DAMPING**2)
            dq = dq_task + J2Np @ (B.T @ omega - J2 @ dq_task)
            self.planned = (B, J2, J2Np)
            return dq + (null1 - J2Np @ J2N) @ posture
        grad_g = -J.Jw.T @ cross3(J.a, n_align)  # eq. 49: -J_w^T [n_ee]x n
        alpha = cfg.alpha_free if approach else cfg.alpha
        rho = alpha * grad_g + posture
        return dq_task + rho - Jp @ (Jt @ rho)  # eq. 25


class Solver:
    """The task stack, scaled into the joint velocity limits."""

    def __init__(
        self, cfg: ControllerConfig, kin: ArmKinematics, radius: float,
        lead: ServoLead | None = None,
    ) -> None:  # fmt: skip
        """``lead``: the joint servo's lag led (:class:`ServoLead`), or not (None)."""
        self.contact = ContactPointTask(cfg, radius)
        self.posture = PostureTask(cfg, kin)
        self.alignment = AlignmentTask(cfg)
        self._inv_dq_max = 1.0 / kin.dq_max
        self.lead = lead

    def _lead(
        self, q: np.ndarray, J: Jacobians, Jp: np.ndarray, v_planned: np.ndarray | None,
        omega_ff: np.ndarray, phase: str, load: tuple[np.ndarray, np.ndarray] | None,
    ) -> np.ndarray:  # fmt: skip
        """The servo lead of this period: the planned joint velocity is the path's velocity
        and the alignment's fed-forward turn through the same maps as the command (zero out
        of the trace: the lead then decays with the plan's end); ``load``: the part's force
        on the probe [N, world] and its lever from the tip [m, world], in contact."""
        assert self.lead is not None
        dq_ff = np.zeros(7)
        if v_planned is not None and phase in SLIDING_PHASES:
            # the path's own velocity, tangent to the nominal part: not projected on the
            # measured normal, whose noise the lead would differentiate twice
            dq_ff = Jp @ v_planned
            planned = self.alignment.planned
            if planned is not None:
                B, J2, J2Np = planned
                dq_ff = dq_ff + J2Np @ (B.T @ omega_ff - J2 @ dq_ff)
        if load is not None and phase in CONTACT_PHASES:
            return self.lead(q, J, dq_ff, *load)
        return self.lead(q, J, dq_ff)

    def solve(
        self, q: np.ndarray, J: Jacobians, n: np.ndarray, v_total: np.ndarray,
        n_align: np.ndarray, q_posture: np.ndarray, omega_ff: np.ndarray, phase: str,
        v_planned: np.ndarray | None = None, load: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:  # fmt: skip
        """Joint velocities [rad/s] for the task point's ``v_total`` [m/s] in ``phase``
        (``v_planned`` [m/s]: the path's own velocity, which the servo lead follows;
        ``load``: the part's force on the probe [N, world] and its lever from the tip [m,
        world], which the servo yields to)."""
        in_contact = phase in CONTACT_PHASES
        dq_task, Jp, Jt = self.contact.solve(J, n, v_total, in_contact)
        posture = self.posture.velocity(q, q_posture, J.J6)
        dq = self.alignment.combine(
            J, n_align, omega_ff, dq_task, Jp, Jt, posture, phase == "approach"
        )
        if self.lead is not None:
            dq = dq + self._lead(q, J, Jp, v_planned, omega_ff, phase, load)
        scale = float((np.abs(dq) * self._inv_dq_max).max())
        if scale > 1.0:
            dq = dq / scale
        return dq
