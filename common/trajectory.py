"""The timed trajectory: the planner's path with its timing law, interpolated per tick.

The planner plans once (:mod:`services.planner.core`) and sends the whole timed trajectory
(:class:`common.messages.PathMsg`: points, nominal normals, arc length, and the time and speed
at every sample); the controller interpolates it each tick from its own trace start. Nothing
crosses the network per tick for the path, so the per-tick chain is State(k) -> controller ->
Command(k) only (docs/architecture.md). The same arrays give bit-identical setpoints in-process
and distributed (msgpack carries float64 exactly).
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from common.geometry import norm3
from common.messages import PathMsg, Setpoint


class SpeedProfile:
    """s(t) along a resampled path: at most ``speed``, every acceleration within ``accel``.

    The speed at each sample is bounded by ``speed`` and by sqrt(accel / kappa), kappa the
    3-D path curvature there (the normal curvature of the surface along the path and the
    turning of the path within it): crests, troughs and corners are passed slower, so the
    force loop never has to follow more than ``accel`` normal to the path, and a polyline
    corner is passed at a near stop. A forward and a backward pass bound the along-path
    acceleration by ``accel`` too; the path starts and ends at rest. On a straight line this
    is the trapezoid (cruise at ``speed``).
    """

    def __init__(self, s: np.ndarray, v: np.ndarray, t: np.ndarray) -> None:
        """From the samples' arc length s [m], speed v [m/s] and time t [s] (as planned)."""
        self.s = s
        self.v = v
        self.t = t
        self.length = float(s[-1])
        self.duration = float(t[-1])
        self.curvature_limited = False  # slower somewhere for the path's curvature (accel)
        self.turn_limited = False  # slower somewhere for the probe's turn acceleration
        self._lists: tuple[list[float], list[float], list[float]] | None = None

    @classmethod
    def plan(
        cls, s: np.ndarray, curvature: np.ndarray, speed: float, accel: float,
        v_cap: np.ndarray | None = None,
    ) -> SpeedProfile:  # fmt: skip
        """``v_cap`` [m/s]: a further bound per sample (the probe's turn acceleration)."""
        ds = np.diff(s)
        v_curv = np.sqrt(accel / np.maximum(curvature, 1e-12))
        v_max = np.minimum(speed, v_curv)
        prof_turn = False
        if v_cap is not None:
            prof_turn = bool(np.any(v_cap < v_max))
            v_max = np.minimum(v_max, v_cap)
        v = v_max.copy()
        v[0] = v[-1] = 0.0
        for i in range(len(ds)):  # forward: accelerate at most at accel
            v[i + 1] = min(v[i + 1], math.sqrt(v[i] ** 2 + 2 * accel * ds[i]))
        for i in range(len(ds) - 1, -1, -1):  # backward: brake at most at accel
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * accel * ds[i]))
        dt = 2 * ds / np.maximum(v[:-1] + v[1:], 1e-12)
        prof = cls(s, v, np.concatenate([[0.0], np.cumsum(dt)]))
        prof.curvature_limited = bool(np.any(v_curv < speed))
        prof.turn_limited = prof_turn
        return prof

    def at(self, t: float) -> tuple[float, float]:
        """(s [m], ds/dt [m/s]) at time t [s] after the trace started."""
        if t <= 0:
            return 0.0, 0.0
        if t >= self.duration:
            return self.length, 0.0
        if self._lists is None:  # Python floats: ~5x faster per tick than numpy scalars
            self._lists = (self.t.tolist(), self.s.tolist(), self.v.tolist())
        ts, ss, vs = self._lists
        i = bisect.bisect_right(ts, t) - 1
        h = ts[i + 1] - ts[i]
        tau = t - ts[i]
        v0, v1 = vs[i], vs[i + 1]
        acc = (v1 - v0) / h  # constant acceleration between samples
        return ss[i] + v0 * tau + 0.5 * acc * tau * tau, v0 + acc * tau


def path_tangents(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Unit tangents of a path sampled at arc lengths ``s`` (central differences)."""
    tang = np.gradient(points, s, axis=0)
    return tang / np.linalg.norm(tang, axis=1, keepdims=True)


class Trajectory:
    """A timed path (base frame) and the setpoint of any tick from the trace start."""

    def __init__(self, path: PathMsg, dt: float) -> None:
        self.dt = dt
        self.points = path.points
        self.normals = path.normals
        self.s = path.s
        self.tangents = path_tangents(path.points, path.s)
        self.profile = SpeedProfile(path.s, path.v, path.t)
        self.length = float(path.s[-1])
        self.duration = self.profile.duration
        self.resolution = float(path.s[1] - path.s[0])

    def sample(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point, unit tangent, unit nominal normal) at arc length s, linear between samples."""
        u = min(max(s / self.resolution, 0.0), len(self.s) - 1.0)
        i = min(int(u), len(self.s) - 2)
        w = u - i
        p = (1 - w) * self.points[i] + w * self.points[i + 1]
        t = (1 - w) * self.tangents[i] + w * self.tangents[i + 1]
        n = (1 - w) * self.normals[i] + w * self.normals[i + 1]
        return p, t / norm3(t), n / norm3(n)

    def setpoint(self, tick: int, trace_tick: int) -> Setpoint:
        """Setpoint of ``tick``; ``trace_tick`` is the first trace tick (-1: not yet)."""
        t = (tick - trace_tick) * self.dt if trace_tick >= 0 else 0.0
        return self.setpoint_at(tick, t, trace_tick >= 0)

    def setpoint_at(self, tick: int, t: float, started: bool = True) -> Setpoint:
        """Setpoint ``t`` [s] into the trajectory, labelled ``tick``."""
        s, sdot = self.profile.at(t)
        p, tangent, n = self.sample(s)
        return Setpoint.unchecked(
            tick=tick, stamp=tick * self.dt, wall_ns=0, x_des=p, v_des=sdot * tangent,
            n_nom=n, s=float(s), length=self.length,
            done=started and t >= self.duration,
        )  # fmt: skip
