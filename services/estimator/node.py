"""estimator node: Estimate(k) from RobotState(k) and ControllerStatus(k-1).

Lockstep waits for both; real-time uses the newest status. A repeated state tick gets the
same estimate again (idempotent), so a re-sent state never updates the filter twice.
"""

from __future__ import annotations

import logging

import zenoh

from common.messages import ControllerStatus, RobotState
from common.node import NodeBase, NodeConfig, serve
from services.estimator.core import EstimatorCore

log = logging.getLogger(__name__)


class EstimatorNode(NodeBase):
    service = "estimator"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        self.core = EstimatorCore.from_scenario(cfg.scenario)
        self.states = self.channel(self.keys.robot_state, RobotState)
        self.statuses = self.channel(self.keys.controller_status, ControllerStatus)
        self.pub = self.publisher(self.keys.estimate)
        self.telemetry = self.telemetry_publisher("estimate")

    def run(self) -> int:
        def compute(state: RobotState, status: ControllerStatus | None) -> bytes:
            return self.core.update(state, status).encode()

        def publish(tick: int, payload: bytes, repeat: bool) -> None:
            self.pub.put(payload)
            if not repeat:
                self.telemetry(tick, payload)
                if self.record is not None:
                    self.record.append(payload)

        try:
            self.follow_states(self.states, self.statuses, compute, publish, self.pub)
        finally:
            log.info("estimator stops at tick %d: %d updates rejected by the gate, the slope "
                     "let go %d times after a run of them", self.last_tick, self.core.rejected,
                     self.core.reopened)  # fmt: skip
        return 0


def main(cfg: NodeConfig) -> int:
    return serve(EstimatorNode(cfg))
