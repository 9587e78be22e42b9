"""Pure estimator core: Algorithm 1 (friction-compensated surface normal, moving-average mu).

Inputs each tick k: the robot state of tick k (F/T wrench in the world frame) and the
controller's status of tick k-1 (its unprojected velocity ``v_des``, phase and normal).

Algorithm 1 as written, steps 1-12:
    moving = ||v_hat|| > v_eps
    mu_bar = (1/m) sum_i w_i mu_{k-i}                       (eq. 32)
    Omega_v = v v^T / v^T v ; f_perp = (I - Omega_v) f_s     (eq. 28, 31)
    f_tau = -mu_bar ||f_perp|| v_hat / ||v_hat||             (eq. 35)
    f_n = f_s - f_tau  (moving) | f_s (static)               (eq. 36)
    n_raw = f_n / ||f_n||                                    (eq. 37)
    mu_k = ||f_v|| / ||f_perp||  (moving) | mu_{k-1}         (eq. 38)

Choices where the paper is silent or unsafe (README "Estimator choices"; paper-notes 2-4):
- v_hat is the controller's *unprojected* v_des of the previous tick (path feed-forward plus
  tangential feedback), not the projected command, which would make the estimate
  self-referential.
- mu_k keeps its sign: mu_k = -(f_s . v_hat) / ||f_perp||, clipped to [0, mu_max]; friction
  opposes the motion, a force along the motion is not friction.
- weights are normalised so they sum to m (uniform: all 1, eq. 32 is then the plain mean), and
  while fewer than m samples exist the average runs over those present (mu0 only until the
  first sample), so the first moving estimates are not pulled toward mu0.
- The static branch (f_n = f_s) would let any direction inside the friction cone through;
  the normal is only updated in the trace phase, while moving (||v_hat|| > v_eps; at rest it
  is held), when ||f_s|| > f_min, and when the new raw normal lies within max_step_deg of the
  current estimate. Before that the estimate is the
  controller's reference normal N (held during the initial press).
- The raw per-tick normal is smoothed (time constant filter_tau): the noise of one F/T sample
  is ~1 deg at 2 N. ``filter = "double"`` (Brown's double exponential smoothing) has no lag
  while the normal turns at a steady rate (dome, cylinder, sine crests); "single" is a
  first-order low-pass, which lags by filter_tau times the turn rate.
- mu_k enters the moving-average window only while moving with a valid contact force.

The methods (``estimator.method``: Algorithm 1, the fit, the model residual, the tangent
and raw baselines) are classes in ``services.estimator.methods``' registry; this core holds
what they share: the tool's physics, the mu window, the normal's filter state, the output.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import EstimatorConfig, ProbeConfig, WorkpieceConfig
from common.geometry import norm3
from common.messages import ControllerStatus, Estimate, RobotState, now_ns
from common.tool import ComAcceleration, ToolModel
from services.estimator.methods import NormalMethod, Tick, make_method


class EstimatorCore:
    def __init__(
        self, cfg: EstimatorConfig, probe: ProbeConfig, dt: float,
        workpiece: WorkpieceConfig | None = None,
    ) -> None:  # fmt: skip
        """``workpiece``: the nominal part (what the estimator is told), for "fit"."""
        self.cfg = cfg
        self.dt = dt
        self.tool = ToolModel(probe)
        self._com_acc = ComAcceleration(self.tool, probe.length, dt)
        self.radius = probe.radius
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
        self.s1 = self.n_hat.copy()  # the normal filter's state (Brown's s1, s2)
        self.s2 = self.n_hat.copy()
        self.alpha = dt / (cfg.filter_tau + dt) if cfg.filter_tau > 0 else 1.0
        self.cos_max = math.cos(math.radians(cfg.max_step_deg))
        self.rejected = 0
        self.method: NormalMethod = make_method(self, workpiece)
        # only Algorithm 1 (and the methods built on it) needs mu first
        self.warmup = int(round(cfg.warmup / dt)) if self.method.needs_mu else 0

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

    def update(self, state: RobotState, status: ControllerStatus | None) -> Estimate:
        cfg = self.cfg
        offset = status.wrench_offset_s if status is not None else None  # the controller's tare
        acc = (
            self._com_acc.update(state.tick, state.tip_pos_w, state.tip_rot_w)
            if cfg.inertia
            else None
        )
        f_s = self.tool.surface_force_w(state.wrench_w, state.tip_rot_w, offset, acc)
        if status is not None:
            v_hat = {
                "contact": status.v_contact,
                "v_des": status.v_des,
                "measured": status.v_measured,
            }[cfg.velocity]
            phase = status.phase
        else:
            v_hat, phase = np.zeros(3), "approach"
        speed = float(norm3(v_hat))
        moving = speed > cfg.v_eps
        in_trace = phase == "trace"
        loaded = float(norm3(f_s)) > cfg.f_min
        t = Tick(state, status, phase, f_s, v_hat, speed, moving, in_trace, loaded)
        f_n_vec = self.method.normal_force(t)
        f_n_norm = float(norm3(f_n_vec))
        n_raw = f_n_vec / f_n_norm if f_n_norm > 1e-9 else self.n_hat.copy()
        return self.method.update(t, n_raw, f_n_norm)

    def hold_reference(self, status: ControllerStatus | None) -> None:
        """Outside the trace the estimate is the controller's reference normal N."""
        n_ref = status.n_used if status is not None else self.n_hat
        self.n_hat = np.asarray(n_ref, dtype=float) / max(norm3(n_ref), 1e-12)

    def estimate(
        self, state: RobotState, n_raw: np.ndarray, f_s: np.ndarray, f_n: float, valid: bool
    ) -> Estimate:
        """The output message of this tick (built by this process: not re-validated)."""
        return Estimate.unchecked(
            tick=state.tick, stamp=state.stamp, wall_ns=now_ns(), n_hat=self.n_hat.copy(),
            n_raw=n_raw, f_s_w=f_s, f_n=f_n, mu_bar=float(self.mu_bar),
            mu_k=float(self.mu_k), valid=valid,
        )  # fmt: skip
