"""The contact force across the probe measured twice: by the force and by the torque.

A wrist F/T sensor also reports the moment of the load about its origin, and a ball tip's
contact force acts at one point, the contact point ``r`` below the ball centre along the
surface normal. With the lever ``p`` from the sensor's origin to that point (about 0.1 m
along the probe), the moment ``p x f`` gives the force's part across the lever, ``(m x p) /
|p|^2``, independently of the force channels. Over the lever, the torque channels' noise and
drift become a force's noise and drift divided by ``|p|``: on a typical sensor (a few mN m
against a few tens of mN) the torque tells the lateral force several times better than the
force channels do, and the lateral force is what tilts the normal.

:class:`LateralForce` fuses the two by the inverse of their measured noise variances
(:class:`NoiseMeter`: the spread of successive new samples, as each channel shows it), so a
sensor whose torque is the noisier channel keeps its force channels' reading; the part along
the lever comes from the force channels alone. The lever's own error (the normal used for the
contact point, a degree off: 0.1 mm over 100 mm) costs a thousandth of the force.
"""

from __future__ import annotations

import math

import numpy as np

from common.geometry import norm3
from common.tool import ToolModel, tip_deflection

NOISE_TAU_S = 1.0  # s: memory of each noise estimate
OUTLIER = 25.0  # a step this many variances large is an impact, not noise: not counted
MAX_GAP_TICKS = 20  # two new samples further apart than this are not successive


class NoiseMeter:
    """A signal's per-axis noise variance from successive new samples: for white noise
    ``var(x_k - x_(k-1)) = 2 sigma^2`` while the true value moves little between samples.
    ``prior_var`` until the first pair; an outlier (an impact) is skipped."""

    def __init__(self, prior_var: float, dt: float, dof: int) -> None:
        self.var = prior_var
        self.dt = dt
        self.dof = dof
        self._prev: np.ndarray | None = None
        self._prev_tick = -1

    def add(self, x: np.ndarray, tick: int) -> None:
        prev = self._prev
        if prev is not None and tick - self._prev_tick <= MAX_GAP_TICKS:
            d = x - prev
            d2 = float(np.dot(d, d)) / (2.0 * self.dof)
            if d2 < OUTLIER * self.var:
                a = min((tick - self._prev_tick) * self.dt / NOISE_TAU_S, 1.0)
                self.var += a * (d2 - self.var)
        self._prev = x.copy()
        self._prev_tick = tick

    def restart(self) -> None:
        """The next sample has no predecessor (the variance is kept)."""
        self._prev = None

    @property
    def sigma(self) -> float:
        return math.sqrt(self.var)


class LateralForce:
    """The surface force [N, world] with its part across the probe from both channels."""

    def __init__(
        self, tool: ToolModel, length: float, stiffness: float, dt: float,
        force_noise: float, torque_noise: float,
    ) -> None:  # fmt: skip
        """``force_noise`` [N] and ``torque_noise`` [N m]: the priors of each channel's
        noise per sample until measured."""
        self.tool, self.length, self.stiffness = tool, length, stiffness
        self.force = NoiseMeter(force_noise**2, dt, 2)
        self.torque = NoiseMeter((torque_noise / length) ** 2, dt, 2)  # as a force [N^2]
        self._wrench_prev = b""  # the last sample's bytes (none yet)
        self.weight = 0.5  # the torque's share of the lateral force, last used

    def __call__(
        self, tick: int, wrench_s: np.ndarray, wrench_w: np.ndarray, R_ws: np.ndarray,
        f_s: np.ndarray, offset_s: np.ndarray | None, com_acc_w: np.ndarray | None,
        normal_w: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """``f_s`` [N, world]: the force channels' surface force (ToolModel.surface_force_w
        with the same offset and acceleration); ``normal_w``: the normal estimate (places
        the contact point)."""
        deflection = tip_deflection(f_s, R_ws[:, 2], self.stiffness)
        lever = self.tool.contact_lever_w(R_ws, self.length, deflection, normal_w)
        along = lever / norm3(lever)
        lat_f = f_s - float(np.dot(f_s, along)) * along
        moment = self.tool.surface_moment_w(wrench_w, R_ws, offset_s, com_acc_w)
        lat_t = ToolModel.force_across_lever(moment, lever)
        raw = wrench_s.tobytes()
        if raw != self._wrench_prev:  # a new sample (a held one repeats the same bytes)
            self.force.add(lat_f, tick)
            self.torque.add(lat_t, tick)
        self._wrench_prev = raw
        total = self.force.var + self.torque.var
        w = self.weight = self.force.var / total if total > 0.0 else 0.0
        return f_s + w * (lat_t - lat_f)
