"""The robot's own limits at the actuator boundary, one class for every robot side (the
simulator's and a real arm's driver): contact force and the workspace box."""

from __future__ import annotations

import math

import numpy as np

from common.approach import workspace_box
from common.config import Scenario
from common.surfaces import Surface

FORCE_TAU = 0.005  # s, low-pass of the measured contact force for the force limit


class ActuatorGuard:
    """The robot's limits: contact force (from the F/T reading, low-passed) and a workspace
    box; ``check`` returns why a limit is exceeded ("" while none is)."""

    def __init__(self, scenario: Scenario, tip_start_w: np.ndarray) -> None:
        rc = scenario.robot
        self.max_force = rc.force_limit(scenario.task.force)  # above the controller's own
        self.box_lo, self.box_hi = workspace_box(
            Surface(scenario.workpiece), tip_start_w, rc.workspace_margin
        )
        self._box = (self.box_lo.tolist(), self.box_hi.tolist())
        self._a = scenario.run.dt / (FORCE_TAU + scenario.run.dt)
        self._f_lp = 0.0

    def check(self, f_w: np.ndarray, tip_w: np.ndarray) -> str:
        self._f_lp += self._a * (math.sqrt(float(f_w @ f_w)) - self._f_lp)
        if self._f_lp > self.max_force:
            return (
                f"contact force {self._f_lp:.1f} N over the robot's limit {self.max_force:.1f} N "
                "(robot.max_force)"
            )
        x, y, z = tip_w.tolist()  # (floats: a fraction of the cost of array reductions)
        (x0, y0, z0), (x1, y1, z1) = self._box
        if not (x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1):
            return (
                f"tip {np.round(tip_w, 3).tolist()} m left the workspace box "
                f"{np.round(self.box_lo, 3).tolist()}..{np.round(self.box_hi, 3).tolist()} m "
                "(robot.workspace_margin)"
            )
        return ""
