"""estimator node: Estimate(k) from RobotState(k) and ControllerStatus(k-1).

Lockstep waits for both; real-time uses the newest status. A repeated state tick gets the
cached estimate again (idempotent), so a re-sent state never updates the filter twice.
"""

from __future__ import annotations

import logging
from collections import OrderedDict

import zenoh

from common.join import TickJoin
from common.messages import ControllerStatus, RobotState
from common.node import NodeBase, NodeConfig
from services.estimator.core import EstimatorCore

log = logging.getLogger(__name__)


class EstimatorNode(NodeBase):
    service = "estimator"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        sc = cfg.scenario
        self.core = EstimatorCore(sc.estimator, sc.probe, sc.run.dt)
        self.lockstep = sc.mode == "lockstep"
        self.join = TickJoin(
            self.session,
            {
                "state": (self.keys.robot_state, RobotState),
                "status": (self.keys.controller_status, ControllerStatus),
            },
            self.track,
        )
        self.pub = self.publisher(self.keys.estimate)
        self._cache: OrderedDict[int, bytes] = OrderedDict()

    def run(self) -> int:
        join = self.join
        while not self.stop_event.is_set():
            ev = join.poll(0.05)
            if ev is None:
                continue
            state = join.latest["state"]
            if state is None:
                continue
            k = state.tick
            if k in self._cache:
                if ev[0] == "state" and ev[1].tick == k:
                    self.pub.put(self._cache[k])  # re-sent state: same answer
                continue
            if self.lockstep and k > 0:
                status = join.at("status", k - 1)
                if status is None:
                    continue
            else:
                status = join.latest["status"]
            payload = self.core.update(state, status).encode()  # type: ignore[arg-type]
            self.pub.put(payload)
            self._cache[k] = payload
            if len(self._cache) > 8:
                self._cache.popitem(last=False)
        log.info("estimator stops: %d updates rejected by the gate", self.core.rejected)
        return 0


def main(cfg: NodeConfig) -> int:
    node = EstimatorNode(cfg)
    node.install_signal_handlers()
    try:
        return node.run()
    finally:
        node.close()
