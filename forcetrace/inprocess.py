"""The same cores in one process without Zenoh (sweeps, and the transport's cost).

The per-tick dataflow is the distributed one, a tick k being a control period (N servo
ticks; N = 1 at 1 kHz) (docs/architecture.md, the per-tick dataflow):
    trajectory  = planner (once)
    state(k), truth(k) = sim
    command(k), status(k) = controller(state(k), estimate(k-L N)) (setpoint from the trajectory;
                                                                   L: run.estimate_lag)
    estimate(k) = estimator(state(k), status(k-N))                (beside the controller)
    sim.step(command(k)) N times
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

from common.config import Scenario
from common.messages import TERMINAL_PHASES, ControllerStatus, Estimate, PathMsg
from common.runfolder import Samples
from services.controller.core import ControllerCore, estimate_periods
from services.estimator.core import EstimatorCore
from services.planner.core import PlannerCore
from services.robot_sim.core import SimCore


@dataclass
class RunResult:
    samples: Samples
    path: PathMsg
    wall_s: float
    late_ticks: int = 0
    failure: str | None = None  # why the trace did not complete (None: it did)
    # per service, the messages as a distributed run's services send them (records/)
    records: dict[str, list[bytes]] = field(default_factory=dict)


def run_failure(status: ControllerStatus | None, max_time: float) -> str | None:
    """Why a run that ended with this last status failed (None: it completed)."""
    if status is None:
        return "the controller never answered"
    if status.phase == "failed":
        return f"controller: {status.fault}"
    if status.phase != "done":
        return (
            f"run.max_time ({max_time:g} s) reached in phase {status.phase!r} before the "
            "trace was done"
        )
    return None


class LaggedEstimates:
    """The estimates as the controller takes them in lockstep: each state's estimate goes in
    (``push``), and ``due`` is the one of the state ``estimate_periods`` states before (None
    until there is one): what the distributed controller waits for."""

    def __init__(self, scenario: Scenario) -> None:
        self._q: deque[Estimate] = deque(maxlen=estimate_periods(scenario))

    @property
    def due(self) -> Estimate | None:
        return self._q[0] if len(self._q) == self._q.maxlen else None

    def push(self, estimate: Estimate) -> None:
        self._q.append(estimate)


def run_inprocess(scenario: Scenario) -> RunResult:
    planner = PlannerCore(scenario)
    scenario = scenario.resolved(planner.path.duration)  # run.max_time = 0: from the plan
    path = planner.path.to_msg()
    sim = SimCore(scenario)
    est = EstimatorCore.from_scenario(scenario)
    ctl = ControllerCore.from_path(scenario, path)
    samples = Samples()
    sim_rec: list[bytes] = []  # states and truth, in the order robot_sim sends them
    ctl_rec: list[bytes] = []
    est_rec: list[bytes] = []
    status: ControllerStatus | None = None
    estimate: Estimate | None = None
    lagged = LaggedEstimates(scenario)
    max_ticks = int(round(scenario.run.max_time / scenario.run.dt))
    t0 = time.perf_counter()
    while sim.tick < max_ticks:
        state = sim.state()
        truth = sim.truth()
        cmd, new_status = ctl.update(state, lagged.due)  # estimate(k-L)
        estimate = est.update(state, status)  # status(k-1)
        lagged.push(estimate)
        status = new_status
        samples.add(truth, estimate, status)
        sim_rec += (state.encode(), truth.encode())
        ctl_rec.append(status.encode())
        est_rec.append(estimate.encode())
        if status.phase in TERMINAL_PHASES:
            break
        sim.step_period(cmd.dq)  # the period's target; the servo's ticks follow it
        if sim.stopped:  # the robot's own limit (force, workspace): as robot_sim's node does
            break
    return RunResult(
        samples=samples, path=path, wall_s=time.perf_counter() - t0,
        failure=sim.fault or run_failure(status, scenario.run.max_time),
        records={"robot_sim": sim_rec, "controller": ctl_rec, "estimator": est_rec},
    )  # fmt: skip
