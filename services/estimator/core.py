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

Choices where the paper is silent or unsafe (docs/design.md: the paper's ambiguities 2-4):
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

import numpy as np

from common.config import EstimatorConfig, ProbeConfig, Scenario, WorkpieceConfig
from common.geometry import norm3
from common.messages import SLIDING_PHASES, ControllerStatus, Estimate, RobotState
from common.tool import ComAcceleration, ToolModel
from services.estimator import local as _local  # noqa: F401 (registers "local")
from services.estimator.methods import NormalMethod, Tick, make_method
from services.estimator.state import EstimatorState, Sample
from services.estimator.torque import LateralForce


class EstimatorCore:
    def __init__(
        self, cfg: EstimatorConfig, probe: ProbeConfig, dt: float,
        workpiece: WorkpieceConfig | None = None, path_speed: float | None = None,
    ) -> None:  # fmt: skip
        """``workpiece``: the nominal part (what the estimator is told), for "fit";
        ``path_speed`` [m/s]: the planned speed (``path.speed``), which bounds the slip
        threshold (``estimator.v_eps_share``; None: ``v_eps`` alone)."""
        self.cfg = cfg
        self.dt = dt
        self.tool = ToolModel(probe)
        self._com_acc = ComAcceleration(self.tool, probe.length, dt)
        self.state = EstimatorState(cfg, dt, probe.radius, probe.stiffness)
        if path_speed is not None and cfg.v_eps_share > 0.0:
            self.state.v_eps = min(cfg.v_eps, cfg.v_eps_share * path_speed)
        self.lateral = (
            LateralForce(self.tool, probe.length, probe.stiffness, dt, cfg.force_noise,
                         cfg.torque_noise)
            if cfg.torque
            else None
        )  # fmt: skip
        self.method: NormalMethod = make_method(self.state, workpiece)
        # only Algorithm 1 (and the methods built on it) needs mu first
        self.state.warmup = int(round(cfg.warmup / dt)) if self.method.needs_mu else 0

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> EstimatorCore:
        """The estimator as a run configures it: told the nominal part and the planned
        speed (``[workpiece]``, ``path.speed``), nothing of ``[world]``."""
        return cls(
            scenario.estimator, scenario.probe, scenario.run.dt, scenario.workpiece,
            path_speed=scenario.path.speed,
        )  # fmt: skip

    def update(self, state: RobotState, status: ControllerStatus | None) -> Estimate:
        """The estimate of ``state.tick``: Algorithm 1 on every sensor sample the state
        carries (one per servo tick since the previous state, oldest first), with the
        controller's previous status; the estimate after the last sample."""
        cfg = self.cfg
        # what the status gives holds for every sample of the state: taken once
        offset = status.wrench_offset_s if status is not None else None  # the controller's tare
        if status is not None:
            v_hat = {
                "contact": status.v_contact,
                "v_des": status.v_des,
                "measured": status.v_measured,
            }[cfg.velocity]
            # the survey's circle is measured as the trace is: in contact, sliding
            phase = "trace" if status.phase in SLIDING_PHASES else status.phase
        else:
            v_hat, phase = np.zeros(3), "approach"
        speed = float(norm3(v_hat))
        moving = speed > self.state.v_eps
        in_trace = phase == "trace"
        n = len(state.samples_wrench_s)
        est: Estimate | None = None
        for i in range(n):
            sample = Sample(
                tick=state.tick - n + 1 + i, stamp=state.stamp - (n - 1 - i) * self.dt,
                wrench_w=state.samples_wrench_w[i], wrench_s=state.samples_wrench_s[i],
                tip_pos_w=state.samples_tip_pos_w[i],
                tip_rot_w=state.samples_tip_rot_w[i],
            )  # fmt: skip
            acc = (
                self._com_acc.update(sample.tick, sample.tip_pos_w, sample.tip_rot_w)
                if cfg.inertia
                else None
            )
            f_s = self.tool.surface_force_w(sample.wrench_w, sample.tip_rot_w, offset, acc)
            if self.lateral is not None:
                f_s = self.lateral(
                    sample.tick, sample.wrench_s, sample.wrench_w, sample.tip_rot_w, f_s,
                    offset, acc, self.state.n_hat,
                )  # fmt: skip
            loaded = float(norm3(f_s)) > cfg.f_min
            t = Tick(sample, status, phase, f_s, v_hat, speed, moving, in_trace, loaded)
            f_n_vec = self.method.normal_force(t)
            f_n_norm = float(norm3(f_n_vec))
            n_raw = f_n_vec / f_n_norm if f_n_norm > 1e-9 else self.state.n_hat.copy()
            self.state.emit = i == n - 1  # the state's estimate: its last sample's
            est = self.method.update(t, n_raw, f_n_norm)
        assert est is not None
        return est

    # what the node and the tests read of the state
    @property
    def n_hat(self) -> np.ndarray:
        return self.state.n_hat

    @property
    def mu_bar(self) -> float:
        return self.state.mu_bar

    @property
    def rejected(self) -> int:
        return self.state.rejected

    @property
    def reopened(self) -> int:
        """Times the local filter let its slope go after a run of dropped force tilts."""
        return self.state.reopened

    def window_mean(self) -> float:
        return self.state.window_mean()

    def push(self, mu: float) -> None:
        self.state.push(mu)
