"""The estimator's methods (``estimator.method``): one class each, in a registry.

A method receives the shared :class:`EstimatorState` (the mu window, the normal and its
filter state, the output message) and does two things each tick; :class:`EstimatorCore`
does the rest (the tool's physics, the tick's inputs):

- :meth:`NormalMethod.normal_force`: the force the normal is taken from, e.g. Algorithm 1's
  friction-compensated ``f_s - f_tau`` (steps 1-7), pushing mu_k into the window;
- :meth:`NormalMethod.update`: the estimate from that raw normal, e.g. the low-passed,
  gated Algorithm 1 normal, or the nominal part corrected by what was learnt.

A new method is a subclass with ``@register("name")`` (and its name in
``common.config.ESTIMATOR_METHODS``, which validates scenarios without importing services);
one in a module of its own (``local.py``) is imported by the core, which registers it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar, NamedTuple

import numpy as np

from common.config import EstimatorConfig, WorkpieceConfig
from common.errors import ConfigError
from common.geometry import cross3, norm3, perpendicular_basis, skew
from common.messages import ControllerStatus, Estimate
from common.surfaces import Surface
from services.estimator.state import EstimatorState, Sample, resuming

METHODS: dict[str, type[NormalMethod]] = {}


class Tick(NamedTuple):
    """One sample's inputs to a method, as the core derived them."""

    state: Sample
    status: ControllerStatus | None  # the controller's of the previous tick (None at first)
    phase: str  # the status's phase ("approach" without one)
    f_s: np.ndarray  # N, world: the contact force (tared, the tool's weight removed)
    v_hat: np.ndarray  # m/s, world: the slip velocity Algorithm 1 uses
    speed: float  # ||v_hat||
    moving: bool  # speed > estimator.v_eps
    in_trace: bool
    loaded: bool  # ||f_s|| > estimator.f_min


class Slip(NamedTuple):
    """A sliding sample's force split along and across the slip (eqs. 28-31, 38)."""

    u: np.ndarray  # the slip's direction (unit, world)
    f_v: float  # N: the force along it
    f_perp: np.ndarray  # N, world: the force across it, (I - u u^T) f_s
    f_perp_norm: float  # N
    mu_k: float | None  # -f_v / ||f_perp|| in [0, mu_max] (friction opposes the slip)


def split_slip(t: Tick, mu_max: float) -> Slip:
    """The force of a moving sample ``t`` split along its slip ``t.v_hat``."""
    u = t.v_hat / t.speed
    f_v = float(np.dot(t.f_s, u))
    f_perp = t.f_s - f_v * u
    f_perp_norm = float(norm3(f_perp))
    mu_k = min(max(-f_v / f_perp_norm, 0.0), mu_max) if f_perp_norm > 1e-9 else None
    return Slip(u, f_v, f_perp, f_perp_norm, mu_k)


def register(name: str):  # type: ignore[no-untyped-def]
    def deco(cls: type[NormalMethod]) -> type[NormalMethod]:
        cls.name = name
        METHODS[name] = cls
        return cls

    return deco


def make_method(st: EstimatorState, workpiece: WorkpieceConfig | None) -> NormalMethod:
    """The method ``st.cfg.method`` names (validated by the config already); the nominal
    part ``workpiece`` for the methods that use it."""
    try:
        cls = METHODS[st.cfg.method]
    except KeyError:
        raise ConfigError(
            "estimator.method", f"unknown method {st.cfg.method!r}; known: {sorted(METHODS)}"
        ) from None
    return cls(st, workpiece)


class NormalMethod(ABC):
    """How the surface normal comes from the force reading (``estimator.method``)."""

    name: ClassVar[str] = ""
    needs_mu: ClassVar[bool] = True  # the normal waits for ``warmup`` of mu samples

    def __init__(self, st: EstimatorState, workpiece: WorkpieceConfig | None) -> None:
        self.st = st
        self.cfg: EstimatorConfig = st.cfg

    @abstractmethod
    def normal_force(self, t: Tick) -> np.ndarray:
        """The force vector [N, world] whose direction is the raw normal this tick."""

    def update(self, t: Tick, n_raw: np.ndarray, f_n: float) -> Estimate | None:
        """Algorithm 1's estimate: the raw normal low-passed (``filter``), updated in the
        trace while moving with a valid force once mu is learnt, an outlier dropped."""
        st, cfg = self.st, self.cfg
        valid = False
        loaded, moving = t.loaded, t.moving
        if not t.in_trace:
            st.hold_reference(t.status)
            st.s1 = st.n_hat.copy()
            st.s2 = st.n_hat.copy()
        elif not loaded or min(st.count, cfg.window) < st.warmup:
            pass  # too little force, or mu not learned yet: hold the estimate
        elif self.holds_when_static and not moving:
            pass  # static branch (step 6): any direction in the friction cone fits; hold
        elif float(np.dot(n_raw, st.n_hat)) >= st.cos_max:
            a = st.alpha
            if cfg.filter == "double":  # Brown's double smoothing: no lag on a steady turn
                st.s1 = st.s1 + a * (n_raw - st.s1)
                st.s2 = st.s2 + a * (st.s1 - st.s2)
                n = 2.0 * st.s1 - st.s2
            else:
                n = st.n_hat + a * (n_raw - st.n_hat)
            st.n_hat = n / norm3(n)
            valid = True
        else:
            st.rejected += 1  # an outlier (impact, edge): dropped
        return st.estimate(t.state, n_raw, t.f_s, f_n, valid)

    holds_when_static: ClassVar[bool] = True  # at rest the estimate is held (step 6)


@register("friction")
class Algorithm1(NormalMethod):
    """Algorithm 1 as written: the friction force -mu_bar ||f_perp|| v/||v|| removed."""

    def normal_force(self, t: Tick) -> np.ndarray:
        f_s = t.f_s
        if not t.moving:
            return f_s  # step 6; the gate in update keeps it from tilting the estimate
        st = self.st
        st.mu_bar = st.window_mean()
        slip = split_slip(t, self.cfg.mu_max)
        f_tau = -st.mu_bar * slip.f_perp_norm * slip.u
        if t.in_trace and t.loaded and slip.mu_k is not None:
            st.mu_k = slip.mu_k
            st.push(st.mu_k)
        return f_s - f_tau


@register("tangent")
class Tangent(NormalMethod):
    """The force less its component along the measured slip (no mu needed)."""

    needs_mu = False

    def normal_force(self, t: Tick) -> np.ndarray:
        f_s = t.f_s
        if not t.moving:
            return f_s
        # The contact point's velocity lies in the tangent plane and Coulomb friction acts
        # along it: the force with its component along the slip removed is normal to the
        # surface whatever mu is (and whatever bias is left along the slip).
        st = self.st
        slip = split_slip(t, self.cfg.mu_max)
        if t.in_trace and t.loaded and slip.mu_k is not None:
            st.mu_k = slip.mu_k
            st.push(st.mu_k)
            st.mu_bar = st.window_mean()
        return slip.f_perp


@register("raw")
class Raw(NormalMethod):
    """The force's own direction, f_s / ||f_s|| (friction tilts it: a baseline)."""

    needs_mu = False
    holds_when_static = False

    def normal_force(self, t: Tick) -> np.ndarray:
        return t.f_s


@register("model")
class ModelResidual(Algorithm1):
    """The nominal normal at the desired point, turned by the learned deviation.

    The part's pose and shape errors turn the true normal away from the nominal one by a
    rotation that changes slowly along the path, while the nominal geometry supplies the
    fast turning (dome, cylinder, sine crests). So the deviation is averaged over
    ``residual_tau`` (~10x Algorithm 1's filter: ~3x less noise) without lag on turns.
    During the press (static: no friction is commanded) the raw force direction already
    gives the deviation at the first point, so the trace starts with it.
    """

    def __init__(self, st: EstimatorState, workpiece: WorkpieceConfig | None) -> None:
        super().__init__(st, workpiece)
        # the deviation of the measured normal from the nominal one, as a rotation vector
        # [rad] (world), low-passed over residual_tau; learned from the press on
        self.deviation = np.zeros(3)
        tau = self.cfg.residual_tau
        self._alpha_dev = st.dt / (tau + st.dt) if tau > 0 else 1.0

    def update(self, t: Tick, n_raw: np.ndarray, f_n: float) -> Estimate | None:
        st, cfg = self.st, self.cfg
        state, status, phase, f_s = t.state, t.status, t.phase, t.f_s
        loaded, moving = t.loaded, t.moving
        n_nom = status.n_nom if status is not None else st.n_hat
        valid = False
        if phase == "press" and loaded:
            n_static = f_s / max(norm3(f_s), 1e-12)
            self.deviation += self._alpha_dev * (cross3(n_nom, n_static) - self.deviation)
        elif phase == "trace":
            n_pred = rotate(n_nom, self.deviation)
            learnt = min(st.count, cfg.window) >= st.warmup
            if loaded and moving and learnt and float(np.dot(n_raw, n_pred)) >= st.cos_max:
                self.deviation += self._alpha_dev * (cross3(n_nom, n_raw) - self.deviation)
                valid = True
            elif loaded and moving and learnt:
                st.rejected += 1
        elif phase not in ("trace", "retract", "done", "failed") and not resuming(status):
            self.deviation = np.zeros(3)
        if phase in ("trace", "retract"):
            st.n_hat = rotate(n_nom, self.deviation)
        else:
            st.hold_reference(status)
        return st.estimate(state, n_raw, f_s, f_n, valid)


class NominalPart:
    """Closest point and outward normal of the nominal part (base frame), the last few
    answers kept: the samples of one state share their contact point (the controller's
    status is per control period)."""

    def __init__(self, surface: Surface) -> None:
        self.surface = surface
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = p.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        srf = self.surface
        q_wp, m_wp = srf.closest_point_normal_wp(srf.to_wp(p))
        out = (srf.to_base(q_wp), srf.R_base_wp @ m_wp)
        if len(self._cache) >= 8:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out


# "fit": the prior on the part's pose error (a fixture or vision localisation leaves a few mm
# and a few deg: docs/realism.md), which also pins what the traced points cannot tell (on a
# sphere, rotations about its centre; on a plane, in-plane motions)
FIT_EVERY = 10  # ticks between solves of the fit (and updates of the shape operator)
FIT_PRIOR = np.diag([1 / 0.005**2] * 3 + [1 / 0.05**2] * 3)
# the fit moves toward each solve by at most this much (per solve, every FIT_EVERY ticks: 10
# mm/s and 0.1 rad/s): where the part's curvature steps (a fillet's edges) the linearised
# rows disagree and one solve can swing by millimetres; a real pose error is still found in
# a few tenths of a second
FIT_STEP_T = 1e-4  # m
FIT_STEP_W = 1e-3  # rad


@register("fit")
class PoseFit(Algorithm1):
    """The nominal part moved by a small rigid motion (t, w) fitted to what was traced.

    Each tick in contact gives one equation from the kinematics: the ball centre is r above
    the real surface, so its distance d from the nominal one is the part's displacement
    there along the nominal normal m: m . (t + w x r_q) = d (the point-to-plane
    linearisation; r_q from the part's origin). Moving (or pressing) with a valid force
    adds two from Algorithm 1's normal: n_raw - m = w x m - S (t + w x r_q) in the tangent
    plane (S: the nominal surface's shape operator). A recursive least squares with a
    memory of ``fit_memory`` s weighs them by their noise. The contact points come from the
    joint angles (drift-free), so where the traced path spans the surface the tilt no
    longer rests on the drifting force alone, and a part shifted on a curved surface (which
    turns its normal *along* the path) is fitted as the shift it is. The normal is then the
    nominal one at the back-moved point, turned by w.
    """

    def __init__(self, st: EstimatorState, workpiece: WorkpieceConfig | None) -> None:
        super().__init__(st, workpiece)
        if workpiece is None:
            raise ConfigError("estimator.method", "'fit' needs the nominal workpiece")
        self.surface = Surface(workpiece)
        self._nominal = NominalPart(self.surface)
        self._A = np.zeros((6, 6))  # information matrix of the part's pose error
        self._b = np.zeros(6)
        self.pose_error = np.zeros(6)  # translation [m], rotation vector [rad] (base frame)
        self._S: np.ndarray | None = None
        mem = self.cfg.fit_memory
        self._forget = math.exp(-st.dt / mem) if mem > 0 else 0.0

    def update(self, t: Tick, n_raw: np.ndarray, f_n: float) -> Estimate | None:
        st, cfg = self.st, self.cfg
        state, status, phase, f_s = t.state, t.status, t.phase, t.f_s
        loaded, moving = t.loaded, t.moving
        valid = False
        if status is None or phase not in ("press", "trace", "retract"):
            if not resuming(status):  # a lift for a re-tare keeps the fit
                self._A[:] = 0.0
                self._b[:] = 0.0
                self.pose_error = np.zeros(6)
                self._S = None
            st.hold_reference(status)
            return st.estimate(state, n_raw, f_s, f_n, valid)
        srf = self.surface
        radius = st.radius
        ball = status.x_cnt_hat + radius * status.n_used
        q, m = self._nominal(ball)
        r_q = q - srf.p_base_wp
        if loaded and phase in ("press", "trace"):
            self._A *= self._forget
            self._b *= self._forget
            d = float(np.dot(ball - q, m)) - radius
            h = np.concatenate([m, cross3(r_q, m)])
            wp = 1.0 / cfg.fit_position_sigma**2
            self._A += wp * np.outer(h, h)
            self._b += wp * d * h
            warm = min(st.count, cfg.window) >= st.warmup
            static = phase == "press"
            if static and cfg.fit_static_sigma <= 0:
                pass  # the press's force tells nothing of the normal: positions only
            elif (static or (moving and warm)) and float(np.dot(n_raw, m)) > 0.9:
                B = perpendicular_basis(m)
                if self._S is None or state.tick % FIT_EVERY == 0:  # the shape changes slowly
                    step = 1e-4
                    dn = [(self._nominal(q + step * B[:, i])[1] - m) / step for i in range(2)]
                    self._S = np.stack(dn, axis=1) @ B.T  # 3x3, d n / d p along the surface
                S = self._S
                Jn = np.hstack([-S, -skew(m) + S @ skew(r_q)])  # d n_true / d (t, w)
                if static or cfg.fit_normal_rows == "both":
                    P = B
                else:  # across the slip only: the direction in the tangent plane normal to it
                    u = t.v_hat - float(np.dot(t.v_hat, m)) * m
                    u_norm = norm3(u)
                    P = (cross3(m, u / u_norm) if u_norm > 1e-9 else B[:, 0])[:, None]
                rows = P.T @ Jn
                y = P.T @ (n_raw - m)
                sigma = cfg.fit_static_sigma if static else cfg.fit_normal_sigma
                wf = 1.0 / sigma**2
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
        t_, w = self.pose_error[:3], self.pose_error[3:]
        shift = t_ + cross3(w, r_q)
        _, m_back = self._nominal(ball - shift)
        st.n_hat = rotate(m_back, w)
        return st.estimate(state, n_raw, f_s, f_n, valid)


def rotate(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``v`` turned by the rotation vector ``w`` [rad] (Rodrigues)."""
    theta = norm3(w)
    if theta < 1e-12:
        return np.asarray(v, dtype=float).copy()
    k = w / theta
    c, s = math.cos(theta), math.sin(theta)
    return v * c + cross3(k, v) * s + k * float(np.dot(k, v)) * (1.0 - c)
