"""controller node: command(k) and status(k) from state(k) and the newest estimate.

The only per-tick chain is State(k) -> controller -> Command(k): the setpoint comes from the
planner's timed trajectory (fetched once from its queryable at start-up and interpolated
here), the estimate is the newest one (lockstep: exactly the estimate of the state
``run.estimate_lag`` periods before, so the estimator runs beside the controller, off the
chain; real time: whatever arrived last). The command goes out before the status.
"""

from __future__ import annotations

import logging
import time

import zenoh

from common.errors import ServiceError
from common.messages import Estimate, PathMsg, PhaseChange, RobotState, now_ns
from common.node import BulkFetch, NodeBase, NodeConfig, Timing, serve
from services.controller.core import ControllerCore, estimate_periods

log = logging.getLogger(__name__)


def fetch_path(node: NodeBase, timeout_s: float) -> PathMsg:
    """The path from the planner (its queryable, or its puts once the heartbeat asks: see
    common.node.BulkFetch) until it comes or ``timeout_s`` passes (each query given 1 s;
    a slow start is logged, attempt by attempt)."""
    t0 = time.monotonic()
    attempts = 0
    fetch = BulkFetch(node, node.keys.path, "path")
    try:
        while time.monotonic() - t0 < timeout_s and not node.stop_event.is_set():
            payload = fetch.poll(query_timeout_s=1.0)
            attempts += 1
            if payload is not None:
                if attempts > 1:
                    log.info("path received after %d queries, %.1f s", attempts,
                             time.monotonic() - t0)  # fmt: skip
                return PathMsg.decode(payload)
            if attempts % 5 == 0:
                log.warning("no path from the planner yet (%.1f s, %d queries)",
                            time.monotonic() - t0, attempts)  # fmt: skip
            time.sleep(0.05)
    finally:
        fetch.close()
    raise ServiceError(f"no path from the planner on {node.keys.path!r} within {timeout_s:g} s")


class ControllerNode(NodeBase):
    service = "controller"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        self.lockstep = cfg.scenario.mode == "lockstep"
        self.states = self.channel(
            self.keys.robot_state, RobotState, critical=True, sender="robot_sim"
        )
        self.estimates = self.channel(self.keys.estimate, Estimate)
        self.pub_status = self.publisher(self.keys.controller_status)
        self.pub_cmd = self.publisher(self.keys.robot_command)
        self.pub_phase = self.publisher(self.keys.phase)
        self.telemetry = self.telemetry_publisher("status")
        self.core: ControllerCore | None = None
        self.timing = Timing(("state_in", "estimate_in", "done", "out"))

    def run(self) -> int:
        sc = self.cfg.scenario
        # until the loop: the path (fetch_path bounds the wait and names it), then the
        # approach planned from the arm's pose (seconds of IK on a busy machine); the
        # heartbeat says so, and the launcher waits as for a start-up
        self.stage = "planning"
        path = fetch_path(self, sc.run.lockstep_timeout)
        self.core = core = ControllerCore.from_path(sc, path)
        log.info("trajectory received: %d points, %.3f s", len(path.s), path.duration)
        pending: RobotState | None = self.states.recv()
        assert pending is not None
        core.activate(pending.q)
        self.stage = "running"
        log.info("approach planned; approaching")
        phase = core.phase
        step = sc.run.control_ticks  # servo ticks per state: Estimate(k - step) is the last
        lag = estimate_periods(sc)  # lockstep: Estimate(k - lag step) is the one taken
        cached = (b"", b"")
        clock = time.time_ns
        while not self.stop_event.is_set():
            if pending is not None:
                state, pending = pending, None
            else:
                state = self.states.recv()
            t_state = clock()
            if state.tick <= self.last_tick:
                if state.tick == self.last_tick:  # a re-sent state: the same answer
                    self.pub_status.put(cached[0])
                    self.pub_cmd.put(cached[1])
                continue
            if not self.lockstep:
                state = self.states.drain() or state
            k = state.tick
            # The newest estimate, not this tick's: the estimator runs beside the controller,
            # off the critical path (lockstep: exactly the estimate run.estimate_lag states
            # before, deterministic: the FIFO gives each in turn)
            if self.lockstep:
                est = self.estimates.wait_tick(k - lag * step) if k >= lag * step else None
            else:
                est = self.estimates.drain()  # (too old in contact: the core's fault)
            t_est = clock()
            cmd, status = core.update(state, est)
            t_done = clock()
            cmd_bytes = cmd.encode()
            self.pub_cmd.put(cmd_bytes)  # the command first: it is the critical path
            t_out = clock()
            cached = (status.encode(), cmd_bytes)
            self.pub_status.put(cached[0])
            self.resend = ((self.pub_cmd, cmd_bytes), (self.pub_status, cached[0]))
            self.timing.add(k, t_state, t_est, t_done, t_out)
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
