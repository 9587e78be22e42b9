"""planner node: publishes the path (once, and answers queries for it) and Setpoint(k).

Setpoint(k) is computed from RobotState(k) (the tick) and ControllerStatus(k-1) (the trace
start); lockstep waits for both, real-time uses the newest status.
"""

from __future__ import annotations

import logging
from collections import OrderedDict

import zenoh

from common.join import TickJoin
from common.messages import ControllerStatus, RobotState
from common.node import NodeBase, NodeConfig
from services.planner.core import PlannerCore

log = logging.getLogger(__name__)


class PlannerNode(NodeBase):
    service = "planner"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        self.core = PlannerCore(cfg.scenario)
        self.lockstep = cfg.scenario.mode == "lockstep"
        self.path_payload = self.core.path.to_msg().encode()
        queryable = self.session.declare_queryable(self.keys.path, self._on_query)
        self.track(queryable.undeclare)
        self.pub_path = self.publisher(self.keys.path)
        self.pub = self.publisher(self.keys.setpoint)
        self.join = TickJoin(
            self.session,
            {
                "state": (self.keys.robot_state, RobotState),
                "status": (self.keys.controller_status, ControllerStatus),
            },
            self.track,
        )
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        log.info(
            "path: %d points, %.4f m, %.3f s at %.4f m/s",
            len(self.core.path.s), self.core.path.length, self.core.path.duration,
            cfg.scenario.path.speed,
        )  # fmt: skip

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.path, self.path_payload)

    def run(self) -> int:
        self.pub_path.put(self.path_payload)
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
                    self.pub.put(self._cache[k])
                continue
            if self.lockstep and k > 0:
                status = join.at("status", k - 1)
                if status is None:
                    continue
            else:
                status = join.latest["status"]
            trace_tick = status.trace_tick if status is not None else -1  # type: ignore[union-attr]
            payload = self.core.setpoint(k, trace_tick).encode()
            self.pub.put(payload)
            self._cache[k] = payload
            if len(self._cache) > 8:
                self._cache.popitem(last=False)
        return 0


def main(cfg: NodeConfig) -> int:
    node = PlannerNode(cfg)
    node.install_signal_handlers()
    try:
        return node.run()
    finally:
        node.close()
