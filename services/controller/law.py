"""The hybrid force-motion law in contact (eqs. 9-25), apart from the phases that use it.

With n the normal in use:
    Omega_f = n n^T, Omega_m = I - Omega_f                              (eqs. 9, 10)
    e_m = Omega_m (x_cnt_des - x_cnt_hat)                              (eqs. 7, 8, 23)
    v_des = v_path + K_ee e_m         unprojected: Algorithm 1's v_hat             (eq. 3)
    v_adm = -K_adm (f_des - f_n) n                                     (eqs. 11, 12)
    v_cmd = Omega_m v_des + Omega_f v_adm                              (eq. 24)
    xi_m = K_i Omega_m int(e_m)       precision term, integral reading of eq. 17
    xi_f = K_f Omega_f e_f,  e_f = -K_adm int(f_des - f_n) n           (eqs. 19, 22)
and the command v_cmd + xi_m + xi_f goes to the solver (eq. 25, ``tasks``). Readings of the
ambiguous parts (docs/design.md): the position error is fed back once, inside v_des; e_f is
the admittance's integrated position offset (integral force action); K_adm = 0.01 (m/s)/N.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.config import ControllerConfig
from common.geometry import capped, norm3

FORCE_INTEGRAL_MAX = 2.0  # N s
POSITION_INTEGRAL_MAX = 2e-4  # m s


FEEDFORWARD_COS_MIN = 0.9  # cos of the largest angle between the two normals followed


def surface_feedforward(n: np.ndarray, n_fast: np.ndarray, v_t: np.ndarray) -> np.ndarray:
    """The velocity [m/s, world] along the normal in use ``n`` that takes the tangential
    motion ``v_t`` (perpendicular to ``n``) onto the plane of the surface's faster-measured
    normal ``n_fast``: (v_t + a n) . n_fast = 0. Zero where the two agree; none where they
    are far apart (more than ~25 deg: the estimate is not to be followed there)."""
    c = float(np.dot(n_fast, n))
    if c < FEEDFORWARD_COS_MIN:
        return np.zeros(3)
    return (-float(np.dot(n_fast, v_t)) / c) * n


class LowPass:
    """First-order low-pass of a scalar (time constant ``tau`` [s], step ``dt`` [s])."""

    def __init__(self, tau: float, dt: float) -> None:
        self.a = dt / (tau + dt) if tau > 0 else 1.0
        self.value: float | None = None

    def __call__(self, x: float) -> float:
        self.value = x if self.value is None else self.value + self.a * (x - self.value)
        return self.value

    def reset(self, x: float | None = None) -> None:
        self.value = x


class LawTerms(NamedTuple):
    """One tick's terms of the law (world frame)."""

    Omega_f: np.ndarray  # force-controlled directions, n n^T
    Omega_m: np.ndarray  # motion-controlled directions
    e_m: np.ndarray  # m, the contact point's error in the tangent plane
    v_des: np.ndarray  # m/s, path feed-forward plus capped position feedback (unprojected)
    f_err: float  # N, f_des - f_n
    v_adm: np.ndarray  # m/s, the admittance's velocity along n


class HybridLaw:
    """The law's integrators and gains; ``dt`` [s], ``f_des`` [N] the task's normal force,
    ``feedback_speed_max`` [m/s] the cap of the position feedback's own speed."""

    def __init__(
        self, cfg: ControllerConfig, dt: float, f_des: float, feedback_speed_max: float
    ) -> None:
        self.cfg = cfg
        self.dt = dt
        self.f_des = f_des
        self.feedback_speed_max = feedback_speed_max
        self.f_int = 0.0  # N s, integral of the force error
        self.e_int = np.zeros(3)  # m s, integral of the tangential error
        self._eye = np.eye(3)

    def terms(
        self, n: np.ndarray, x_des: np.ndarray, x_cnt_hat: np.ndarray, v_path: np.ndarray,
        f_n: float,
    ) -> LawTerms:  # fmt: skip
        cfg = self.cfg
        Omega_f = n[:, None] * n[None, :]
        Omega_m = self._eye - Omega_f
        e_m = Omega_m @ (x_des - x_cnt_hat)
        # the position feedback's own speed is capped: after a hold it closes the gap at
        # most at half the path speed, no lurch (a normal trace needs ~0.2 mm/s of it)
        v_des = v_path + capped(cfg.k_ee * e_m, self.feedback_speed_max)
        f_err = self.f_des - f_n
        v_adm = -cfg.k_adm * f_err * n
        return LawTerms(Omega_f, Omega_m, e_m, v_des, f_err, v_adm)

    def integrate(self, t: LawTerms) -> None:
        """One step of both integrators, each bounded (not while the robot holds the arm)."""
        self.f_int = min(
            max(self.f_int + t.f_err * self.dt, -FORCE_INTEGRAL_MAX), FORCE_INTEGRAL_MAX
        )
        self.e_int = t.Omega_m @ (self.e_int + t.e_m * self.dt)
        nrm = norm3(self.e_int)
        if nrm > POSITION_INTEGRAL_MAX:
            self.e_int *= POSITION_INTEGRAL_MAX / nrm

    def command(self, t: LawTerms, v_adm: np.ndarray, n: np.ndarray) -> np.ndarray:
        """eq. 25's v_cmd + xi_h [m/s]; ``v_adm`` the admittance velocity the phase chose."""
        cfg = self.cfg
        e_f = -cfg.k_adm * self.f_int * n
        xi_f = cfg.k_f * (t.Omega_f @ e_f)
        xi_m = cfg.k_i * self.e_int
        v_cmd = t.Omega_m @ t.v_des + t.Omega_f @ v_adm  # eq. 24
        return v_cmd + xi_m + xi_f
