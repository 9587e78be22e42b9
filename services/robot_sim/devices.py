"""What makes the simulated robot a real one: the F/T sensor and the command path.

:class:`FTSensorModel`: white noise, a constant bias, a random-walk drift and a sample rate
below the loop's (the last sample is held between samples), as real F/T sensors on an arm
(docs/realism.md). :class:`CommandPath`: a transport + filter delay and lost
commands (the robot holds the last command it got, as the Franka controller extrapolates).

Both are seeded from the scenario's ``seed``, each with its own stream, so switching one on
does not change the random numbers of the other.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common.config import RobotConfig, SensorConfig

DRIFT_LEVER = 0.05  # m: torque drift [N m/sqrt(s)] = force drift x this (typical 0.1 N / 5 mN m)
DRAW_BLOCK = 1024  # 6-vectors of normal draws made at once (the same stream, in order)


def _streams(seed: int, n: int) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]


class _Normals6:
    """Standard-normal 6-vectors from ``rng``, drawn DRAW_BLOCK at a time: the same values in
    the same order as one ``standard_normal(6)`` call each, for a fraction of the cost."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._block = np.empty((0, 6))
        self._i = 0

    def next(self) -> np.ndarray:
        if self._i == len(self._block):
            self._block = self._rng.standard_normal((DRAW_BLOCK, 6))
            self._i = 0
        self._i += 1
        return self._block[self._i - 1]


class FTSensorModel:
    """Turns the true load on the sensor into what the sensor reports (sensor frame)."""

    def __init__(self, cfg: SensorConfig, dt: float, seed: int) -> None:
        self.dt = dt
        self._noise_draws, self._drift_draws = (_Normals6(r) for r in _streams(seed, 2))
        self._noise = np.array([cfg.noise] * 3 + [cfg.torque_noise] * 3)
        self._bias = np.asarray(cfg.bias, dtype=float)
        step = cfg.drift * math.sqrt(dt)
        self._drift_step = np.array([step] * 3 + [step * DRIFT_LEVER] * 3)
        self._drift = np.zeros(6)
        self._drifts = step > 0.0
        self.period = 1.0 / cfg.rate
        self._last_sample_index = -1
        self._held = np.zeros(6)

    @property
    def drift(self) -> np.ndarray:
        """The drift accumulated so far [N, N m] (evaluation only)."""
        return self._drift.copy()

    def advance(self) -> None:
        """One loop tick of ``dt`` passes (the drift walks)."""
        if self._drifts:
            self._drift += self._drift_draws.next() * self._drift_step

    def read(self, true_load_s: np.ndarray, time_s: float) -> np.ndarray:
        """The reading at ``time_s``: a new sample if one is due, else the held one."""
        index = int(math.floor(time_s / self.period + 1e-9))
        if index != self._last_sample_index:
            self._last_sample_index = index
            noise = self._noise_draws.next() * self._noise
            self._held = np.asarray(true_load_s, dtype=float) + noise + self._bias + self._drift
        return self._held.copy()


class CommandPath:
    """Delay and loss between the controller's command and the joint servo.

    ``push(dq)`` is called once per tick with the command that arrived for it (or None when
    none did); ``applied()`` is what the robot executes this tick: the command sent
    ``delay`` earlier, and where that one was lost, the last one that got through.
    """

    def __init__(self, cfg: RobotConfig, dt: float, seed: int) -> None:
        (self._rng,) = _streams(seed + 7919, 1)
        self.loss = cfg.packet_loss
        self.delay_ticks = int(round(cfg.delay / dt))
        self._queue: deque[np.ndarray | None] = deque()
        self._held = np.zeros(7)
        self.lost = 0

    def push(self, dq: np.ndarray | None) -> np.ndarray:
        """Send one tick's command through; returns the command applied this tick."""
        if dq is not None and self.loss > 0.0 and self._rng.random() < self.loss:
            self.lost += 1
            dq = None
        self._queue.append(dq)
        if len(self._queue) <= self.delay_ticks:
            out: np.ndarray | None = None
        else:
            out = self._queue.popleft()
        if out is not None:
            self._held = out
        return self._held

    def reset(self) -> None:
        """Forget queued and held commands (after a stop: nothing old is replayed)."""
        self._queue.clear()
        self._held = np.zeros(7)


# The Panda's published joint limits (Franka's control parameters): acceleration [rad/s^2]
# and jerk [rad/s^3] per joint; velocity from the URDF.
PANDA_DDQ_MAX = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
PANDA_DDDQ_MAX = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])


class MotionGenerator:
    """The robot's joint motion generator: each servo tick it moves the joint velocity toward
    the target (the last command) within the acceleration and jerk limits, so a command that
    changes once per control period, or a stop, is followed as the arm can: a step becomes a
    jerk-limited ramp that lands on the target without overshoot."""

    def __init__(self, dt: float, ddq_max: np.ndarray, dddq_max: np.ndarray) -> None:
        self.dt = dt
        self.a_max = np.asarray(ddq_max, dtype=float)
        self.j_max = np.asarray(dddq_max, dtype=float)
        self._two_j = 2.0 * self.j_max
        self._j_dt = self.j_max * dt
        self.v = np.zeros(len(self.a_max))  # rad/s, the velocity it commands
        self.a = np.zeros(len(self.a_max))  # rad/s^2
        self.limited = False  # the last tick's target was not reached at once
        # the target reached with an acceleration within one tick's jerk: a held target
        # is kept with nothing else to compute (the usual servo tick between commands)
        self._v_list: list[float] | None = None

    def reset(self, v: np.ndarray | None = None) -> None:
        self.v = np.zeros_like(self.a_max) if v is None else np.asarray(v, dtype=float).copy()
        self.a = np.zeros_like(self.a_max)
        self._v_list = None

    def follow(self, v: np.ndarray, changed: np.ndarray) -> None:
        """The joints ``changed`` were held to ``v`` [rad/s] (a limit): go on from there."""
        self.v = np.where(changed, v, self.v)
        self.a = np.where(changed, 0.0, self.a)
        self._v_list = None

    def step(self, target: np.ndarray) -> np.ndarray:
        """The joint velocity [rad/s] for this tick toward ``target`` [rad/s]."""
        dt, j_dt = self.dt, self._j_dt
        target = np.asarray(target, dtype=float)
        if self._v_list is not None and target.tolist() == self._v_list:
            # e = 0: reached at once (a_cap = 0 = |e / dt|, |0 - a| within the jerk's step)
            self.a = (target - self.v) / dt
            self.v = target.copy()
            return target.copy()
        e = target - self.v
        # the acceleration from which the jerk limit brings it to zero exactly at the target
        a_cap = np.minimum(np.sqrt(self._two_j * np.abs(e)), self.a_max)
        a_direct = e / dt  # reaching the target this tick
        reach = (np.abs(a_direct) <= a_cap) & (np.abs(a_direct - self.a) <= j_dt)
        if np.count_nonzero(reach) == reach.size:  # usual in a trace: the target, exactly
            self.limited = False
            self.a = a_direct
            self.v = target.copy()
            small = np.count_nonzero(np.abs(a_direct) <= j_dt) == reach.size
            self._v_list = self.v.tolist() if small else None
            return target.copy()
        a_want = np.sign(e) * np.minimum(np.abs(a_direct), a_cap)
        a = self.a + np.clip(a_want - self.a, -j_dt, j_dt)
        v = self.v + a * dt
        land = reach | (np.sign(target - v) != np.sign(e))  # reached, or would pass it
        v = np.where(land, target, v)
        a = np.where(land, a_direct, a)
        self.limited = True
        self.v, self.a = v, a
        self._v_list = None
        return v.copy()
