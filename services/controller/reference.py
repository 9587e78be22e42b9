"""The trace's reference: the trajectory's setpoint on a clock that waits for the arm, and
the nominal normal's turn rate fed forward to the alignment."""

from __future__ import annotations

import numpy as np

from common.config import ControllerConfig
from common.geometry import cross3, norm3
from common.messages import PathMsg, Setpoint
from common.trajectory import Trajectory


class TraceReference:
    """``trajectory``: the planner's timed path (None: setpoints are given per tick)."""

    def __init__(
        self, cfg: ControllerConfig, dt: float, dt_c: float | None = None, accel: float = 0.0
    ) -> None:
        """``dt`` [s]: the servo tick (the trajectory's clock); ``dt_c`` [s]: the control
        period (what the feed-forward steps by; default ``dt``); ``accel`` [m/s^2]: the
        path's acceleration bound, a resume's ramp from rest (0: none)."""
        self.cfg = cfg
        self.dt = dt
        self.dt_c = dt if dt_c is None else dt_c
        self.trajectory: Trajectory | None = None
        self.time_debt_ticks = 0.0  # trace ticks the clock was held back (arm behind)
        self.end_point = np.zeros(3)  # m, the path's last point (set by follow)
        self.last_tick = -1
        self.omega_ff = np.zeros(3)  # rad/s, the nominal normal's turn rate (feed-forward)
        self._traj_time: float | None = None  # s into the trajectory of this tick's setpoint
        self._align_half_t = 0.0  # s, half the feed-forward's window
        self._n_nom_prev: np.ndarray | None = None
        self.accel = accel
        self._ramp: tuple[int, int] | None = None  # (tick, ticks): a resume's clock ramp

    def follow(self, path: PathMsg) -> None:
        """Interpolate ``path`` (the controller then needs no per-tick setpoint messages)."""
        self.trajectory = Trajectory(path, self.dt)
        self.end_point = np.asarray(path.points[-1], dtype=float).copy()
        v_top = float(np.max(path.v)) if len(path.v) else 0.0
        if v_top > 0:
            self._align_half_t = 0.5 * self.cfg.align_window / v_top

    def setpoint(self, tick: int, trace_tick: int, robot_held: bool) -> Setpoint:
        """The trajectory's setpoint for ``tick`` on a clock that stands still while the
        robot holds the arm (a stale-command stop: a paused or late service; the ticks this
        controller did not see because it was itself paused count too), so the trace
        resumes from where the arm is instead of chasing where the clock says. In a normal
        trace the clock is the tick count, exactly. (A clock slowed by the measured lag
        reads a biased contact estimate, e.g. a fixed normal, as lag and stalls.)"""
        assert self.trajectory is not None
        if robot_held and self.last_tick >= 0:
            self.time_debt_ticks += max(tick - self.last_tick, 1)
        self.last_tick = tick
        t = (tick - trace_tick) * self.dt
        if self.time_debt_ticks:
            t -= self.time_debt_ticks * self.dt
        rate = 1.0
        if self._ramp is not None:  # resuming from rest: k ticks in, the clock at k^2 / 2R
            start, ramp = self._ramp
            k = tick - start
            if k < ramp:
                t -= (k - 0.5 * k * k / ramp) * self.dt
                rate = k / ramp
            else:  # up to speed: the ramp's lag stays on the clock
                self.time_debt_ticks += 0.5 * ramp
                t -= 0.5 * ramp * self.dt
                self._ramp = None
        self._traj_time = t
        sp = self.trajectory.setpoint_at(tick, t)
        if rate != 1.0:
            sp = Setpoint.unchecked(
                tick=sp.tick, stamp=sp.stamp, wall_ns=sp.wall_ns, x_des=sp.x_des,
                v_des=sp.v_des * rate, n_nom=sp.n_nom, s=sp.s, length=sp.length, done=sp.done,
            )  # fmt: skip
        return sp

    def resume(self, tick: int, trace_tick: int, away_ticks: int) -> None:
        """The trace (begun at ``trace_tick``) goes on at ``tick`` after ``away_ticks`` off
        the part (a lift for a re-tare): its clock was held all that time, and it starts
        again from rest, its rate rising to the path's over the planned speed there /
        ``accel`` (as the trace's start is planned from rest: a step to the path's speed
        drags the contact behind it)."""
        self.time_debt_ticks += away_ticks
        self.last_tick = tick
        if self.trajectory is not None:
            t = (tick - trace_tick - self.time_debt_ticks) * self.dt  # where the lift left it
            v = self.trajectory.profile.at(t)[1]
            ramp = int(round(v / self.accel / self.dt)) if self.accel > 0 else 0
            self._ramp = (tick, ramp) if ramp > 0 else None

    def update_feedforward(self, sp: Setpoint | None) -> None:
        """omega_ff = n x dn/dt of the nominal normal along the path (zero out of the trace).

        With the trajectory at hand, dn/dt is the central difference of its normal over the
        time the path's top speed takes for ``controller.align_window`` metres (0.33 s for
        5 mm at 15 mm/s, 50 ms at 100 mm/s): the turn averaged over the window, exact on a
        steady turn, and a ramp that starts half a window early where the part's curvature
        steps (a fillet meeting a flat: G1, not G2), so the wrist is not asked for a
        velocity step."""
        if sp is None:
            self.omega_ff = np.zeros(3)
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
            target = cross3(sp.n_nom, (sp.n_nom - self._n_nom_prev) / self.dt_c)
        if target is not None:
            # bounded angular acceleration: a curvature step (a fillet's tangent edges, G1
            # but not G2) would otherwise ask the wrist for a velocity step
            step = target - self.omega_ff
            limit = self.cfg.align_accel * self.dt_c
            norm = norm3(step)
            self.omega_ff = target if norm <= limit else self.omega_ff + step * (limit / norm)
        self._n_nom_prev = np.asarray(sp.n_nom, dtype=float).copy()
