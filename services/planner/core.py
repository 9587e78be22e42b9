"""Pure planner core: plans the path once (:mod:`common.paths`) and times it as the
trajectory the controller interpolates."""

from __future__ import annotations

from common.config import Scenario
from common.messages import Setpoint
from common.paths import PlannedPath
from common.trajectory import Trajectory


class PlannerCore:
    """Plans the path once; the timed trajectory it sends is all the controller needs."""

    def __init__(self, scenario: Scenario, check_reach: bool = True) -> None:
        self.scenario = scenario
        self.dt = scenario.run.dt
        self.path = PlannedPath(scenario)
        if check_reach:
            self.path.check_reach(scenario)
        self.trajectory = Trajectory(self.path.to_msg(), self.dt)

    def setpoint(self, tick: int, trace_tick: int) -> Setpoint:
        """Setpoint of ``tick`` (the controller computes the same from the trajectory)."""
        return self.trajectory.setpoint(tick, trace_tick)
