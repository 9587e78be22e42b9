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
import os
import signal
import threading
import time

import numpy as np

from common.errors import ServiceError
from common.join import Channel
from common.messages import JointVelocityCommand
from common.node import NodeBase, NodeConfig, serve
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
        self.tele_state = self.telemetry_publisher("state")
        self.tele_truth = self.telemetry_publisher("truth")
        self.dropped = 0
        self.late_ticks = 0
        self.stale_events = 0
        self.max_ticks = int(round(cfg.scenario.run.max_time / cfg.scenario.run.dt))
        self._truth = b""
        self.failure = ""  # why robot_sim ended the run (saved in its summary)
        # lockstep: a FIFO, every command in order; real time: a ring, the newest wins
        self.commands = Channel(
            self.session, self.keys.robot_command, JointVelocityCommand, self.track,
            ring=cfg.scenario.mode != "lockstep", spin_s=cfg.scenario.run.spin_wait,
        )  # fmt: skip

    # ---------------------------------------------------------------------------------------
    def publish(self) -> None:
        tick = self.core.tick
        state = self.core.state(self.late_ticks, self.dropped).encode()
        self.pub_state.put(state)
        self._truth = self.core.truth().encode()  # kept for the watchdog's re-sends
        if self.record is not None:
            self.record.append(self._truth)
        self.tele_state(tick, state)
        self.tele_truth(tick, self._truth)
        self.pub_truth.put(self._truth)
        self.last_tick = tick

    def run(self) -> int:
        self._loop_t0 = time.monotonic()
        try:
            if self.cfg.scenario.mode == "lockstep":
                return self.run_lockstep()
            return self.run_realtime()
        finally:
            self.summary = {
                "ticks": self.core.tick, "loop_wall_s": time.monotonic() - self._loop_t0,
                "late_ticks": self.late_ticks,
                "stale_events": self.stale_events, "dropped": self.dropped,
                "clamped": self.core.clamped_count, "failure": self.failure,
                "lost_commands": self.core.command_path.lost,
            }  # fmt: skip
            log.info(
                "robot_sim stops at tick %d: %d late ticks, %d stale-command events, "
                "%d dropped commands, %d clamped commands",
                self.core.tick, self.late_ticks, self.stale_events, self.dropped,
                self.core.clamped_count,
            )  # fmt: skip

    def run_lockstep(self) -> int:
        """Block on the command channel; a watchdog thread re-sends and times out."""
        commands = self.commands
        timeout = self.cfg.scenario.run.lockstep_timeout
        self._progress = time.monotonic()
        self._payload_lock = threading.Lock()
        self._failure: str | None = None
        watchdog = threading.Thread(target=self._lockstep_watchdog, args=(timeout,), daemon=True)
        self.publish()
        watchdog.start()
        while not self.stop_event.is_set() and self.core.tick < self.max_ticks:
            cmd = commands.recv()
            self.dropped = commands.dropped
            if self._failure:
                break
            if cmd.tick != self.core.tick:
                continue  # a duplicate for an older tick
            if self.core.tick == 0:
                self._loop_t0 = time.monotonic()  # lockstep time runs from the first command
            with self._payload_lock:
                self.core.step(cmd.dq)
                self.publish()
                self._progress = time.monotonic()
        self.dropped = commands.dropped
        if self._failure:
            self.failure = self._failure
            raise ServiceError(self._failure)
        return self._end_of_time()

    def _end_of_time(self) -> int:
        """The loop left: if run.max_time was reached, that is a failure of the run."""
        if self.core.tick >= self.max_ticks and not self.stop_event.is_set():
            self.failure = (
                f"run.max_time ({self.cfg.scenario.run.max_time:g} s) reached before the trace "
                "was done"
            )
            raise ServiceError(self.failure)
        return 0

    def _lockstep_watchdog(self, timeout: float) -> None:
        """Re-send the current state every RESEND_S while no command comes (a late joiner
        still gets it); after ``timeout`` s end the node with an error."""
        while not self.stop_event.wait(RESEND_S):
            idle = time.monotonic() - self._progress
            if idle > timeout:
                self._failure = f"lockstep: no command for tick {self.core.tick} within {timeout} s"
                log.error("%s", self._failure)
                self.exit_code = 1
                self.stop_event.set()
                os.kill(os.getpid(), signal.SIGTERM)
                return
            if idle > RESEND_S:
                with self._payload_lock:
                    self.pub_state.put(self.core.state(self.late_ticks, self.dropped).encode())
                    self.pub_truth.put(self._truth)

    def run_realtime(self) -> int:
        commands = self.commands
        last: JointVelocityCommand | None = None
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
            cmd = commands.drain()  # the newest valid command (undecodable ones are counted)
            self.dropped = commands.dropped
            now = time.monotonic()
            if cmd is not None and cmd is not last:
                last = cmd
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
        return self._end_of_time()


def main(cfg: NodeConfig) -> int:
    return serve(SimNode(cfg))
