"""Test helpers driving the real simulator core (the probe rig lives in forcetrace/rig.py,
shared with the benchmarks)."""

from __future__ import annotations

import numpy as np

from forcetrace.rig import Presser, scenario_for, sliding_friction  # noqa: F401 (re-exported)
from services.robot_sim.core import SimCore


def period(sim: SimCore, dq: np.ndarray, stale: bool = False) -> None:
    """One control period of the robot (``SimCore.step_period``)."""
    sim.step_period(dq, stale)
