"""Paths on the nominal workpiece: projected, resampled by arc length and timed.

The path is given in the workpiece frame's xy (line, polyline, sine, raster) or as surface
points in the base frame (csv); it is projected onto the nominal surface along the workpiece
-z, resampled every ``path.resolution`` metres of 3-D arc length, and timed with a
trapezoidal speed profile: at most ``path.speed``, slower where the path curves (every
acceleration, along and normal to the path, within ``path.accel``), at rest at both ends.

The planner service sends the result; the robot side reads its duration alone (the run's
automatic time limit), so the path's construction lives here, below both.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from common.approach import path_targets, plan_approach
from common.config import PathConfig, Scenario
from common.errors import KinematicsError, PathError
from common.kinematics import ArmKinematics
from common.messages import PathMsg, now_ns
from common.surfaces import Surface
from common.trajectory import SpeedProfile, path_tangents

MIN_LENGTH = 0.001  # m
REACH_CHECKS = 9  # IK checks spread along the path, at least
REACH_STEP = 0.002  # m: at most this far apart (the arm follows the path point to point)


def _xy_curve(cfg: PathConfig, surface: Surface) -> np.ndarray:
    """Dense xy points (workpiece frame) describing the path before projection."""
    if cfg.kind == "line":
        corners = np.array([cfg.start, cfg.end], dtype=float)
    elif cfg.kind == "polyline":
        corners = np.array(cfg.points, dtype=float)
    elif cfg.kind == "raster":
        return raster_xy(cfg)
    elif cfg.kind == "sine":
        a, b = np.array(cfg.start, float), np.array(cfg.end, float)
        length = float(np.linalg.norm(b - a))
        if length < MIN_LENGTH:
            raise PathError(f"sine path: start and end are {length * 1e3:.3f} mm apart (< 1 mm)")
        u = (b - a) / length
        w = np.array([-u[1], u[0]])
        n = max(int(length / (cfg.resolution / 4)), 2)
        tau = np.linspace(0.0, length, n + 1)
        lateral = cfg.amplitude * np.sin(2 * math.pi * tau / cfg.wavelength)
        return a + np.outer(tau, u) + np.outer(lateral, w)
    else:
        pts = _read_csv(Path(cfg.file))
        corners = np.array([surface.to_wp(p) for p in pts])
        for p, pw in zip(pts, corners):
            if not surface.contains_xy(pw[0], pw[1]):
                raise PathError(f"csv point {p.tolist()} m is off the {surface.kind} surface")
            dz = pw[2] - surface.height(pw[0], pw[1])
            if abs(dz) > 5e-4:
                raise PathError(
                    f"csv point {p.tolist()} m is {dz * 1e3:.2f} mm off the surface (max 0.5 mm)"
                )
        corners = corners[:, :2]
    keep = [0]
    for i in range(1, len(corners)):
        if np.linalg.norm(corners[i] - corners[keep[-1]]) > 1e-9:
            keep.append(i)
    corners = corners[keep]
    if len(corners) < 2:
        raise PathError(f"{cfg.kind} path is degenerate: fewer than 2 distinct points")
    dense = [corners[0]]
    for p0, p1 in zip(corners[:-1], corners[1:]):
        n = max(int(np.linalg.norm(p1 - p0) / (cfg.resolution / 4)), 1)
        t = np.linspace(0, 1, n + 1)[1:, None]
        dense.extend(p0 + t * (p1 - p0))
    return np.array(dense)


def raster_corners(cfg: PathConfig) -> np.ndarray:
    """The zig-zag's corners: lines along ``direction`` every ``spacing`` across the region
    (clipped to it, ends inset by the turn radius spacing / 2 so the rounded turns stay
    inside), alternately reversed, in the part frame's xy."""
    (x0, y0), (x1, y1) = cfg.region
    r = cfg.spacing / 2
    u = np.array([math.cos(cfg.direction), math.sin(cfg.direction)])
    w = np.array([-u[1], u[0]])
    box = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    centre = box.mean(axis=0)
    across = (box - centre) @ w
    lo, hi = across.min() + r, across.max() - r  # the outer lines: r inside the region
    if hi < lo - 1e-12:
        raise PathError(
            f"raster: region {cfg.region} is narrower across the lines than spacing {cfg.spacing} m"
        )
    n = int(math.floor((hi - lo) / cfg.spacing + 1e-9)) + 1
    offsets = lo + (hi - lo - (n - 1) * cfg.spacing) / 2 + cfg.spacing * np.arange(n)
    spans = []  # per line: a point of it, and its span along u inside the region
    for c in offsets:
        p = centre + c * w
        t_lo, t_hi = -math.inf, math.inf
        for k, (lo_b, hi_b) in enumerate(((x0, x1), (y0, y1))):
            if abs(u[k]) < 1e-12:
                if not lo_b - 1e-12 <= p[k] <= hi_b + 1e-12:
                    t_lo, t_hi = 1.0, 0.0
                continue
            a, b = (lo_b - p[k]) / u[k], (hi_b - p[k]) / u[k]
            t_lo, t_hi = max(t_lo, min(a, b)), min(t_hi, max(a, b))
        if t_hi - t_lo - 2 * r >= MIN_LENGTH:  # a corner of a rotated region may be too short
            spans.append([p, t_lo + r, t_hi - r])
    # the two lines of each turn end where the shorter one does: the turn is then a
    # semicircle of radius spacing / 2 inside the region
    for i in range(len(spans) - 1):
        side = 2 if i % 2 == 0 else 1  # even lines run to t_hi, odd ones back to t_lo
        if side == 2:
            spans[i][2] = spans[i + 1][2] = min(spans[i][2], spans[i + 1][2])
        else:
            spans[i][1] = spans[i + 1][1] = max(spans[i][1], spans[i + 1][1])
    corners = []
    for i, (p, t_lo, t_hi) in enumerate(spans):
        if t_hi - t_lo < MIN_LENGTH:
            raise PathError(f"raster: region {cfg.region} leaves a line under 1 mm at {p}")
        seg = [p + t_lo * u, p + t_hi * u]
        corners.extend(seg if i % 2 == 0 else seg[::-1])
    if len(corners) < 2:
        raise PathError(f"raster: no line of the region {cfg.region} is long enough to trace")
    return np.array(corners)


def fillet(corners: np.ndarray, radius: float, step: float) -> np.ndarray:
    """A polyline with every corner rounded by a circular arc of ``radius`` (smaller where
    the adjacent segments are short), sampled every ``step`` or finer."""
    out = [corners[0]]
    for i in range(1, len(corners) - 1):
        p_prev, p, p_next = corners[i - 1], corners[i], corners[i + 1]
        a, b = p - p_prev, p_next - p
        la, lb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        a, b = a / la, b / lb
        turn = math.acos(max(-1.0, min(1.0, float(a @ b))))
        if turn < 1e-6:
            out.append(p)
            continue
        t = radius * math.tan(turn / 2)
        t_max = 0.5 * min(la, lb)
        rr = radius if t <= t_max else t_max / math.tan(turn / 2)
        t = rr * math.tan(turn / 2)
        start, end = p - t * a, p + t * b
        normal = np.array([-a[1], a[0]]) * (1.0 if a[0] * b[1] - a[1] * b[0] > 0 else -1.0)
        centre = start + rr * normal
        v0, v1 = start - centre, end - centre
        ang0, ang1 = math.atan2(v0[1], v0[0]), math.atan2(v1[1], v1[0])
        sweep = (ang1 - ang0 + math.pi) % (2 * math.pi) - math.pi
        k = max(int(abs(sweep) * rr / step), 4)
        for s_ in np.linspace(0.0, 1.0, k + 1):
            ang = ang0 + s_ * sweep
            out.append(centre + rr * np.array([math.cos(ang), math.sin(ang)]))
    out.append(corners[-1])
    return np.array(out)


def raster_xy(cfg: PathConfig) -> np.ndarray:
    """Dense xy of a raster path: the zig-zag with its turns rounded to spacing / 2."""
    rounded = fillet(raster_corners(cfg), cfg.spacing / 2, cfg.resolution / 4)
    keep = np.r_[True, np.linalg.norm(np.diff(rounded, axis=0), axis=1) > 1e-12]
    rounded = rounded[keep]
    dense = [rounded[0]]
    for p0, p1 in zip(rounded[:-1], rounded[1:]):
        n = max(int(np.linalg.norm(p1 - p0) / (cfg.resolution / 4)), 1)
        t = np.linspace(0, 1, n + 1)[1:, None]
        dense.extend(p0 + t * (p1 - p0))
    return np.array(dense)


def _read_csv(path: Path) -> np.ndarray:
    if not path.is_file():
        raise PathError(f"csv path file not found: {path}")
    rows = []
    with path.open() as fh:
        for i, row in enumerate(csv.reader(fh)):
            if not row or row[0].strip().startswith("#"):
                continue
            try:
                vals = [float(v) for v in row]
            except ValueError:
                if i == 0:
                    continue  # header
                raise PathError(f"{path}:{i + 1}: not three numbers: {row}") from None
            if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
                raise PathError(f"{path}:{i + 1}: need x,y,z finite, got {row}")
            rows.append(vals)
    if len(rows) < 2:
        raise PathError(f"{path}: a csv path needs at least 2 points")
    return np.array(rows)


def turn_accel_per_speed2(normals: np.ndarray, s: np.ndarray, window: float) -> np.ndarray:
    """beta(s) [rad/m^2]: the probe's angular acceleration per squared path speed where it
    follows the normal along the path, as the controller feeds it forward: the turn rate is
    v (n x dn/ds), averaged over ``window`` metres of path (controller.align_window), so its
    change over that window, per metre, times v^2 is the wrist's angular acceleration. A
    curvature step (a fillet meeting a flat) gives a finite beta: the window ramps it."""
    k = np.cross(normals, np.gradient(normals, s, axis=0))  # rad/m, the turn per metre
    ds = float(s[1] - s[0]) if len(s) > 1 else 1.0
    h = max(int(round(0.5 * max(window, ds) / ds)), 1)
    if len(s) <= 2 * h:
        return np.zeros(len(s))
    # the turn averaged over the window centred at each sample, then its change per metre
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(k, axis=0)])
    idx = np.arange(len(s))
    lo, hi = np.clip(idx - h, 0, len(s) - 1), np.clip(idx + h, 0, len(s) - 1)
    k_avg = (c[hi + 1] - c[lo]) / (hi - lo + 1)[:, None]
    beta = np.linalg.norm(np.gradient(k_avg, s, axis=0), axis=1)
    return beta


RETARE_WINDOW = 0.25  # share of controller.retare_interval either side of a due lift searched
RETARE_TURN = 20.0  # 1/m: a turn this sharp (radius 50 mm) is a corner worth waiting for


def retare_points(
    s: np.ndarray, t: np.ndarray, curvature: np.ndarray, interval: float
) -> np.ndarray:
    """Arc lengths [m] of the lifts for a re-tare every ``interval`` [s] of trace (``t``
    [s]: the samples' planned times): each at the sharpest turn (``curvature`` [1/m]; a
    raster's line change, a polyline's corner) within ``RETARE_WINDOW`` x ``interval`` of
    its due time, else at the due time; none within that window of the trace's end (the
    drift then has no time to grow)."""
    if interval <= 0.0 or len(s) < 3:
        return np.zeros(0)
    duration = float(t[-1])
    window = RETARE_WINDOW * interval
    lifts: list[float] = []
    last = 0.0
    while last + interval < duration - window:
        due = last + interval
        near = np.flatnonzero((t >= due - window) & (t <= due + window))
        near = near[(near > 0) & (near < len(s) - 1)]
        if len(near) == 0:
            break
        k = int(near[np.argmax(curvature[near])])
        if curvature[k] < RETARE_TURN:  # no corner near: lift when due
            k = int(near[np.argmin(np.abs(t[near] - due))])
        lifts.append(float(s[k]))
        last = float(t[k])
    return np.asarray(lifts, dtype=float)


class PlannedPath:
    """A path resampled by arc length on the nominal surface, base frame."""

    def __init__(self, scenario: Scenario) -> None:
        self.surface = Surface(scenario.workpiece)
        cfg = scenario.path
        xy = _xy_curve(cfg, self.surface)
        pts_wp = np.array([self.surface.project_wp(x, y) for x, y in xy])
        seg = np.linalg.norm(np.diff(pts_wp, axis=0), axis=1)
        s_dense = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(s_dense[-1])
        if self.length < MIN_LENGTH:
            raise PathError(f"path is degenerate: {self.length * 1e3:.3f} mm long (< 1 mm)")
        n = max(int(math.ceil(self.length / cfg.resolution)), 2)
        self.s = np.linspace(0.0, self.length, n + 1)
        xs = np.interp(self.s, s_dense, xy[:, 0])
        ys = np.interp(self.s, s_dense, xy[:, 1])
        pts = np.array([self.surface.project_wp(x, y) for x, y in zip(xs, ys)])
        nrm = np.array([self.surface.normal_wp(x, y) for x, y in zip(xs, ys)])
        R, p0 = self.surface.R_base_wp, self.surface.p_base_wp
        self.points = pts @ R.T + p0
        self.normals = nrm @ R.T
        self.tangents = path_tangents(self.points, self.s)
        dtan = np.gradient(self.tangents, self.s, axis=0)
        self.curvature = np.linalg.norm(dtan, axis=1)  # 1/m
        self.turn_beta = turn_accel_per_speed2(
            self.normals, self.s, scenario.controller.align_window
        )  # rad/m^2: the probe's turn acceleration at speed v is beta v^2
        v_turn = (
            np.sqrt(cfg.turn_accel / np.maximum(self.turn_beta, 1e-12))
            if cfg.turn_accel > 0
            else None
        )
        self.profile = SpeedProfile.plan(self.s, self.curvature, cfg.speed, cfg.accel, v_turn)
        self.speed_note = self._speed_note(cfg, v_turn)
        self.duration = self.profile.duration
        ctl = scenario.controller
        self.retare_s = retare_points(  # no tare at all (controller.tare off): no re-tare
            self.s, self.profile.t, self.curvature, ctl.retare_interval if ctl.tare else 0.0
        )
        if len(self.retare_s):
            at = ", ".join(f"{x * 1e3:.0f}" for x in self.retare_s)
            self.speed_note += f"; lifts for a re-tare at s = {at} mm"
        self.resolution = float(self.s[1] - self.s[0])

    def _speed_note(self, cfg: PathConfig, v_turn: np.ndarray | None) -> str:
        """What the timing law did to ``path.speed``, in words (the planner logs it)."""
        prof = self.profile
        v_peak = float(np.max(prof.v))
        limits = []
        if prof.curvature_limited:
            v_c = float(np.min(np.sqrt(cfg.accel / np.maximum(self.curvature, 1e-12))))
            limits.append(
                f"down to {v_c * 1e3:.1f} mm/s where the path curves (path.accel {cfg.accel:g} "
                "m/s^2)"
            )
        if prof.turn_limited and v_turn is not None:
            limits.append(
                f"down to {float(np.min(v_turn)) * 1e3:.1f} mm/s where the probe turns fastest "
                f"(path.turn_accel {cfg.turn_accel:g} rad/s^2)"
            )
        head = (
            f"path.speed {cfg.speed * 1e3:.1f} mm/s, planned peak {v_peak * 1e3:.1f} mm/s, "
            f"trace {prof.duration:.2f} s"
        )
        return head + ("; slowed " + "; ".join(limits) if limits else "")

    def check_reach(self, scenario: Scenario) -> None:
        """Limit-aware IK (several starts) at the stand-off pose, and along the path every
        ``REACH_STEP`` (followed from the last point, several starts where that is lost),
        the probe along -normal; PathError naming the first point that fails."""
        kin = ArmKinematics(scenario.probe, scenario.robot.model)
        q = np.asarray(scenario.robot.q0, dtype=float)
        r = scenario.probe.radius
        ctl = scenario.controller
        standoff = self.points[0] + self.normals[0] * (r + ctl.approach_offset)
        try:
            move = plan_approach(
                kin, self.surface, q, standoff, self.normals[0], r, ctl.approach_offset,
                ctl.approach_speed, scenario.robot.workspace_margin,
                path_targets(self.points, self.normals, r),
            )  # fmt: skip
        except KinematicsError as exc:
            if "did not converge" in str(exc):
                first = self.points[0] + r * self.normals[0]
                try:
                    kin.solve_ik(first, -self.normals[0], q, iterations=400, tol=1e-7)
                except KinematicsError:
                    raise PathError(
                        f"the path's first point {np.round(self.points[0], 4).tolist()} m is "
                        "out of the arm's reach with the probe along the surface normal (and "
                        "the stand-off point above it)"
                    ) from None
                raise PathError(
                    f"the stand-off point {np.round(standoff, 4).tolist()} m above the path's "
                    "first point is out of the arm's reach with the probe along the surface "
                    "normal (the point itself is within it: a smaller "
                    f"controller.approach_offset than {ctl.approach_offset:g} m may do)"
                ) from None
            raise PathError(f"no safe approach: {exc}") from None
        q = move.waypoints[-1]
        # every REACH_STEP of the path, followed from the stand-off configuration as the
        # trace does (a reach of its own from several starts only where that is lost): a
        # stretch out of reach between sparse checks was found by the trace, mid-way
        count = max(REACH_CHECKS, int(np.ceil(float(self.s[-1]) / REACH_STEP)) + 1)
        idx = np.unique(np.linspace(0, len(self.s) - 1, count).astype(int))
        for i in idx:
            target = self.points[i] + r * self.normals[i]
            q_next = kin.follow_ik(target, -self.normals[i], q, tol=1e-7)
            if q_next is not None:
                q = q_next
                continue
            try:
                q = kin.solve_ik(target, -self.normals[i], q, iterations=400, tol=1e-7)
            except KinematicsError:
                raise PathError(
                    f"path point {np.round(self.points[i], 4).tolist()} m (s = {self.s[i]:.3f} m) "
                    "is out of the arm's reach with the probe along the surface normal"
                ) from None

    def to_msg(self) -> PathMsg:
        return PathMsg(
            tick=0, stamp=0.0, wall_ns=now_ns(), points=self.points.copy(),
            normals=self.normals.copy(), s=self.s.copy(), t=self.profile.t.copy(),
            v=self.profile.v.copy(), duration=float(self.duration),
            start_normal=self.normals[0].copy(), retare_s=self.retare_s.copy(),
        )  # fmt: skip
