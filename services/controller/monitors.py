"""Faults no phase may ignore, checked every tick before the phase runs. Each monitor's
``check(phase, tick_data, estimate)`` returns ``None`` or a :class:`Fault`: the reason and
the direction to retract along."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.geometry import norm3
from common.messages import SLIDING_PHASES, Estimate
from common.tool import ToolModel
from services.controller.state import TickData

COLLISION_FORCE = 5.0  # N: a change of the reading this large in the approach is a collision
COLLISION_REF_TICKS = 100  # the approach's reference reading is taken after this many ticks
COLLISION_TAU = 0.03  # s, low-pass of the reading for the collision test
IN_CONTACT = ("seek", "press", *SLIDING_PHASES, "lift", "retract")
# where the controller leans on the estimate: in contact up to the end of the sliding
ESTIMATE_PHASES = ("seek", "press", *SLIDING_PHASES)


class Fault(NamedTuple):
    reason: str
    away: np.ndarray | None  # unit vector to retract along (None: the normal in use)


class CollisionMonitor:
    """On the way in (approach, tare): the untared reading, low-passed (an inertial spike
    of a stale-command stop, up to ~100 m/s^2 for a tick or two, is no collision; a contact
    persists), moved by more than COLLISION_FORCE since the reference taken after the
    start-up transient (the arm settling on its servo, the tip spring on its stop)."""

    def __init__(self, tool: ToolModel, dt: float) -> None:
        """``dt`` [s]: the period between checks (the control period)."""
        self.tool = tool
        self._a = dt / (COLLISION_TAU + dt)
        self._load_lp: np.ndarray | None = None  # low-passed reading minus weight [N]
        self._ref: np.ndarray | None = None  # the reference of that reading
        self._first_tick = 0

    def check(self, phase: str, s: TickData, est: Estimate | None) -> Fault | None:
        if phase not in ("approach", "tare"):
            return None
        state, tick = s.state, s.tick
        load = (state.wrench_s - self.tool.weight_load_s(state.tip_rot_w))[:3]
        if self._load_lp is None:
            self._load_lp = load.copy()
            self._first_tick = tick
        self._load_lp += self._a * (load - self._load_lp)
        if self._ref is None:
            if tick - self._first_tick >= COLLISION_REF_TICKS:
                self._ref = self._load_lp.copy()
            return None
        change = float(np.linalg.norm(self._load_lp - self._ref))
        if change > COLLISION_FORCE:
            return Fault(
                f"{phase}: unexpected contact ({change:.1f} N) before the stand-off point", None
            )
        return None


class ForceMonitor:
    """In contact: a force beyond ``max_force`` [N] (stuck, or touching the part from the
    wrong side); the retract then goes along the measured force, away from what pushes."""

    def __init__(self, max_force: float) -> None:
        self.max_force = max_force

    def check(self, phase: str, s: TickData, est: Estimate | None) -> Fault | None:
        if phase not in IN_CONTACT:
            return None
        f_s = s.f_s
        f = norm3(f_s)
        if f > self.max_force:
            return Fault(
                f"{phase}: contact force {f:.1f} N over the limit {self.max_force:.1f} N",
                f_s / f,
            )
        return None


class EstimateAgeMonitor:
    """In contact the estimate must be fresh: an estimator that stalled or died ends the
    trace (retract), named, instead of the probe following a frozen normal."""

    def __init__(self, timeout: float, dt: float) -> None:
        self.timeout = timeout  # s, controller.estimate_timeout
        self.dt = dt

    def check(self, phase: str, s: TickData, est: Estimate | None) -> Fault | None:
        if phase not in ESTIMATE_PHASES:
            return None
        tick = s.tick
        age = (tick - (est.tick if est is not None else -1)) * self.dt
        if age > self.timeout:
            return Fault(
                f"{phase}: no estimate for {age * 1e3:.0f} ms (controller.estimate_timeout "
                f"{self.timeout * 1e3:.0f} ms): the estimator stalled",
                None,
            )
        return None
