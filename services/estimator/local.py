"""``estimator.method = "local"``: the part's local deviation from its CAD, measured.

The real surface near the contact is the nominal one (``[workpiece]``) raised by a height
``e`` along the nominal normal ``m``; its slope ``g`` (a vector in the tangent plane) tilts
the real normal to ``n = (m - g) / ||m - g||``, and its curvature's deviation ``K`` (a
symmetric 2x2) turns the slope as the contact moves: a tangent step ``d`` takes
``e -> e + g.d + d^T K d / 2`` and ``g -> g + K d``, the local quadratic surface, right for
a path that turns as for a straight one. A Kalman filter over the travelled arc length
estimates ``x = [e, g (2), K (3), mu, c, p, b (2)]`` from what contact tells, each with the
noise it has:

- **the ball centre's height** above the nominal offset surface, ``z = e - c f_n + p``,
  from the joint angles and the tip's spring deflection (force / stiffness): along the
  motion this track gives the slope free of friction and of any bias in the force's
  direction. The ball also sinks into the part: ``c`` [m/N] per newton and a slow
  remainder ``p`` that wanders by ``local_sink_walk``; ``p`` is let go in the press and
  while the contact starts to slide (where it sinks anew), so the press's sinking under the
  rising load is ``p``'s and ``c`` stays near its prior (holding ``p`` in the press to learn
  ``c`` there measured no different: docs/results.md); the height's noise is the force
  noise's share, at least ``local_height_sigma``;
- **the force's tilt** in the tangent plane, ``y = B^T f / (f . m) = -g - mu u`` (Coulomb
  friction opposes the slip ``u``): across the slip it is the slope itself, along it the
  slope plus mu, so the filter learns mu where the track pins the slope; its noise is the
  force noise over the normal force. At rest it tells nothing (static friction may tilt it
  anywhere inside its cone): only sliding samples count, once the contact has slid
  ``SETTLE_M`` (the slip from the kinematics: the ball's travel and the probe's turn). The
  direction ``u`` is the planned one, the step of the controller's desired contact point
  from one status to the next, not the measured slip's: on a straight line mu and the
  drift below tilt the force alike and only ``u``'s wander tells them apart, and at slow
  speed the measured direction wanders by ~10 deg where the friction does not follow it,
  so a regression on it drove mu to zero and the drift took the friction
  (docs/results.md); the measured direction stands in until the plan has moved;
- **the sensor's drift since its tare** ``b`` [N] (tangent basis): a random walk of
  ``local_force_drift`` per square-root second, zero at the tare, seen in the force's tilt
  as ``b / (f . m)``: over a long trace it grows past the force's noise, and the filter
  weighs it against the slope by their variances instead of reading it as the part's;
- **the CAD as the prior**: zero deviation, with ``local_tilt_sigma`` and
  ``local_curvature_sigma``; the deviation may change along the path by random walks of
  ``local_tilt_walk`` and ``local_curvature_walk`` per square-root metre travelled, mu by
  ``local_mu_walk`` (its prior: the nominal part's friction). Where the measurements agree
  with the CAD the estimate stays on it; where they do not, the filter follows them with
  the lag their noise allows.

In the survey (``controller.survey_radius``: a small circle through the path's first point
before the trace) the force's tilt is read against the slip's own direction of each sample,
not the plan's nor the slip's 20 ms memory: round the circle the slip turns ~10 rad/s, and
both lag it by degrees.

The force noise is measured, not assumed: the spread of successive new sensor samples
(``force_noise`` until the first ones), along the nominal normal (the height's share) and
in the tangent plane (the tilt's) apart, since the force across the probe is also read from
the torque (services/estimator/torque.py) and is the quieter part. A sample the sensor
holds (it runs slower than the servo) is one measurement, not several. The tangent basis
``B`` is carried along the nominal normal as it turns (the minimal rotation), so the slope
keeps its meaning.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import WorkpieceConfig
from common.errors import ConfigError
from common.geometry import cross3, norm3, perpendicular_basis
from common.messages import ControllerStatus, Estimate
from common.surfaces import Surface
from common.tool import tip_deflection
from services.estimator.methods import NominalPart, NormalMethod, Tick, register, split_slip
from services.estimator.state import EstimatorState, resuming
from services.estimator.torque import NoiseMeter

E_PRIOR_M = 0.005  # m: the first height, before any is measured (a fixture's error)
MU_PRIOR = 0.3  # the friction coefficient's prior spread about the nominal part's
GATE_CHI2 = 25.0  # a force tilt this unlikely (2 dof) is an impact or an edge: dropped
# s: force tilts dropped without a break for this long say the filter is wrong, not they
REJECT_RUN_S = 0.05
KINEMATIC_SIGMA_M = 2e-6  # m: the joint angles' own share of the height's noise
C_PRIOR = 1e-3  # m/N: the part's own give under load (beyond the tip's spring), a priori
SLIP_TAU_S = 0.02  # s: memory of the slip direction (the friction force's direction)
SETTLE_M = 0.001  # m: the ball's net travel since it started to slip before sinking and
# friction settle (2 mm: the generator's normals 1-4 % worse, at 15 N 8 % better)
SURVEY_OUTPUT_TAU = 0.1  # s: the output low-pass in the survey (controller.survey_radius)
# the state: height, slope (2), curvature (the symmetric 2x2's three entries), mu, give,
# sink, sensor drift (2)
NX = 11
I_G = slice(1, 3)  # the slope
I_K = slice(3, 6)  # K00, K01, K11
I_MU, I_C, I_P = 6, 7, 8
# the variances of K00, K01, K11 per unit of the prior's (and the walk's): the off-diagonal
# half the diagonal's, so the curvature along any direction of travel, u^T K u, has the same
# variance (an isotropic prior: the tangent basis's orientation is arbitrary)
K_SHARE = np.array([1.0, 0.5, 1.0])
I_P_SLICE = slice(I_P, I_P + 1)  # the sink, as a block
SINK_PRIOR_VAR = np.array([E_PRIOR_M**2])  # m^2: the sink's variance where it sinks anew
I_B0 = 9  # the drift's first
I_B = slice(I_B0, I_B0 + 2)


def transport(B: np.ndarray, m_old: np.ndarray, m_new: np.ndarray) -> np.ndarray:
    """The tangent basis ``B`` (3x2, perpendicular to ``m_old``) turned by the minimal
    rotation taking ``m_old`` to ``m_new``, then made orthonormal to ``m_new`` again."""
    v = cross3(m_old, m_new)
    c = float(np.dot(m_old, m_new))
    if c < -0.9:  # a flip: no minimal rotation to speak of
        return perpendicular_basis(m_new)
    b = B[:, 0]
    vb = cross3(v, b)
    b = b + vb + cross3(v, vb) / (1.0 + c)  # the first column turned (the second is rebuilt)
    b1 = b - float(np.dot(b, m_new)) * m_new
    b1 /= norm3(b1)
    b2 = cross3(m_new, b1)
    return np.stack([b1, b2], axis=1)


def tangent_lowpass(
    prev: np.ndarray | None, g: np.ndarray, m: np.ndarray, alpha: float
) -> np.ndarray:
    """One step of a first-order low-pass of the slope ``g`` (world, in the tangent plane of
    the nominal normal ``m``): the previous output (None: none yet, ``g`` itself) first
    brought into ``m``'s tangent plane, as ``m`` turns along the path."""
    if prev is None:
        return g
    prev = prev - float(np.dot(prev, m)) * m
    return prev + alpha * (g - prev)


def normal_from_slope(m: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The real normal (unit, world) of a surface of slope ``g`` against the nominal ``m``."""
    n = m - g
    return n / norm3(n)


@register("local")
class LocalDeviation(NormalMethod):
    """A Kalman filter on the part's local height, slope and curvature deviation from the
    CAD, and on mu, from the ball's track and the force (module docstring)."""

    needs_mu = False  # mu is one of the filter's states

    def __init__(self, st: EstimatorState, workpiece: WorkpieceConfig | None) -> None:
        super().__init__(st, workpiece)
        if workpiece is None:
            raise ConfigError("estimator.method", "'local' needs the nominal workpiece")
        self._nominal = NominalPart(Surface(workpiece))
        # mu's prior: the estimator's own mu0 if set, else the nominal part's friction
        cfg = self.cfg
        self.mu_prior = cfg.mu0 if cfg.mu0 > 0 else float(workpiece.friction)
        self._q_diag = np.array(
            [0.0] + [cfg.local_tilt_walk**2] * 2 + list(cfg.local_curvature_walk**2 * K_SHARE)
            + [cfg.local_mu_walk**2, 0.0, cfg.local_sink_walk**2, 0.0, 0.0]
        )  # fmt: skip  # per metre travelled (the drift walks in time: _drift)
        # N^2 per axis, refined by measurement: along the nominal normal, in its tangent plane
        self._noise_along = NoiseMeter(cfg.force_noise**2, st.dt, 1)
        self._noise_across = NoiseMeter(cfg.force_noise**2, st.dt, 2)
        self._drift_var_rate = cfg.local_force_drift**2  # N^2/s: the drift's walk
        self._slip_keep = math.exp(-st.dt / SLIP_TAU_S)
        tau = cfg.local_output_tau
        self._out_alpha = st.dt / (tau + st.dt) if tau > 0 else 1.0
        tau_s = min(tau, SURVEY_OUTPUT_TAU)
        self._survey_alpha = st.dt / (tau_s + st.dt) if tau_s > 0 else 1.0
        tau_e = cfg.local_estimate_tau
        self._est_alpha = st.dt / (tau_e + st.dt) if tau_e > 0 else 1.0
        self._eye = np.eye(NX)
        self._eye2 = np.eye(2)
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(NX)
        self.P: np.ndarray | None = None  # NX x NX
        self.B: np.ndarray | None = None
        self.m: np.ndarray | None = None
        self._g_out: np.ndarray | None = None  # the slope passed on (world, low-passed)
        self._g_est: np.ndarray | None = None  # the slope estimated (world, low-passed)
        self._surveyed = False  # the last status was the survey's
        self._restart_track()

    def _restart_track(self) -> None:
        """The contact's track from the next sample on: no travel, slip or sample before."""
        self._ball_prev: np.ndarray | None = None
        self._delta = np.zeros(2)  # m: tangent travel since the last filter step
        self._slip = np.zeros(2)  # m: the contact's recent slip (tangent basis), decaying
        self._slip_step = np.zeros(2)  # m: the last sample's slip (tangent basis)
        self._rot_prev: np.ndarray | None = None
        self._slid = 0.0  # m: slid since the contact last started to slip
        self._slide_from: np.ndarray | None = None  # m: the ball centre where it started
        self._reject_from = -1  # the servo tick of the first force tilt dropped in a row
        self._wrench_prev = b""  # the last sample's bytes (none)
        self._noise_along.restart()
        self._noise_across.restart()
        self._tick_filter = -1  # the servo tick of the filter's last step (the drift's clock)
        self._plan_prev: tuple[int, np.ndarray] | None = None  # the last status's tick, x_des
        self._plan_w: np.ndarray | None = None  # the plan's last direction (world, unit)
        self._planned: np.ndarray | None = None  # the same in the tangent basis (unit)

    def _forget_curvature(self) -> None:
        """Back to the curvature's prior when the survey ends: its circle is 2-3 mm across,
        too small to measure a curvature against the force's noise, and what it took up
        there the trace would first have to unlearn (kept: 2 of 12 development seeds worse
        by 0.2-0.3 deg, none better); the height, slope and mu it measured are kept."""
        self.x[I_K] = 0.0
        self._release(I_K, self.cfg.local_curvature_sigma**2 * K_SHARE)

    def _release(self, idx: slice, variances: np.ndarray) -> None:
        """The states ``idx`` back to their prior ``variances``, uncorrelated with the rest
        (their estimate kept)."""
        assert self.P is not None
        self.P[idx, :] = 0.0
        self.P[:, idx] = 0.0
        self.P[idx, idx] = np.diag(variances)

    def _reopen(self) -> None:
        """Back to the slope's and curvature's priors, when the force has disagreed with the
        filter beyond its gate for ``REJECT_RUN_S`` without a break: an impact or an edge
        lasts a few samples, a filter misled (by the track's heights where the contact sank
        anew as it started to slide) stays wrong, and would go on dropping the very
        measurements that would set it right. The height, mu, give, sink and drift are
        kept; the slope is let go (with its correlations), so the next force tilts set it."""
        cfg = self.cfg
        self._release(I_G, np.full(2, cfg.local_tilt_sigma**2))
        self._release(I_K, cfg.local_curvature_sigma**2 * K_SHARE)
        self.st.reopened += 1

    def away(self) -> None:
        """Off the part for a re-tare: the part's height, slope, curvature, mu and give are
        kept; the track restarts where the ball touches down again; the drift is zero at
        the new tare (exactly known), and walks from the first sample after it."""
        self._restart_track()
        self.x[I_B] = 0.0
        if self.P is not None:
            self._release(I_B, np.zeros(2))

    @property
    def mu(self) -> float:
        return min(max(float(self.x[I_MU]), 0.0), self.cfg.mu_max)

    @property
    def force_noise(self) -> tuple[float, float]:
        """The measured force noise [N per axis] of one sensor sample: along the nominal
        normal, across it."""
        return self._noise_along.sigma, self._noise_across.sigma

    def normal_force(self, t: Tick) -> np.ndarray:
        """Algorithm 1's friction-compensated force with the filter's mu (what the state
        reports as the raw normal; the filter reads the force itself)."""
        f_s = t.f_s
        if not t.moving:
            return f_s
        st = self.st
        slip = split_slip(t, self.cfg.mu_max)
        if slip.mu_k is not None:
            st.mu_k = slip.mu_k
        st.mu_bar = self.mu
        return f_s + self.mu * slip.f_perp_norm * slip.u

    # --- the filter ---------------------------------------------------------------------
    def _drift(self, tick: int) -> None:
        """The drift's walk since the filter's last step (time, not travel)."""
        if self.P is not None and self._tick_filter >= 0 and self._drift_var_rate > 0:
            q = self._drift_var_rate * (tick - self._tick_filter) * self.st.dt
            self.P[I_B0, I_B0] += q
            self.P[I_B0 + 1, I_B0 + 1] += q
        self._tick_filter = tick

    def _predict(self) -> None:
        d = self._delta
        ds = float(math.hypot(d[0], d[1]))
        if ds == 0.0 or self.P is None:
            return
        # the local surface e + g.p + p^T K p / 2 moved on by the tangent step d
        d0, d1 = float(d[0]), float(d[1])
        F = self._eye.copy()
        F[0, 1], F[0, 2] = d0, d1
        F[0, 3], F[0, 4], F[0, 5] = 0.5 * d0 * d0, d0 * d1, 0.5 * d1 * d1
        F[1, 3], F[1, 4] = d0, d1
        F[2, 4], F[2, 5] = d0, d1
        self.x = F @ self.x
        P = F @ self.P @ F.T
        P.flat[:: NX + 1] += self._q_diag * ds  # the random walks over ds, on the diagonal
        self.P = P
        self._delta = np.zeros(2)

    def _correct(self, H: np.ndarray, y: np.ndarray, R: np.ndarray, gate: bool) -> bool:
        P = self.P
        assert P is not None
        S = H @ P @ H.T + R
        nu = y - H @ self.x
        # a height alone: 1 / S (what the LU solve of a 1x1 gives, to the bit)
        Sinv = np.array([[1.0 / S[0, 0]]]) if S.shape[0] == 1 else np.linalg.inv(S)
        if gate and float(nu @ Sinv @ nu) > GATE_CHI2:
            return False
        K = P @ H.T @ Sinv
        self.x = self.x + K @ nu
        IKH = self._eye - K @ H
        self.P = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric, positive
        return True

    def update(self, t: Tick, n_raw: np.ndarray, f_n: float) -> Estimate | None:
        st, cfg = self.st, self.cfg
        state, status, phase, f_s = t.state, t.status, t.phase, t.f_s
        if status is None or phase not in ("press", "trace", "retract"):
            if resuming(status) and self.P is not None:
                self.away()
            else:
                self.reset()
            st.hold_reference(status)
            return st.estimate(state, n_raw, f_s, f_n, False)
        if self._surveyed and status.phase != "survey" and self.P is not None:
            self._forget_curvature()
        self._surveyed = status.phase == "survey"
        # the nominal part where the controller's ball centre is (once per control period)
        q, m = self._nominal(status.x_cnt_hat + st.radius * status.n_used)
        if self.B is None or self.m is None:
            self.B = perpendicular_basis(m)
        elif m is not self.m:
            self.B = transport(self.B, self.m, m)
        self.m = m
        B = self.B
        # this sample's ball centre: the nominal tip less the spring's deflection
        a = state.tip_rot_w[:, 2]
        ball = state.tip_pos_w - tip_deflection(f_s, a, st.stiffness) * a
        R_tip = state.tip_rot_w
        if self._ball_prev is not None and self._rot_prev is not None:
            step = ball - self._ball_prev
            self._delta += B.T @ step
            # the probe's own point at the contact slips by the ball's travel less its turn
            dR = R_tip @ self._rot_prev.T
            turn = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
            slip = step - st.radius * cross3(turn, st.n_hat)
            self._slip_step = B.T @ slip
            self._slip = self._slip * self._slip_keep + self._slip_step
        d = self._slip_direction()  # None at rest
        if d is not None and self._surveyed:
            # round the survey's circle the slip turns ~10 rad/s: its direction this step
            # (the memory's lags it by ~10 deg, the plan's by the tracking's lag)
            size = math.hypot(float(self._slip_step[0]), float(self._slip_step[1]))
            if size > 0.0:
                d = self._slip_step / size
        self._plan_step(status)
        # the ball's net travel in the tangent plane since it started to slip (a sum of the
        # steps would count the deflection's noise, 0.05 mm a sample at 0.1 N, as travel)
        if d is None or phase != "trace":
            self._slide_from = None
            self._slid = 0.0
        else:
            if self._slide_from is None:
                self._slide_from = ball
            travel = B.T @ (ball - self._slide_from)
            self._slid = math.hypot(float(travel[0]), float(travel[1]))
        self._ball_prev = ball
        self._rot_prev = R_tip
        raw = state.wrench_s.tobytes()  # a held sample repeats the same bytes
        new = raw != self._wrench_prev
        self._wrench_prev = raw
        valid = False
        if new and t.loaded and phase in ("press", "trace"):
            self._noise_along.add(np.array([float(np.dot(f_s, m))]), state.tick)
            self._noise_across.add(B.T @ f_s, state.tick)
            sigma_along, sigma_f = self.force_noise
            z_h = float(np.dot(ball - q, m)) - st.radius
            if self.P is None:  # the first contact: the CAD as the prior, the height measured
                self.x = np.zeros(NX)
                self.x[0], self.x[I_MU] = z_h, self.mu_prior
                self.P = np.diag(
                    [E_PRIOR_M**2] + [cfg.local_tilt_sigma**2] * 2
                    + list(cfg.local_curvature_sigma**2 * K_SHARE)
                    + [MU_PRIOR**2, C_PRIOR**2, 0.0]
                    + [0.0, 0.0]  # the drift: none at the first contact (the tare just before)
                )  # fmt: skip
                self._delta = np.zeros(2)
                self._tick_filter = state.tick
            if phase == "press":  # at rest: the height only changes with the load
                self._delta = np.zeros(2)
            self._drift(state.tick)
            self._predict()
            f_m = float(np.dot(f_s, m))
            give = 1.0 / st.stiffness + max(float(self.x[I_C]), 0.0)
            sigma_h = max(math.hypot(sigma_along * give, KINEMATIC_SIGMA_M), cfg.local_height_sigma)
            H_h = np.zeros((1, NX))
            H_h[0, 0] = 1.0
            H_h[0, I_C] = -f_m
            H_h[0, I_P] = 1.0
            settling = self._slid < SETTLE_M
            if settling:  # the contact sinks anew as it starts to slide: no slope from it
                self._release(I_P_SLICE, SINK_PRIOR_VAR)
            self._correct(H_h, np.array([z_h]), np.array([[sigma_h**2]]), gate=False)
            if f_m > cfg.f_min:
                y = B.T @ f_s / f_m
                H = np.zeros((2, NX))
                H[0, 1] = H[1, 2] = -1.0
                # the drift tilts the force as the slope does, by 1 / the set force: by the
                # measured one, its noise would tell mu from the drift where nothing does
                # (errors in variables: mu pulled to zero)
                f_ref = status.f_des if status.f_des > cfg.f_min else f_m
                H[0, I_B0] = H[1, I_B0 + 1] = 1.0 / f_ref
                if d is not None and phase == "trace" and not settling:  # friction -mu u
                    planned = None if self._surveyed else self._planned
                    H[:, I_MU] = -(d if planned is None else planned)
                    R = self._eye2 * (sigma_f / f_m) ** 2
                    valid = self._correct(H, y, R, gate=True)
                    if valid:
                        self._reject_from = -1
                    else:
                        st.rejected += 1
                        if self._reject_from < 0:
                            self._reject_from = state.tick
                        elif (state.tick - self._reject_from) * st.dt >= REJECT_RUN_S:
                            self._reopen()
                            valid = self._correct(H, y, R, gate=False)
                            self._reject_from = -1
        # the slope passed on to the controller, low-passed over local_output_tau: the
        # filter's own noise would stir the motion it measures (in the survey over
        # SURVEY_OUTPUT_TAU: its circle is there to converge before the trace, and nothing
        # is traced meanwhile); the estimate's own, over local_estimate_tau
        G = B @ self.x[1:3]
        alpha = self._survey_alpha if status.phase == "survey" else self._out_alpha
        self._g_out = tangent_lowpass(self._g_out, G, m, alpha)
        self._g_est = tangent_lowpass(self._g_est, G, m, self._est_alpha)
        st.n_cmd = normal_from_slope(m, self._g_out)
        st.n_hat = normal_from_slope(m, self._g_est)
        return st.estimate(state, n_raw, f_s, f_n, valid)

    def _plan_step(self, status: ControllerStatus) -> None:
        """The slip direction the friction opposes, from the plan (tangent basis, unit): the
        desired contact point's last nonzero step between two statuses, once per control
        period (the basis changes only with the status too; a lost status makes the step
        span two periods). None, so the measured direction stands in, until the plan has
        moved, and where its step is mostly along the normal (a lift, a descent)."""
        last = self._plan_prev
        if last is not None and status.tick == last[0]:
            return
        if last is not None:
            step = status.x_des - last[1]
            size = float(norm3(step))
            if size > 0.0:
                self._plan_w = step / size
        self._plan_prev = (status.tick, status.x_des)
        self._planned = None
        if self._plan_w is not None and self.B is not None:
            uB = self.B.T @ self._plan_w
            size = math.hypot(float(uB[0]), float(uB[1]))
            if size >= 0.5:
                self._planned = uB / size

    def _slip_direction(self) -> np.ndarray | None:
        """The contact point's slip direction in the tangent basis, from the kinematics
        (the ball's travel and the probe's turn, over ``SLIP_TAU_S``), or None while it
        slips slower than the slip threshold (at rest, or still sticking)."""
        D = self._slip
        size = math.hypot(float(D[0]), float(D[1]))
        if size < self.st.v_eps * SLIP_TAU_S:
            return None
        return D / size
