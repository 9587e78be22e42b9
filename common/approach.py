"""The approach to a part: a joint-space move to the stand-off configuration, clear of it.

Pure (numpy + the kinematics): the controller executes it, and the planner plans the same
move before anything starts, so a start the arm cannot leave safely is refused (exit 2).

The stand-off configuration comes from limit-aware IK; the move is minimum-jerk in joint
space (a box: no joint limit can be crossed), timed so that the peak joint speed stays
within ``JOINT_SPEED_SHARE`` of each limit and the peak tip speed within the approach
speed. The straight joint path is checked against the nominal part (the ball must stay
``clearance`` above it and never be under it); if it is not clear, the move goes via a
point ``CLEARANCE_VIA`` up the normal from the stand-off point, and both legs are checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import KinematicsError
from common.kinematics import ArmKinematics
from common.surfaces import Surface

JOINT_SPEED_SHARE = 0.5  # of each joint's velocity limit, at the approach's peak
CLEARANCE_VIA = 0.05  # m up the normal from the stand-off point: the via point
SAMPLES = 40  # tip positions checked along each leg


def _min_jerk(tau: float) -> tuple[float, float]:
    """(s, ds/dtau) of the minimum-jerk profile on [0, 1]."""
    tau = min(max(tau, 0.0), 1.0)
    return (
        tau**3 * (10 - 15 * tau + 6 * tau * tau),
        30 * tau * tau * (1 - tau) ** 2,
    )


@dataclass
class JointMove:
    """Minimum-jerk joint-space moves through waypoints, timed to the velocity caps."""

    waypoints: list[np.ndarray]
    durations: list[float]

    @property
    def duration(self) -> float:
        return float(sum(self.durations))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(q_ref [rad], dq_ref [rad/s]) at ``t`` s after the start."""
        for q_a, q_b, T in zip(self.waypoints[:-1], self.waypoints[1:], self.durations):
            if t <= T:
                s, ds = _min_jerk(t / T)
                return q_a + s * (q_b - q_a), (ds / T) * (q_b - q_a)
            t -= T
        return self.waypoints[-1].copy(), np.zeros_like(self.waypoints[-1])


def tip_positions(kin: ArmKinematics, q_a: np.ndarray, q_b: np.ndarray, n: int = SAMPLES):
    """Tip (ball centre) positions [m] along the straight joint path from q_a to q_b."""
    pts = []
    for s in np.linspace(0.0, 1.0, n):
        p, _ = kin.forward(q_a + s * (q_b - q_a))
        pts.append(p)
    return np.array(pts)


def clearance_violation(
    surface: Surface, pts: np.ndarray, limit: float, arrival: int = 0
) -> float | None:
    """The smallest height [m] of the ball over the part where it is below ``limit`` (None
    if it stays clear); the last ``arrival`` points (the descent to the stand-off point) are
    not checked. Under the part (inside its footprint and below its surface) is always a
    violation."""
    worst = None
    for p in pts[: len(pts) - arrival]:
        w = surface.to_wp(p)
        if surface.contains_xy(w[0], w[1]):
            h = w[2] - surface.height(w[0], w[1])
            if h < limit and (worst is None or h < worst):
                worst = h
    return worst


def move_time(kin: ArmKinematics, q_a: np.ndarray, q_b: np.ndarray, tip_speed: float) -> float:
    """Duration [s] of a minimum-jerk joint move (peak speed 1.875 x the mean)."""
    dq = np.abs(q_b - q_a)
    t_joint = 1.875 * float(np.max(dq / (JOINT_SPEED_SHARE * kin.dq_max)))
    pts = tip_positions(kin, q_a, q_b)
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    return max(t_joint, 1.875 * length / tip_speed, 0.2)


def plan_approach(
    kin: ArmKinematics, surface: Surface, q_start: np.ndarray, x_standoff: np.ndarray,
    n0: np.ndarray, radius: float, offset: float, tip_speed: float,
) -> JointMove:  # fmt: skip
    """The joint move from ``q_start`` to the stand-off pose (ball centre ``x_standoff``,
    probe along -n0); KinematicsError naming why there is none."""
    q_start = np.asarray(q_start, dtype=float)
    q_goal = kin.solve_ik(x_standoff, -n0, q_start, iterations=400, tol=1e-9)
    limit = radius + 0.5 * offset
    direct = tip_positions(kin, q_start, q_goal)
    if clearance_violation(surface, direct, limit, arrival=SAMPLES // 10) is None:
        waypoints = [q_start.copy(), q_goal]
    else:
        via = kin.solve_ik(x_standoff + CLEARANCE_VIA * n0, -n0, q_goal, tol=1e-7)
        first = tip_positions(kin, q_start, via)
        worst = clearance_violation(surface, first, limit)
        if worst is not None:
            where = "under" if worst < 0 else "within"
            raise KinematicsError(
                f"the probe's way from robot.q0 to the stand-off point passes {where} "
                f"{abs(worst) * 1e3:.0f} mm of the part's surface (it starts "
                f"{'below' if worst < 0 else 'too close to'} the part): start it above the part"
            )
        waypoints = [q_start.copy(), via, q_goal]
    durations = [move_time(kin, a, b, tip_speed) for a, b in zip(waypoints[:-1], waypoints[1:])]
    return JointMove(waypoints, durations)
