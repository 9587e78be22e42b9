"""controller node: command(k) and status(k) from state(k), estimate(k) and setpoint(k).

It processes the newest tick for which all three have arrived (lockstep: every tick; real
time: a tick whose inputs are incomplete is skipped, and the robot's stale-command watchdog
stops the arm if that goes on). The path comes from the planner's queryable at start-up.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict

import zenoh

from common.errors import ServiceError
from common.join import TickJoin
from common.messages import Estimate, PathMsg, PhaseChange, RobotState, Setpoint, now_ns
from common.node import NodeBase, NodeConfig
from services.controller.core import ControllerCore

log = logging.getLogger(__name__)


def fetch_path(session: zenoh.Session, key: str, timeout_s: float, stop: object) -> PathMsg:
    """Ask the planner's queryable for the path until it answers or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not getattr(stop, "is_set")():
        for reply in session.get(key, timeout=0.5):
            if reply.ok is not None:
                return PathMsg.decode(reply.ok.payload.to_bytes())
        time.sleep(0.05)
    raise ServiceError(f"no path from the planner on {key!r} within {timeout_s} s")


class ControllerNode(NodeBase):
    service = "controller"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        self.join = TickJoin(
            self.session,
            {
                "state": (self.keys.robot_state, RobotState),
                "estimate": (self.keys.estimate, Estimate),
                "setpoint": (self.keys.setpoint, Setpoint),
            },
            self.track,
        )
        self.pub_status = self.publisher(self.keys.controller_status)
        self.pub_cmd = self.publisher(self.keys.robot_command)
        self.pub_phase = self.publisher(self.keys.phase)
        self._cache: OrderedDict[int, tuple[bytes, bytes]] = OrderedDict()
        self.core: ControllerCore | None = None

    def run(self) -> int:
        sc = self.cfg.scenario
        path = fetch_path(self.session, self.keys.path, sc.run.lockstep_timeout, self.stop_event)
        self.core = core = ControllerCore(sc, path.points[0], path.start_normal)
        log.info("path received: %d points; approaching", len(path.s))
        join = self.join
        last = -1
        phase = core.phase
        while not self.stop_event.is_set():
            ev = join.poll(0.05)
            if ev is None:
                continue
            name, msg, fresh = ev
            if msg.tick in self._cache:
                if not fresh and msg.tick == last:  # a re-sent input: send the same answer
                    status_b, cmd_b = self._cache[msg.tick]
                    self.pub_status.put(status_b)
                    self.pub_cmd.put(cmd_b)
                continue
            k = msg.tick
            if k <= last:
                continue
            state, est, sp = join.at("state", k), join.at("estimate", k), join.at("setpoint", k)
            if state is None or est is None or sp is None:
                continue
            cmd, status = core.step(state, est, sp)  # type: ignore[arg-type]
            status_b, cmd_b = status.encode(), cmd.encode()
            self.pub_status.put(status_b)
            self.pub_cmd.put(cmd_b)
            self._cache[k] = (status_b, cmd_b)
            if len(self._cache) > 8:
                self._cache.popitem(last=False)
            last = k
            if status.phase != phase:
                phase = status.phase
                log.info("tick %d: phase %s", k, phase)
                self.pub_phase.put(
                    PhaseChange(tick=k, stamp=status.stamp, wall_ns=now_ns(), phase=phase).encode()
                )
        return 0


def main(cfg: NodeConfig) -> int:
    node = ControllerNode(cfg)
    node.install_signal_handlers()
    try:
        return node.run()
    finally:
        node.close()
