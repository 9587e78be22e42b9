"""planner node: plans the timed trajectory once, publishes it and answers queries for it
(and puts it again when a node's heartbeat says its queries found no queryable).

Nothing per tick: the controller interpolates the trajectory from its own trace start, so
the planner is off the per-tick chain (docs/architecture.md).
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from common.bulk import split
from common.node import NodeBase, NodeConfig, serve, wanted
from services.planner.core import PlannerCore

log = logging.getLogger(__name__)

REPUT_MIN_S = 1.0  # s between two puts of the path a node's heartbeat asked for


class PlannerNode(NodeBase):
    service = "planner"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        self.core = PlannerCore(cfg.scenario)
        # the path in chunks: a long path is megabytes, and the low-latency transport drops
        # any message over ~64 KiB (common.bulk)
        self.path_chunks = split(self.core.path.to_msg().encode())
        self.queryable = self.session.declare_queryable(self.keys.path, self._on_query)
        self.track(self.queryable.undeclare)
        # chunks must not be dropped under load: block rather than drop (start-up only)
        self.pub_path = self.session.declare_publisher(
            self.keys.path, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.track(self.pub_path.undeclare)
        # a node whose queries found no queryable asks in its heartbeat (common.node.BulkFetch)
        self._wanted = threading.Event()
        beats = self.session.declare_subscriber(self.keys.heartbeat_all, self._on_beat)
        self.track(beats.undeclare)
        log.info(
            "path: %d points, %.4f m, %.3f s at %.4f m/s, %d chunks",
            len(self.core.path.s), self.core.path.length, self.core.path.duration,
            cfg.scenario.path.speed, len(self.path_chunks),
        )  # fmt: skip
        log.info("timing law: %s", self.core.path.speed_note)

    def _on_query(self, query: zenoh.Query) -> None:
        for chunk in self.path_chunks:
            query.reply(self.keys.path, chunk)

    def _on_beat(self, sample: zenoh.Sample) -> None:  # (a Zenoh thread: no put here)
        if wanted(sample.payload.to_bytes(), "path"):
            self._wanted.set()

    def run(self) -> int:
        for chunk in self.path_chunks:
            self.pub_path.put(chunk)
        last_put = time.monotonic()
        while not self.stop_event.is_set():  # serve queries (and wishes) until stopped
            if not self._wanted.wait(0.5):
                continue
            self._wanted.clear()
            if time.monotonic() - last_put < REPUT_MIN_S:
                continue
            log.info("path put again: a node's queries found no queryable (its heartbeat)")
            for chunk in self.path_chunks:
                self.pub_path.put(chunk)
            last_put = time.monotonic()
        return 0


def main(cfg: NodeConfig) -> int:
    return serve(PlannerNode(cfg))
