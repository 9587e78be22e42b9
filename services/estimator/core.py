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
"""

from __future__ import annotations

import math

import numpy as np

from common.config import EstimatorConfig, ProbeConfig, WorkpieceConfig
from common.errors import ConfigError
from common.geometry import Surface, cross3, norm3, perpendicular_basis, skew
from common.messages import ControllerStatus, Estimate, RobotState, now_ns
from common.tool import ComAcceleration, ToolModel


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
        self.surface = Surface(workpiece) if workpiece is not None else None
        if cfg.method == "fit" and self.surface is None:
            raise ConfigError("estimator.method", "'fit' needs the nominal workpiece")
        self._A = np.zeros((6, 6))  # "fit": information matrix of the part's pose error
        self._b = np.zeros(6)
        self.pose_error = np.zeros(6)  # translation [m], rotation vector [rad] (base frame)
        self._S: np.ndarray | None = None
        self._forget = math.exp(-dt / cfg.fit_memory) if cfg.fit_memory > 0 else 0.0
        m = cfg.window
        if cfg.weights == "uniform":
            w = np.ones(m)
        else:  # linear: w_1 (newest) = m ... w_m (oldest) = 1
            w = np.arange(m, 0, -1, dtype=float)
        self.weights = w * (m / w.sum())  # sum to m, eq. 32 then averages
        self._mu = np.zeros(m)  # ring buffer, newest at self._head - 1
        self._count = 0
        self._head = 0
        self.mu_bar = cfg.mu0
        self.mu_k = cfg.mu0
        self.n_hat = np.array([0.0, 0.0, 1.0])
        self._s1 = self.n_hat.copy()
        self._s2 = self.n_hat.copy()
        self._alpha = dt / (cfg.filter_tau + dt) if cfg.filter_tau > 0 else 1.0
        self._cos_max = math.cos(math.radians(cfg.max_step_deg))
        # only Algorithm 1 (and the model method built on it) needs mu first
        needs_mu = cfg.method in ("friction", "model", "fit")
        self._warmup = int(round(cfg.warmup / dt)) if needs_mu else 0
        # "model": the deviation of the measured normal from the nominal one, as a rotation
        # vector [rad] (world), low-passed over residual_tau; learned from the press on
        self.deviation = np.zeros(3)
        self._alpha_dev = dt / (cfg.residual_tau + dt) if cfg.residual_tau > 0 else 1.0
        self.rejected = 0

    def _window_mean(self) -> float:
        """Weighted mean of the last min(count, m) mu_k, newest weighted by w_1 (eq. 32)."""
        n = min(self._count, self.cfg.window)
        if n == 0:
            return self.cfg.mu0
        idx = (self._head - 1 - np.arange(n)) % self.cfg.window
        w = self.weights[:n]
        return float(np.dot(w, self._mu[idx]) / w.sum())

    def _push(self, mu: float) -> None:
        self._mu[self._head] = mu
        self._head = (self._head + 1) % self.cfg.window
        self._count += 1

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
        f_norm = float(norm3(f_s))
        speed = float(norm3(v_hat))
        moving = speed > cfg.v_eps
        in_trace = phase == "trace"
        loaded = f_norm > cfg.f_min

        if cfg.method == "raw":
            f_n_vec = f_s
        elif cfg.method == "tangent" and moving:
            # The contact point's velocity lies in the tangent plane and Coulomb friction acts
            # along it: the force with its component along the slip removed is normal to
            # the surface whatever mu is (and whatever bias is left along the slip).
            u = v_hat / speed
            f_v = float(np.dot(f_s, u))
            f_n_vec = f_s - f_v * u
            f_perp_norm = float(norm3(f_n_vec))
            if in_trace and loaded and f_perp_norm > 1e-9:
                self.mu_k = min(max(-f_v / f_perp_norm, 0.0), cfg.mu_max)
                self._push(self.mu_k)
                self.mu_bar = self._window_mean()
        elif moving:
            self.mu_bar = self._window_mean()
            u = v_hat / speed
            f_v = float(np.dot(f_s, u))
            f_perp = f_s - f_v * u
            f_perp_norm = float(norm3(f_perp))
            f_tau = -self.mu_bar * f_perp_norm * u
            f_n_vec = f_s - f_tau
            if in_trace and loaded and f_perp_norm > 1e-9:
                self.mu_k = min(max(-f_v / f_perp_norm, 0.0), cfg.mu_max)
                self._push(self.mu_k)
        else:
            f_n_vec = f_s  # step 6; the gate below keeps it from tilting the estimate

        f_n_norm = float(norm3(f_n_vec))
        n_raw = f_n_vec / f_n_norm if f_n_norm > 1e-9 else self.n_hat.copy()
        if cfg.method == "model":
            return self._model_update(state, status, f_s, n_raw, f_n_norm, moving, loaded)
        if cfg.method == "fit":
            return self._fit_update(state, status, f_s, n_raw, f_n_norm, moving, loaded)
        valid = False
        if not in_trace:
            self._hold_reference(status)
            self._s1 = self.n_hat.copy()
            self._s2 = self.n_hat.copy()
        elif not loaded or min(self._count, cfg.window) < self._warmup:
            pass  # too little force, or mu not learned yet: hold the estimate
        elif cfg.method != "raw" and not moving:
            pass  # static branch (step 6): any direction in the friction cone fits; hold
        elif float(np.dot(n_raw, self.n_hat)) >= self._cos_max:
            a = self._alpha
            if cfg.filter == "double":  # Brown's double smoothing: no lag on a steady turn
                self._s1 = self._s1 + a * (n_raw - self._s1)
                self._s2 = self._s2 + a * (self._s1 - self._s2)
                n = 2.0 * self._s1 - self._s2
            else:
                n = self.n_hat + a * (n_raw - self.n_hat)
            self.n_hat = n / norm3(n)
            valid = True
        else:
            self.rejected += 1  # an outlier (impact, edge): dropped
        return self._estimate(state, n_raw, f_s, f_n_norm, valid)

    def _hold_reference(self, status: ControllerStatus | None) -> None:
        """Outside the trace the estimate is the controller's reference normal N."""
        n_ref = status.n_used if status is not None else self.n_hat
        self.n_hat = np.asarray(n_ref, dtype=float) / max(norm3(n_ref), 1e-12)

    def _estimate(
        self, state: RobotState, n_raw: np.ndarray, f_s: np.ndarray, f_n: float, valid: bool
    ) -> Estimate:
        return Estimate.unchecked(
            tick=state.tick, stamp=state.stamp, wall_ns=now_ns(), n_hat=self.n_hat.copy(),
            n_raw=n_raw, f_s_w=f_s, f_n=f_n, mu_bar=float(self.mu_bar),
            mu_k=float(self.mu_k), valid=valid,
        )  # fmt: skip

    def _model_update(
        self, state: RobotState, status: ControllerStatus | None, f_s: np.ndarray,
        n_raw: np.ndarray, f_n: float, moving: bool, loaded: bool,
    ) -> Estimate:  # fmt: skip
        """The nominal normal at the desired point, turned by the learned deviation.

        The part's pose and shape errors turn the true normal away from the nominal one by
        a rotation that changes slowly along the path, while the nominal geometry supplies
        the fast turning (dome, cylinder, sine crests). So the deviation is averaged over
        ``residual_tau`` (~10x Algorithm 1's filter: ~3x less noise) without lag on turns.
        During the press (static: no friction is commanded) the raw force direction
        already gives the deviation at the first point, so the trace starts with it.
        """
        cfg = self.cfg
        phase = status.phase if status is not None else "approach"
        n_nom = status.n_nom if status is not None else self.n_hat
        valid = False
        if phase == "press" and loaded:
            n_static = f_s / max(norm3(f_s), 1e-12)
            self.deviation += self._alpha_dev * (cross3(n_nom, n_static) - self.deviation)
        elif phase == "trace":
            n_pred = _rotate(n_nom, self.deviation)
            if (
                loaded
                and moving
                and min(self._count, cfg.window) >= self._warmup
                and float(np.dot(n_raw, n_pred)) >= self._cos_max
            ):
                self.deviation += self._alpha_dev * (cross3(n_nom, n_raw) - self.deviation)
                valid = True
            elif loaded and moving and min(self._count, cfg.window) >= self._warmup:
                self.rejected += 1
        elif phase not in ("trace", "retract", "done", "failed"):
            self.deviation = np.zeros(3)
        if phase in ("trace", "retract"):
            self.n_hat = _rotate(n_nom, self.deviation)
        else:
            self._hold_reference(status)
        return self._estimate(state, n_raw, f_s, f_n, valid)

    def _nominal(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest point and outward normal of the nominal part to ``p`` (base frame)."""
        srf = self.surface
        assert srf is not None
        q_wp, m_wp = srf.closest_point_normal_wp(srf.to_wp(p))
        return srf.to_base(q_wp), srf.R_base_wp @ m_wp

    def _fit_update(
        self, state: RobotState, status: ControllerStatus | None, f_s: np.ndarray,
        n_raw: np.ndarray, f_n: float, moving: bool, loaded: bool,
    ) -> Estimate:  # fmt: skip
        """The nominal part moved by a small rigid motion (t, w) fitted to what was traced.

        Each tick in contact gives one equation from the kinematics: the ball centre is r
        above the real surface, so its distance d from the nominal one is the part's
        displacement there along the nominal normal m: m . (t + w x r_q) = d (the
        point-to-plane linearisation; r_q from the part's origin). Moving (or pressing) with
        a valid force adds two from Algorithm 1's normal: n_raw - m = w x m - S (t + w x r_q)
        in the tangent plane (S: the nominal surface's shape operator). A recursive least
        squares with a memory of ``fit_memory`` s weighs them by their noise. The contact
        points come from the joint angles (drift-free), so where the traced path spans the
        surface the tilt no longer rests on the drifting force alone, and a part shifted on
        a curved surface (which turns its normal *along* the path) is fitted as the shift it
        is. The normal is then the nominal one at the back-moved point, turned by w.
        """
        cfg = self.cfg
        phase = status.phase if status is not None else "approach"
        valid = False
        if status is None or phase not in ("press", "trace", "retract"):
            self._A[:] = 0.0
            self._b[:] = 0.0
            self.pose_error = np.zeros(6)
            self._S = None
            self._hold_reference(status)
            return self._estimate(state, n_raw, f_s, f_n, valid)
        srf = self.surface
        assert srf is not None
        ball = status.x_cnt_hat + self.radius * status.n_used
        q, m = self._nominal(ball)
        r_q = q - srf.p_base_wp
        if loaded and phase in ("press", "trace"):
            self._A *= self._forget
            self._b *= self._forget
            d = float(np.dot(ball - q, m)) - self.radius
            h = np.concatenate([m, cross3(r_q, m)])
            wp = 1.0 / cfg.fit_position_sigma**2
            self._A += wp * np.outer(h, h)
            self._b += wp * d * h
            warm = min(self._count, cfg.window) >= self._warmup
            if (phase == "press" or (moving and warm)) and float(np.dot(n_raw, m)) > 0.9:
                B = perpendicular_basis(m)
                if self._S is None or state.tick % FIT_EVERY == 0:  # the shape changes slowly
                    step = 1e-4
                    dn = [(self._nominal(q + step * B[:, i])[1] - m) / step for i in range(2)]
                    self._S = np.stack(dn, axis=1) @ B.T  # 3x3, d n / d p along the surface
                S = self._S
                Jn = np.hstack([-S, -skew(m) + S @ skew(r_q)])  # d n_true / d (t, w)
                rows = B.T @ Jn
                y = B.T @ (n_raw - m)
                wf = 1.0 / cfg.fit_normal_sigma**2
                self._A += wf * rows.T @ rows
                self._b += wf * rows.T @ y
                valid = True
            if state.tick % FIT_EVERY == 0 or not self.pose_error.any():
                x = np.linalg.solve(self._A + FIT_PRIOR, self._b)
                if self.pose_error.any():  # toward the solve at a bounded rate
                    step = x - self.pose_error
                    for sl, limit in ((slice(0, 3), FIT_STEP_T), (slice(3, 6), FIT_STEP_W)):
                        size = norm3(step[sl])
                        if size > limit:
                            step[sl] *= limit / size
                    x = self.pose_error + step
                self.pose_error = x
        t, w = self.pose_error[:3], self.pose_error[3:]
        shift = t + cross3(w, r_q)
        _, m_back = self._nominal(ball - shift)
        self.n_hat = _rotate(m_back, w)
        return self._estimate(state, n_raw, f_s, f_n, valid)


# "fit": the prior on the part's pose error (a fixture or vision localisation leaves a few mm
# and a few deg: realism-notes), which also pins what the traced points cannot tell (on a
# sphere, rotations about its centre; on a plane, in-plane motions)
FIT_EVERY = 10  # ticks between solves of the fit (and updates of the shape operator)
FIT_PRIOR = np.diag([1 / 0.005**2] * 3 + [1 / 0.05**2] * 3)
# the fit moves toward each solve by at most this much (per solve, every FIT_EVERY ticks: 10
# mm/s and 0.1 rad/s): where the part's curvature steps (a fillet's edges) the linearised
# rows disagree and one solve can swing by millimetres; a real pose error is still found in
# a few tenths of a second
FIT_STEP_T = 1e-4  # m
FIT_STEP_W = 1e-3  # rad


def _rotate(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``v`` turned by the rotation vector ``w`` [rad] (Rodrigues)."""
    theta = norm3(w)
    if theta < 1e-12:
        return np.asarray(v, dtype=float).copy()
    k = w / theta
    c, s = math.cos(theta), math.sin(theta)
    return v * c + cross3(k, v) * s + k * float(np.dot(k, v)) * (1.0 - c)
