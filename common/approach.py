"""The approach to a part: a joint-space move to the stand-off configuration, clear of it.

Pure (numpy + the kinematics): the controller executes it, and the planner plans the same
move before anything starts, so a start the arm cannot leave safely is refused (exit 2).

The stand-off configuration comes from limit-aware IK; when the path's tip targets are
given, it must also leave the joints room along the path: tracked from it continuously (IK
seeded by the previous point, as the controller's self-motion follows), the smallest
distance of any joint from its limit must reach ``PATH_MARGIN``, else other stand-off
configurations (seeded IK from ``STANDOFF_CANDIDATES`` random starts) are tried, the nearest
with that room first, then the roomiest (an elbow folded against its limit at the start can
leave none a few centimetres on). The move is minimum-jerk in joint
space (a box: no joint limit can be crossed), timed so that the peak joint speed stays
within ``JOINT_SPEED_SHARE`` of each limit and the peak tip speed within the approach
speed. Each leg is checked against the nominal part (the ball must stay ``clearance`` above
it and never be under it). Tried in turn, the first clear one wins:

1. the straight joint move to the stand-off point;
2. via a point ``CLEARANCE_VIA`` up the normal from the stand-off point;
3. over a clearance plane, as CAM does: rise straight up (from beside the part, first
   ``CLEARANCE_VIA`` out, away from it) to ``CLEARANCE_MARGIN`` above the part's highest
   point, traverse at that height to above the stand-off point (in steps of
   at most ``TRAVERSE_STEP``, the probe turning to the normal on the way), then descend
   along the normal.

None clear (a start under the part, a clearance height out of reach): KinematicsError
naming the leg and why. A leg whose straight joint path would take the tip out of the robot's
workspace box (:func:`workspace_box`, the box the robot itself stops at) goes through
Cartesian waypoints ``TRAVERSE_STEP`` apart instead.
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
CLEARANCE_MARGIN = 0.05  # m above the part's highest point: the clearance plane
TRAVERSE_STEP = 0.1  # m: the traverse's Cartesian waypoints at most this far apart
BOX_SLACK = 0.01  # m: the approach stays this far inside the robot's workspace box
RISE_SLACK = 2e-4  # m: a rise from near the part may dip this much below its start
PATH_CHECKS = 12  # path points tracked from a stand-off configuration
PATH_MARGIN = 0.08  # rad: the joint room along the path that a stand-off configuration needs
STANDOFF_CANDIDATES = 12  # seeded IK starts when the nearest stand-off configuration has none


def workspace_box(
    surface: Surface, tip_start: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) [m, base frame] of the robot's workspace box: the nominal part's box, the
    start tip and the approach's clearance plane, grown by ``margin`` (robot.workspace_margin)."""
    lo, top = surface.extent_base()
    tip_start = np.asarray(tip_start, dtype=float)
    lo, hi = np.minimum(lo, tip_start), np.maximum(top, tip_start)
    hi[2] = max(hi[2], top[2] + CLEARANCE_MARGIN)
    return lo - margin, hi + margin


def _blend_axis(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The probe axis a share ``s`` of the way from ``a`` to ``b`` (unit; ``b`` where they
    are opposite)."""
    axis = (1 - s) * a + s * b
    size = float(np.linalg.norm(axis))
    return axis / size if size > 1e-6 else np.asarray(b, dtype=float)


def min_jerk(tau: float) -> tuple[float, float]:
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
                s, ds = min_jerk(t / T)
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


def path_targets(
    points: np.ndarray, normals: np.ndarray, radius: float, count: int = PATH_CHECKS
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(ball centre [m], probe axis) at ``count`` points spread along a path of surface
    ``points`` [m] and unit ``normals`` (world): the poses the trace asks of the arm."""
    points, normals = np.asarray(points, dtype=float), np.asarray(normals, dtype=float)
    idx = np.unique(np.linspace(0, len(points) - 1, count).astype(int))
    return [(points[i] + radius * normals[i], -normals[i]) for i in idx]


def joint_margin(kin: ArmKinematics, q: np.ndarray) -> float:
    """The smallest distance [rad] of any joint of ``q`` from its limit."""
    return float(np.min(np.minimum(q - kin.q_min, kin.q_max - q)))


def path_margin(
    kin: ArmKinematics, q: np.ndarray, targets: list[tuple[np.ndarray, np.ndarray]]
) -> float:
    """The smallest joint margin [rad] while the tip tracks ``targets`` continuously from
    ``q`` (each IK seeded by the previous solution, no restarts); -inf where one is lost."""
    worst = joint_margin(kin, q)
    for x, axis in targets:
        q_next = kin.follow_ik(x, axis, q)
        if q_next is None:
            return -np.inf
        q = q_next
        worst = min(worst, joint_margin(kin, q))
    return worst


def standoff_configurations(
    kin: ArmKinematics, x_standoff: np.ndarray, n0: np.ndarray, q_start: np.ndarray,
    targets: list[tuple[np.ndarray, np.ndarray]] | None,
) -> list[np.ndarray]:  # fmt: skip
    """Stand-off configurations (ball at ``x_standoff`` [m], probe along -n0) in the order
    to try them: the one IK reaches from ``q_start`` alone if the path leaves it
    ``PATH_MARGIN`` of joint room (or no path is given); else seeded alternatives too,
    those with the room nearest ``q_start`` first, then the rest roomiest first.
    KinematicsError if IK reaches the stand-off pose from nowhere."""
    q_near = kin.solve_ik(x_standoff, -n0, q_start, iterations=400, tol=1e-9)
    if targets is None:
        return [q_near]
    margin = path_margin(kin, q_near, targets)
    if margin >= PATH_MARGIN:
        return [q_near]
    rng = np.random.default_rng(0)
    scored = [(margin, q_near)]
    for _ in range(STANDOFF_CANDIDATES):
        try:
            q = kin.solve_ik(
                x_standoff, -n0, rng.uniform(kin.q_min, kin.q_max), iterations=400, tol=1e-9,
                starts=0,
            )  # fmt: skip
        except KinematicsError:
            continue
        scored.append((path_margin(kin, q, targets), q))
    roomy = sorted(
        (float(np.linalg.norm(q - q_start)), i) for i, (m, q) in enumerate(scored)
        if m >= PATH_MARGIN
    )  # fmt: skip
    rest = sorted((-m, i) for i, (m, _) in enumerate(scored) if m < PATH_MARGIN)
    return [scored[i][1] for _, i in roomy] + [scored[i][1] for _, i in rest]


def plan_approach(
    kin: ArmKinematics, surface: Surface, q_start: np.ndarray, x_standoff: np.ndarray,
    n0: np.ndarray, radius: float, offset: float, tip_speed: float,
    workspace_margin: float | None = None,
    targets: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> JointMove:  # fmt: skip
    """The joint move from ``q_start`` to the stand-off pose (ball centre ``x_standoff``,
    probe along -n0), inside the workspace box of ``workspace_margin`` (None: no box), to a
    configuration that leaves the joints room along the path's ``targets``
    (:func:`path_targets`; None: the nearest configuration); KinematicsError naming why
    there is none."""
    q_start = np.asarray(q_start, dtype=float)
    limit = radius + 0.5 * offset
    box = None
    if workspace_margin is not None:
        lo, hi = workspace_box(surface, kin.forward(q_start)[0], workspace_margin)
        box = (lo + BOX_SLACK, hi - BOX_SLACK)
    first_error: KinematicsError | None = None
    for q_goal in standoff_configurations(kin, x_standoff, n0, q_start, targets):
        try:
            return _plan_to(kin, surface, q_start, q_goal, x_standoff, n0, limit, box, tip_speed)
        except KinematicsError as exc:
            first_error = first_error or exc
    assert first_error is not None
    raise first_error


def _plan_to(
    kin: ArmKinematics, surface: Surface, q_start: np.ndarray, q_goal: np.ndarray,
    x_standoff: np.ndarray, n0: np.ndarray, limit: float,
    box: tuple[np.ndarray, np.ndarray] | None, tip_speed: float,
) -> JointMove:  # fmt: skip
    """The clear move from ``q_start`` to the stand-off configuration ``q_goal``: direct,
    via a point up the normal, or over the clearance plane."""
    direct = tip_positions(kin, q_start, q_goal)
    if clearance_violation(surface, direct, limit, arrival=SAMPLES // 10) is None:
        return _timed(kin, _inside(kin, [q_start.copy(), q_goal], box), tip_speed)
    try:
        via = kin.solve_ik(x_standoff + CLEARANCE_VIA * n0, -n0, q_goal, tol=1e-7)
    except KinematicsError:
        via = None
    if (
        via is not None
        and clearance_violation(surface, tip_positions(kin, q_start, via), limit) is None
    ):
        return _timed(kin, _inside(kin, [q_start.copy(), via, q_goal], box), tip_speed)
    waypoints = _over_clearance_plane(kin, surface, q_start, q_goal, x_standoff, n0, limit)
    return _timed(kin, _inside(kin, waypoints, box), tip_speed)


def _inside(
    kin: ArmKinematics, waypoints: list[np.ndarray], box: tuple[np.ndarray, np.ndarray] | None
) -> list[np.ndarray]:
    """The waypoints, each leg that would leave ``box`` replaced by Cartesian waypoints
    ``TRAVERSE_STEP`` apart (the tip nearly straight between its ends); KinematicsError if
    even that leaves the box."""
    if box is None:
        return waypoints
    lo, hi = box

    def leaves(pts: np.ndarray) -> bool:
        return bool(np.any(pts < lo) or np.any(pts > hi))

    out = [waypoints[0]]
    for q_b in waypoints[1:]:
        q_a = out[-1]
        if not leaves(tip_positions(kin, q_a, q_b)):
            out.append(q_b)
            continue
        (p_a, R_a), (p_b, R_b) = kin.forward(q_a), kin.forward(q_b)
        steps = max(int(np.ceil(np.linalg.norm(p_b - p_a) / TRAVERSE_STEP)) * 2, 2)
        for i in range(1, steps + 1):
            s = i / steps
            axis = _blend_axis(R_a[:, 2], R_b[:, 2], s)
            q = q_b if i == steps else kin.solve_ik(
                (1 - s) * p_a + s * p_b, axis, out[-1], iterations=400, tol=1e-7
            )  # fmt: skip
            pts = tip_positions(kin, out[-1], q)
            if leaves(pts):
                bad = pts[np.argmax(np.maximum(np.max(lo - pts, axis=1), np.max(pts - hi, axis=1)))]
                raise KinematicsError(
                    f"the approach leaves the robot's workspace box at "
                    f"{np.round(bad, 3).tolist()} m ({np.round(lo, 3).tolist()}.."
                    f"{np.round(hi, 3).tolist()} m, robot.workspace_margin)"
                )
            out.append(q)
    return out


def _timed(kin: ArmKinematics, waypoints: list[np.ndarray], tip_speed: float) -> JointMove:
    durations = [move_time(kin, a, b, tip_speed) for a, b in zip(waypoints[:-1], waypoints[1:])]
    return JointMove(waypoints, durations)


def _clear_leg(
    kin: ArmKinematics, surface: Surface, q_from: np.ndarray, x: np.ndarray,
    axis: np.ndarray, limit: float,
) -> tuple[np.ndarray | None, str]:  # fmt: skip
    """The configuration with the ball at ``x`` [m], the probe along ``axis``, reached from
    ``q_from`` by a joint move whose ball stays ``limit`` over the part: (q, ""), or (None,
    why not: out of reach, or how close to the part the move passes)."""
    try:
        q = kin.solve_ik(x, axis, q_from, iterations=400, tol=1e-7)
    except KinematicsError:
        return None, f"{np.round(x, 3).tolist()} m is out of the arm's reach"
    worst = clearance_violation(surface, tip_positions(kin, q_from, q), limit)
    if worst is not None:
        side = "under" if worst < 0 else "within"
        return None, f"it passes {side} {abs(worst) * 1e3:.0f} mm of the part's surface"
    return q, ""


def _rise(
    kin: ArmKinematics, surface: Surface, q_start: np.ndarray, p_start: np.ndarray,
    axis: np.ndarray, z_cruise: float, limit: float,
) -> list[np.ndarray]:  # fmt: skip
    """Waypoints from ``q_start`` up to the cruise height ``z_cruise`` [m]: straight up, or,
    where that grazes the part (a start beside it, below its top), first
    ``CLEARANCE_VIA`` straight out, away from the part's middle, then up; KinematicsError
    naming why neither is clear."""
    away = p_start[:2] - surface.p_base_wp[:2]
    size = float(np.linalg.norm(away))
    away = away / size if size > 1e-9 else np.array([1.0, 0.0])
    out = np.array([*(p_start[:2] + CLEARANCE_VIA * away), p_start[2]])
    tried: list[str] = []
    for route in ([], [out]):
        points = [*route, np.array([*(route[-1][:2] if route else p_start[:2]), z_cruise])]
        waypoints = [q_start.copy()]
        for x in points:
            q, why = _clear_leg(kin, surface, waypoints[-1], x, axis, limit)
            if q is None:
                tried.append(why)
                break
            waypoints.append(q)
        else:
            return waypoints
    raise KinematicsError(
        f"the rise to the clearance plane ({z_cruise * 1e3:.0f} mm) is not clear: straight "
        f"up {tried[0]}; {CLEARANCE_VIA * 1e3:.0f} mm out first, {tried[-1]}"
    )


def _over_clearance_plane(
    kin: ArmKinematics, surface: Surface, q_start: np.ndarray, q_goal: np.ndarray,
    x_standoff: np.ndarray, n0: np.ndarray, limit: float,
) -> list[np.ndarray]:  # fmt: skip
    """Waypoints rise - traverse - descend over the plane ``CLEARANCE_MARGIN`` above the
    part's highest point (base frame z); KinematicsError naming the leg that fails."""
    p_start, R_start = kin.forward(q_start)
    below = clearance_violation(surface, p_start[None, :], 0.0)  # < 0: under the part
    if below is not None and below < 0.0:
        raise KinematicsError(
            f"the probe starts {-below * 1e3:.0f} mm under the part's surface (robot.q0): no "
            "way up to it that does not cross the part; start it beside or above the part"
        )
    _, top = surface.extent_base()
    z_plane = float(top[2]) + CLEARANCE_MARGIN
    axis_start = R_start[:, 2]
    # above the stand-off point: up the normal to the plane (a steep normal: straight up)
    if n0[2] > 0.3:
        x_above = x_standoff + n0 * max(CLEARANCE_VIA, (z_plane - x_standoff[2]) / n0[2])
    else:
        x_above = x_standoff + CLEARANCE_VIA * n0
        x_above[2] = max(x_above[2], z_plane)
    z_cruise = max(z_plane, float(p_start[2]), float(x_above[2]))
    # a start just above the part may begin closer than the clearance: the rise only
    # moves away from it, so it is held to the start's own height over the part
    h_start = clearance_violation(surface, p_start[None, :], limit)
    rise_limit = limit if h_start is None else max(h_start - RISE_SLACK, 0.0)
    rise = _rise(kin, surface, q_start, p_start, axis_start, z_cruise, rise_limit)
    x_rise = kin.forward(rise[-1])[0]
    span = float(np.linalg.norm(x_above[:2] - x_rise[:2]))
    steps = max(int(np.ceil(span / TRAVERSE_STEP)), 1)
    legs: list[tuple[str, np.ndarray, np.ndarray]] = []
    for i in range(1, steps + 1):
        s = i / steps
        xy = (1 - s) * x_rise[:2] + s * x_above[:2]
        legs.append(
            ("the traverse", np.array([xy[0], xy[1], z_cruise]), _blend_axis(axis_start, -n0, s))
        )
    legs.append(("the descent", x_above, -n0))
    waypoints = [q_start.copy(), *rise[1:]]
    for name, x, axis in legs:
        q, why = _clear_leg(kin, surface, waypoints[-1], x, axis, limit)
        if q is None:
            raise KinematicsError(
                f"{name} over the clearance plane ({z_plane * 1e3:.0f} mm, "
                f"{CLEARANCE_MARGIN * 1e3:.0f} mm above the part's top) is not clear: {why}"
            )
        waypoints.append(q)
    worst = clearance_violation(
        surface, tip_positions(kin, waypoints[-1], q_goal), limit, arrival=SAMPLES // 10
    )
    if worst is not None:
        raise KinematicsError(
            f"the descent to the stand-off point passes within {abs(worst) * 1e3:.0f} mm of "
            "the part's surface"
        )
    waypoints.append(q_goal)
    return waypoints
