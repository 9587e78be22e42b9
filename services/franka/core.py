"""The Franka driver's pure core: a real arm's readings into the robot interface's state,
the controller's command into a velocity target within the arm's limits (no I/O, no franky).

The arm's own 1 kHz loop runs in libfranka's real-time thread (franky-control); this core
sees it at the control rate: joint positions and velocities with the robot's time [ms], and
the wrist sensor's samples since the previous state. The state carries the tip pose from
the configured arm model (``robot.model``, the same Pinocchio model the controller, planner
and IK use), the sensor's samples turned from its measuring frame (``sensor.mount_rpy``)
into the flange-aligned sensor frame and into the world, and the tip pose of each sample
interpolated between the two states' poses.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from common.config import Scenario
from common.geometry import rpy_to_matrix
from common.guard import ActuatorGuard
from common.kinematics import ArmKinematics
from common.messages import RobotState, now_ns


class FrankaCore:
    """Readings in, states out; ``tick`` runs on the robot's own clock (1 ms per servo tick,
    from the first state), so a late or skipped control period shows as a tick gap."""

    def __init__(self, scenario: Scenario) -> None:
        self.sc = scenario
        self.kin = ArmKinematics(scenario.probe, scenario.robot.model)
        self.dt = scenario.run.dt
        self.control_ticks = scenario.run.control_ticks
        self.dq_max = self.kin.dq_max * scenario.robot.dynamics_factor  # rad/s
        self.R_mount = rpy_to_matrix(scenario.sensor.mount_rpy)
        self.t0_ms: int | None = None
        self.tick = 0
        self.clamped_count = 0
        self.held_samples = 0  # sensor samples repeated because none came for a servo tick
        self.dropped_samples = 0  # samples beyond the backlog's bound, dropped oldest first
        self._backlog: deque[np.ndarray] = deque()
        self.guard: ActuatorGuard | None = None
        self.fault = ""
        self._last_wrench = np.zeros(6)
        self._last_tip: np.ndarray | None = None
        self.dq_target = np.zeros(7)
        self.last_clamped = False

    def tick_of(self, robot_ms: int) -> int:
        """The servo tick of the robot's time ``robot_ms`` (0 at the first state)."""
        if self.t0_ms is None:
            self.t0_ms = int(robot_ms)
        return int(round((int(robot_ms) - self.t0_ms) * 1e-3 / self.dt))

    def clamp(self, dq_cmd: np.ndarray) -> np.ndarray:
        """The command within the arm's joint velocity limits (scaled by
        ``robot.dynamics_factor``), the whole vector scaled so the direction is kept."""
        dq = np.asarray(dq_cmd, dtype=float)
        ratio = float(np.max(np.abs(dq) / self.dq_max))
        self.last_clamped = ratio > 1.0
        if self.last_clamped:
            self.clamped_count += 1
            dq = dq / ratio
        self.dq_target = dq.copy()
        return dq

    def sensor_wrench(self, raw: np.ndarray) -> np.ndarray:
        """A reading in the sensor's measuring frame -> the flange-aligned sensor frame."""
        R = self.R_mount
        return np.concatenate([R @ raw[:3], R @ raw[3:]])

    def _period_samples(self, wrenches: list[np.ndarray], n: int) -> list[np.ndarray]:
        """``n`` readings (sensor frame) for the period's ``n`` servo ticks, oldest first,
        from the backlog of what came (a sample that arrives just after a state goes out is the next
        period's first, not lost). Fewer than ``n`` (a slower sensor, lost records): the
        period's first ticks hold the last sample (``held_samples``); a backlog beyond two
        periods' worth (a faster sensor) keeps its newest (``dropped_samples``)."""
        self._backlog.extend(wrenches)
        while len(self._backlog) > n + 2 * self.control_ticks:
            self._backlog.popleft()
            self.dropped_samples += 1
        got = [self._backlog.popleft() for _ in range(min(n, len(self._backlog)))]
        missing = n - len(got)
        if missing > 0:
            self.held_samples += missing
            got = [self._last_wrench] * missing + got
        self._last_wrench = got[-1]
        return got

    def state(
        self,
        robot_ms: int,
        q: np.ndarray,
        dq: np.ndarray,
        wrenches: list[np.ndarray] | None,
        stale: bool = False,
        late_commands: int = 0,
        command_latency_us: float = -1.0,
        robot_mode: str = "",
        robot_errors: str = "",
        o_f_ext: np.ndarray | None = None,
    ) -> RobotState:
        """The state at the robot's time ``robot_ms``; sets ``fault`` when a limit of the
        guard (force, workspace box) is exceeded by any sample. ``wrenches``: the sensor's
        readings since the last state (its measuring frame); None with ``o_f_ext``, the
        arm's own estimate of the external wrench (``sensor.source = "robot"``)."""
        tick = self.tick_of(robot_ms)
        n = max(1, min(tick - self.tick, 4 * self.control_ticks)) if tick > 0 else 1
        self.tick = tick
        q = np.asarray(q, dtype=float)
        tip, R_tip = self.kin.forward(q)  # placements only: no Jacobian is needed here
        R_ws = self.kin.sensor_rotation()
        if wrenches is None:
            readings = [self.external_wrench_s(np.asarray(o_f_ext, dtype=float), R_ws)]
        else:
            readings = [self.sensor_wrench(np.asarray(w, dtype=float)) for w in wrenches]
        if self.guard is None:
            self.guard = ActuatorGuard(self.sc, tip)
        prev = self._last_tip if self._last_tip is not None else tip
        self._last_tip = tip.copy()
        ws = self._period_samples(readings, n)
        samples_s = np.array(ws)
        samples_w = np.concatenate([samples_s[:, :3] @ R_ws.T, samples_s[:, 3:] @ R_ws.T], 1)
        frac = (np.arange(1, n + 1) / n)[:, None]
        tips = prev[None] + frac * (tip - prev)[None]
        for w, p in zip(samples_w, tips):
            why = self.guard.check(w[:3], p)
            if why and not self.fault:
                self.fault = why
        return RobotState.unchecked(
            tick=tick,
            stamp=tick * self.dt,
            wall_ns=now_ns(),
            q=q.copy(),
            dq=np.asarray(dq, dtype=float).copy(),
            dq_applied=np.asarray(dq, dtype=float).copy(),
            dq_target=self.dq_target.copy(),
            wrench_s=samples_s[-1].copy(),
            wrench_w=samples_w[-1].copy(),
            tip_pos_w=tip.copy(),
            tip_rot_w=R_tip.copy(),
            stale=stale,
            clamped=self.last_clamped,
            late_ticks=0,
            dropped=0,
            command_latency_us=float(command_latency_us),
            late_commands=late_commands,
            samples_wrench_s=samples_s,
            samples_wrench_w=samples_w,
            samples_tip_pos_w=tips,
            samples_tip_rot_w=np.repeat(R_tip[None], n, axis=0),
            robot_mode=robot_mode,
            robot_errors=robot_errors,
        )

    def flange_mismatch(self, q: np.ndarray, O_T_F: np.ndarray) -> tuple[float, float]:
        """How far the flange pose the robot reports (``O_T_F``, 4x4, from its own
        kinematics) lies from this model's at ``q``: (distance [m], angle [deg])."""
        import pinocchio as pin  # noqa: PLC0415

        kin = self.kin
        kin.forward(np.asarray(q, dtype=float))
        ours = kin.data.oMf[kin.model.getFrameId(kin.arm.flange)]
        dp = float(np.linalg.norm(np.asarray(O_T_F)[:3, 3] - ours.translation))
        angle = float(
            np.degrees(np.linalg.norm(pin.log3(np.asarray(O_T_F)[:3, :3].T @ ours.rotation)))
        )
        return dp, angle

    def external_wrench_s(self, o_f_ext: np.ndarray, R_ws: np.ndarray) -> np.ndarray:
        """``sensor.source = "robot"``: the arm's estimated external wrench on its end
        effector (O_F_ext_hat_K, base frame, libfranka's convention) as the load the tool
        puts on a sensor at the flange (sensor frame, ``R_ws`` its rotation in the world).
        Not tested on an arm."""
        f = o_f_ext
        return np.concatenate([R_ws.T @ f[:3], R_ws.T @ f[3:]])
