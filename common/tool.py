"""The tool on the flange, as the controller and estimator know it: one place for its physics.

The F/T sensor measures the load the probe puts on it, in the sensor frame S (the flange's
orientation, so ``R_world_sensor`` is the state's ``tip_rot_w``). In equilibrium

    load_s = R_ws^T (f_surface_w + m g_w) + offset_s

where ``offset_s`` is the sensor's unknown bias (plus slow drift). :class:`Tare` estimates
``offset_s`` from readings taken while the probe hangs in the air and still, removing the
tool's weight with the known tool mass for the orientation of each reading; every later
reading is corrected with it for whatever orientation the probe has then.

The contact lever (``-r n``: from the ball centre to the contact point) is also here, so the
controller's task Jacobian and the velocities of the contact point use one definition.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common.config import ProbeConfig
from common.geometry import cross3

GRAVITY_W = np.array([0.0, 0.0, -9.81])  # m/s^2, world (robot base) frame


class ToolModel:
    """Mass and centre of mass of what hangs below the sensor (probe shaft + ball)."""

    def __init__(self, probe: ProbeConfig) -> None:
        self.mass = probe.mass + probe.ball_mass  # kg
        # centre of mass on the probe axis [m from the sensor]: shaft at half length, ball at
        # the tip (as robot_sim's model places them)
        self.com_s = np.array(
            [0.0, 0.0, (probe.mass * probe.length / 2 + probe.ball_mass * probe.length) / self.mass]
        )
        self.radius = probe.radius

    def weight_load_s(self, R_ws: np.ndarray) -> np.ndarray:
        """The 6-D load [N, N m] the tool's weight alone puts on the sensor, sensor frame."""
        f_s = R_ws.T @ (self.mass * GRAVITY_W)
        return np.concatenate([f_s, cross3(self.com_s, f_s)])

    def surface_force_w(
        self, wrench_w: np.ndarray, R_ws: np.ndarray, offset_s: np.ndarray | None = None,
        com_acc_w: np.ndarray | None = None,
    ) -> np.ndarray:  # fmt: skip
        """Force of the surface on the probe [N, world] from a reading.

        ``wrench_w``: the reading turned into the world frame (``RobotState.wrench_w``);
        ``offset_s``: the tared sensor offset (sensor frame; None: no correction);
        ``com_acc_w``: the tool's centre-of-mass acceleration [m/s^2, world] (None:
        quasi-static). The probe obeys m a = f_surface + m g - load, so while the wrist
        turns the probe fast, the load carries m a that is not the surface's.
        """
        f = wrench_w[:3] - self.mass * GRAVITY_W
        if offset_s is not None:
            f = f - R_ws @ offset_s[:3]
        if com_acc_w is not None:
            f = f + self.mass * com_acc_w
        return f

    def surface_moment_w(
        self, wrench_w: np.ndarray, R_ws: np.ndarray, offset_s: np.ndarray | None = None,
        com_acc_w: np.ndarray | None = None,
    ) -> np.ndarray:  # fmt: skip
        """Moment of the surface's force about the sensor's origin [N m, world] from a
        reading: the torque less the tared offset and the moment of the tool's weight (and
        of its inertial force, ``com_acc_w``), as :meth:`surface_force_w` does for the force
        (m a = f + m g - load, and about the origin c x m a = p x f + c x m g - tau)."""
        c_w = R_ws @ self.com_s  # the sensor's origin -> the tool's centre of mass
        g = GRAVITY_W if com_acc_w is None else GRAVITY_W - com_acc_w
        tau = wrench_w[3:] - cross3(c_w, self.mass * g)
        if offset_s is not None:
            tau = tau - R_ws @ offset_s[3:]
        return tau

    @staticmethod
    def force_across_lever(moment_w: np.ndarray, lever_w: np.ndarray) -> np.ndarray:
        """The part of a force across ``lever_w`` [N, world] from its moment ``moment_w`` about
        the lever's start (``lever_w``: to where the force acts): with m = p x f,
        m x p = |p|^2 f - (p . f) p."""
        return cross3(moment_w, lever_w) / float(np.dot(lever_w, lever_w))

    def contact_lever_w(
        self, R_ws: np.ndarray, length: float, deflection: float, normal_w: np.ndarray
    ) -> np.ndarray:
        """The sensor's origin -> the contact point [m, world]: along the probe axis to the
        ball centre (``length`` less the tip's spring ``deflection``), then ``-r n``."""
        return R_ws[:, 2] * (length - deflection) + self.lever(normal_w, self.radius)

    def com_w(self, tip_pos_w: np.ndarray, R_ws: np.ndarray, length: float) -> np.ndarray:
        """The tool's centre of mass [m, world] from the state's tip pose (the tip sits
        ``length`` along the sensor's z)."""
        return tip_pos_w + R_ws[:, 2] * (self.com_s[2] - length)

    @staticmethod
    def lever(normal_w: np.ndarray, radius: float) -> np.ndarray:
        """Ball centre -> contact point [m, world] for the outward surface normal ``normal_w``."""
        return -radius * np.asarray(normal_w, dtype=float)


class ComAcceleration:
    """The tool's centre-of-mass acceleration [m/s^2, world] from its positions at
    consecutive ticks (second difference, from the joint angles' kinematics: the state's tip
    pose), for :meth:`ToolModel.surface_force_w`. Zero until three consecutive ticks."""

    def __init__(self, tool: ToolModel, length: float, dt: float, step: int = 1) -> None:
        """``dt`` [s] between ticks; ``step``: the ticks between consecutive updates (a
        controller at a lower rate than the servo's)."""
        self.tool, self.length, self.step = tool, length, step
        self.dt = dt * step
        self._hist: list[tuple[int, np.ndarray]] = []

    def update(self, tick: int, tip_pos_w: np.ndarray, R_ws: np.ndarray) -> np.ndarray:
        c = self.tool.com_w(np.asarray(tip_pos_w, dtype=float), R_ws, self.length)
        if self._hist and self._hist[-1][0] != tick - self.step:
            self._hist.clear()  # a gap: the difference would span it
        self._hist.append((tick, c))
        if len(self._hist) > 3:
            del self._hist[0]
        if len(self._hist) < 3:
            return np.zeros(3)
        (_, c0), (_, c1), (_, c2) = self._hist
        return (c2 - 2.0 * c1 + c0) / (self.dt * self.dt)


def tip_deflection(f_s_w: np.ndarray, axis_w: np.ndarray, stiffness: float) -> float:
    """The ball tip's spring deflection [m] under the surface force ``f_s_w`` [N, world]:
    its share along the probe axis ``axis_w`` (flange to tip) over the tip's ``stiffness``
    [N/m]. The ball centre is the nominal (undeflected) tip less this along the axis."""
    return -float(np.dot(f_s_w, axis_w)) / stiffness


class Tare:
    """Running estimate of the sensor offset from readings in free air at rest.

    ``add(wrench_s, R_ws)`` takes one reading; ``offset_s`` is the mean of (reading - weight
    load), ``force_noise`` the standard deviation of the force readings about it [N] (the
    sensor's noise as seen at this sample rate; used for noise-aware thresholds).
    """

    BATCH = 20  # readings per batch mean (20 ms at 1 kHz: longer than a sensor's sample hold)

    def __init__(self, tool: ToolModel) -> None:
        self.tool = tool
        self._sum = np.zeros(6)
        self._sum2 = np.zeros(3)
        self.count = 0
        self._batch = np.zeros(3)
        self._batch_means: list[np.ndarray] = []

    def add(self, wrench_s: np.ndarray, R_ws: np.ndarray) -> None:
        r = np.asarray(wrench_s, dtype=float) - self.tool.weight_load_s(R_ws)
        self._sum += r
        self._sum2 += r[:3] * r[:3]
        self.count += 1
        self._batch += r[:3]
        if self.count % self.BATCH == 0:
            self._batch_means.append(self._batch / self.BATCH)
            self._batch = np.zeros(3)

    @property
    def standard_error(self) -> float:
        """How far the force offset may still be off [N]: the largest per-axis standard
        error of the mean, from the spread of the batch means (batches of ``BATCH``
        readings, so a sensor's sample hold, which repeats each reading for several ticks,
        does not count as independent readings); inf with fewer than 5 batches."""
        nb = len(self._batch_means)
        if nb < 5:
            return math.inf
        b = np.array(self._batch_means)
        return float(np.max(b.std(axis=0, ddof=1)) / math.sqrt(nb))

    @property
    def offset_s(self) -> np.ndarray:
        return self._sum / self.count if self.count else np.zeros(6)

    @property
    def force_noise(self) -> float:
        """Per-axis std of the force readings [N] (RMS over the three axes)."""
        if self.count < 2:
            return 0.0
        mean = self._sum[:3] / self.count
        var = np.maximum(self._sum2 / self.count - mean * mean, 0.0)
        return math.sqrt(float(var.mean()) * self.count / (self.count - 1))


class TrackedTare:
    """The tared offset carried on through a move in free air (the seek), so that it
    follows a drifting sensor up to the touch.

    Each reading less the tool's weight is pulled into the offset by an exponential
    average of time constant ``tau`` [s] once it is ``lag`` [s] old: a touch's force rising
    in the readings before it is detected never enters the offset. For a random-walk drift
    q [N/sqrt(s)] under white noise sigma [N] sampled every dt [s], the average with the
    least error has tau = sigma sqrt(dt) / q (0.09 N at 500 Hz, 0.01 N/sqrt(s): 0.4 s).
    """

    def __init__(
        self, tool: ToolModel, offset_s: np.ndarray, tau: float, lag: float, dt: float
    ) -> None:
        self.tool = tool
        self._offset = np.array(offset_s, dtype=float)
        self._alpha = min(dt / tau, 1.0)
        self._lag = max(int(round(lag / dt)), 0)
        self._pending: deque[np.ndarray] = deque()

    def add(self, wrench_s: np.ndarray, R_ws: np.ndarray) -> None:
        """One reading [N, N m, sensor frame] with the sensor's orientation ``R_ws``."""
        self._pending.append(np.asarray(wrench_s, dtype=float) - self.tool.weight_load_s(R_ws))
        while len(self._pending) > self._lag:
            self._offset += self._alpha * (self._pending.popleft() - self._offset)

    @property
    def offset_s(self) -> np.ndarray:
        """The offset [N, N m, sensor frame] from the readings at least ``lag`` old."""
        return self._offset.copy()
