"""controller node: command(k) and status(k) from state(k), estimate(k) and setpoint(k).

It processes the newest tick for which all three have arrived (lockstep: every tick; real
time: a tick whose inputs are incomplete is skipped, and the robot's stale-command watchdog
stops the arm if that goes on). The path comes from the planner's queryable at start-up.
"""

from __future__ import annotations

import logging
import time

import zenoh

from common.errors import ServiceError
from common.messages import Estimate, PathMsg, PhaseChange, RobotState, Setpoint, now_ns
from common.node import NodeBase, NodeConfig, query_bulk, serve
from services.controller.core import ControllerCore

log = logging.getLogger(__name__)


def fetch_path(session: zenoh.Session, key: str, timeout_s: float, stop: object) -> PathMsg:
    """Ask the planner's queryable for the path until it answers or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        payload = query_bulk(session, key, timeout_s=2.0)
        if payload is not None:
            return PathMsg.decode(payload)
        time.sleep(0.05)
    raise ServiceError(f"no path from the planner on {key!r} within {timeout_s} s")


class ControllerNode(NodeBase):
    service = "controller"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        self.lockstep = cfg.scenario.mode == "lockstep"
        self.states = self.channel(self.keys.robot_state, RobotState)
        self.estimates = self.channel(self.keys.estimate, Estimate)
        self.setpoints = self.channel(self.keys.setpoint, Setpoint)
        self.pub_status = self.publisher(self.keys.controller_status)
        self.pub_cmd = self.publisher(self.keys.robot_command)
        self.pub_phase = self.publisher(self.keys.phase)
        self.telemetry = self.telemetry_publisher("status")
        self.core: ControllerCore | None = None

    def run(self) -> int:
        sc = self.cfg.scenario
        path = fetch_path(self.session, self.keys.path, sc.run.lockstep_timeout, self.stop_event)
        self.core = core = ControllerCore(sc, path.points[0], path.start_normal, path.duration)
        log.info("path received: %d points; approaching", len(path.s))
        phase = core.phase
        cached = (b"", b"")
        while not self.stop_event.is_set():
            state = self.states.recv()
            if state.tick <= self.last_tick:
                if state.tick == self.last_tick:  # a re-sent state: the same answer
                    self.pub_status.put(cached[0])
                    self.pub_cmd.put(cached[1])
                continue
            if not self.lockstep:
                state = self.states.drain() or state
            k = state.tick
            est = self.estimates.wait_tick(k)
            sp = self.setpoints.wait_tick(k)
            if est.tick != k or sp.tick != k:
                continue  # real time: an input is already newer, this tick is skipped
            cmd, status = core.step(state, est, sp)
            cached = (status.encode(), cmd.encode())
            self.pub_status.put(cached[0])
            self.pub_cmd.put(cached[1])
            self.telemetry(k, cached[0])
            if self.record is not None:
                self.record.append(cached[0])
            self.last_tick = k
            if status.phase != phase:
                phase = status.phase
                if status.fault:
                    log.error("tick %d: phase %s: %s", k, phase, status.fault)
                else:
                    log.info("tick %d: phase %s", k, phase)
                change = PhaseChange(
                    tick=k, stamp=status.stamp, wall_ns=now_ns(), phase=phase, reason=status.fault
                )
                self.pub_phase.put(change.encode())
        return 0


def main(cfg: NodeConfig) -> int:
    return serve(ControllerNode(cfg))
