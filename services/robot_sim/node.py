"""robot_sim node: the simulated robot behind the robot interface (Zenoh I/O and the clock).

Lockstep: tick k+1 is simulated only after the command for tick k arrived. While waiting,
state k is re-published every ``RESEND_S`` (a peer that joined late still gets it; peers treat
a repeated tick idempotently). No command for ``run.lockstep_timeout`` ends the node with an
error: simulated time stands still meanwhile, so the arm never moves on an old command.

Real-time: ticks at ``run.dt`` by the wall clock; the newest command wins; a command older
than ``robot.command_timeout`` is replaced by zero velocity (logged once per episode); ticks
that overrun their period are counted as late.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from common.errors import MessageError, ServiceError
from common.messages import JointVelocityCommand
from common.node import NodeBase, NodeConfig
from common.transport import Inbox, Latest
from services.robot_sim.core import SimCore

log = logging.getLogger(__name__)

RESEND_S = 0.2


class SimNode(NodeBase):
    service = "robot_sim"

    def __init__(self, cfg: NodeConfig, session=None) -> None:  # type: ignore[no-untyped-def]
        super().__init__(cfg, session)
        self.core = SimCore(cfg.scenario)
        self.pub_state = self.publisher(self.keys.robot_state)
        self.pub_truth = self.publisher(self.keys.sim_truth)
        self.dropped = 0
        self.late_ticks = 0
        self.stale_events = 0
        self.max_ticks = int(round(cfg.scenario.run.max_time / cfg.scenario.run.dt))

    # ---------------------------------------------------------------------------------------
    def publish(self) -> None:
        self.pub_state.put(self.core.state(self.late_ticks, self.dropped).encode())
        self.pub_truth.put(self.core.truth().encode())

    def _decode(self, payload: bytes) -> JointVelocityCommand | None:
        try:
            return JointVelocityCommand.decode(payload)
        except MessageError as exc:
            self.dropped += 1
            log.warning("dropped command #%d that failed to decode: %s", self.dropped, exc)
            return None

    def run(self) -> int:
        try:
            if self.cfg.scenario.mode == "lockstep":
                return self.run_lockstep()
            return self.run_realtime()
        finally:
            log.info(
                "robot_sim stops at tick %d: %d late ticks, %d stale-command events, "
                "%d dropped commands, %d clamped commands",
                self.core.tick, self.late_ticks, self.stale_events, self.dropped,
                self.core.clamped_count,
            )  # fmt: skip

    def run_lockstep(self) -> int:
        inbox = Inbox(self.session, self.keys.robot_command)
        self.track(inbox.undeclare)
        timeout = self.cfg.scenario.run.lockstep_timeout
        self.publish()
        last_seen = time.monotonic()
        last_sent = last_seen
        while not self.stop_event.is_set() and self.core.tick < self.max_ticks:
            payload = inbox.get(timeout=0.05)
            now = time.monotonic()
            if payload is None:
                if now - last_seen > timeout:
                    raise ServiceError(
                        f"lockstep: no command for tick {self.core.tick} within {timeout} s"
                    )
                if now - last_sent > RESEND_S:
                    self.publish()
                    last_sent = now
                continue
            cmd = self._decode(payload)
            if cmd is None or cmd.tick != self.core.tick:
                continue  # a duplicate for an older tick, or garbage
            self.core.step(cmd.dq)
            self.publish()
            last_seen = last_sent = time.monotonic()
        return 0

    def run_realtime(self) -> int:
        latest = Latest(self.session, self.keys.robot_command)
        self.track(latest.undeclare)
        dt = self.cfg.scenario.run.dt
        timeout = self.cfg.scenario.robot.command_timeout
        cmd_dq = np.zeros(7)
        cmd_wall = -np.inf
        stale_logged = False
        self.publish()
        next_t = time.monotonic() + dt
        while not self.stop_event.is_set() and self.core.tick < self.max_ticks:
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            payload, _ = latest.take()
            now = time.monotonic()
            if payload is not None:
                cmd = self._decode(payload)
                if cmd is not None:
                    cmd_dq, cmd_wall = cmd.dq, now
            stale = now - cmd_wall > timeout
            if stale and not stale_logged and np.isfinite(cmd_wall):
                self.stale_events += 1
                log.warning(
                    "command stale (> %.0f ms) at tick %d: zero velocity applied",
                    timeout * 1e3, self.core.tick,
                )  # fmt: skip
            stale_logged = stale
            self.core.step(np.zeros(7) if stale else cmd_dq, stale=stale)
            self.publish()
            next_t += dt
            if time.monotonic() > next_t:
                self.late_ticks += 1
                if time.monotonic() > next_t + 10 * dt:  # far behind: resynchronise
                    next_t = time.monotonic() + dt
        return 0


def main(cfg: NodeConfig) -> int:
    node = SimNode(cfg)
    node.install_signal_handlers()
    try:
        return node.run()
    finally:
        node.close()
