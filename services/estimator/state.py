"""The estimator's state that its methods share and update: the moving-average mu window
(eq. 32), the normal estimate with its filter state, the outlier count, and the output
message. A method receives it (``services.estimator.methods``); the core owns it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.config import EstimatorConfig
from common.geometry import norm3
from common.messages import ControllerStatus, Estimate, now_ns


class Sample(NamedTuple):
    """One servo tick's sensor sample and tip pose (a state carries one per servo tick)."""

    tick: int
    stamp: float  # s
    wrench_w: np.ndarray  # N, N m: the reading in the world frame (gravity not removed)
    wrench_s: np.ndarray  # N, N m: the reading as the sensor gave it (a held sample repeats)
    tip_pos_w: np.ndarray  # m
    tip_rot_w: np.ndarray


AWAY_PHASES = ("lift", "tare", "seek")  # off the part between two stretches of one trace


def resuming(status: ControllerStatus | None) -> bool:
    """The trace has begun and the probe is off the part for a re-tare (it comes back to
    the same part): what the methods learnt of the part is kept meanwhile."""
    return status is not None and status.trace_tick >= 0 and status.phase in AWAY_PHASES


class EstimatorState:
    """What the methods read and write each tick; ``dt`` [s], ``radius`` [m] of the ball,
    ``stiffness`` [N/m] of its tip along the probe axis."""

    def __init__(self, cfg: EstimatorConfig, dt: float, radius: float, stiffness: float) -> None:
        self.cfg = cfg
        self.dt = dt
        self.radius = radius
        self.stiffness = stiffness
        self.v_eps = cfg.v_eps  # m/s: the slip threshold (the core bounds it by the path's speed)
        m = cfg.window
        if cfg.weights == "uniform":
            w = np.ones(m)
        else:  # linear: w_1 (newest) = m ... w_m (oldest) = 1
            w = np.arange(m, 0, -1, dtype=float)
        self.weights = w * (m / w.sum())  # sum to m, eq. 32 then averages
        self._mu = np.zeros(m)  # ring buffer, newest at self._head - 1
        self.count = 0  # mu_k samples pushed so far
        self._head = 0
        self.mu_bar = cfg.mu0
        self.mu_k = cfg.mu0
        self.n_hat = np.array([0.0, 0.0, 1.0])
        # the normal the controller follows (None: n_hat itself; a method that low-passes
        # what it passes on sets it)
        self.n_cmd: np.ndarray | None = None
        self.s1 = self.n_hat.copy()  # the normal filter's state (Brown's s1, s2)
        self.s2 = self.n_hat.copy()
        self.alpha = dt / (cfg.filter_tau + dt) if cfg.filter_tau > 0 else 1.0
        self.cos_max = math.cos(math.radians(cfg.max_step_deg))
        self.rejected = 0
        self.reopened = 0  # the local filter's slope let go after a run of dropped tilts
        self.warmup = 0  # mu_k samples before the normal is first updated (set by the core)
        # whether this sample's estimate is sent (the core: the last sample of a state only;
        # the earlier ones update every filter but build no message)
        self.emit = True

    def window_mean(self) -> float:
        """Weighted mean of the last min(count, m) mu_k, newest weighted by w_1 (eq. 32)."""
        n = min(self.count, self.cfg.window)
        if n == 0:
            return self.cfg.mu0
        idx = (self._head - 1 - np.arange(n)) % self.cfg.window
        w = self.weights[:n]
        return float(np.dot(w, self._mu[idx]) / w.sum())

    def push(self, mu: float) -> None:
        """One mu_k into the moving-average window."""
        self._mu[self._head] = mu
        self._head = (self._head + 1) % self.cfg.window
        self.count += 1

    def hold_reference(self, status: ControllerStatus | None) -> None:
        """Outside the trace the estimate is the controller's reference normal N."""
        n_ref = status.n_used if status is not None else self.n_hat
        self.n_hat = np.asarray(n_ref, dtype=float) / max(norm3(n_ref), 1e-12)
        self.n_cmd = None

    def estimate(
        self, state: Sample, n_raw: np.ndarray, f_s: np.ndarray, f_n: float, valid: bool
    ) -> Estimate | None:
        """The output message of this tick (built by this process: not re-validated), or
        None for a sample whose estimate is not sent (``emit``)."""
        if not self.emit:
            return None
        n_cmd = self.n_hat if self.n_cmd is None else self.n_cmd
        return Estimate.unchecked(
            tick=state.tick, stamp=state.stamp, wall_ns=now_ns(), n_hat=self.n_hat.copy(),
            n_cmd=n_cmd.copy(), n_raw=n_raw, f_s_w=f_s, f_n=f_n, mu_bar=float(self.mu_bar),
            mu_k=float(self.mu_k), valid=valid,
        )  # fmt: skip
