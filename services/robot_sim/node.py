"""robot_sim node: the simulated robot behind the robot interface (Zenoh I/O and the clock).

Lockstep: tick k+1 is simulated only after the command for tick k arrived. While waiting,
state k is re-published by the heartbeat thread (``NodeBase.resend``: a peer that joined
late still gets it; peers treat a repeated tick idempotently). No command for
``run.lockstep_timeout`` ends the node with an error: simulated time stands still
meanwhile, so the arm never moves on an old command.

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

from common.config import Scenario
from common.errors import ServiceError
from common.join import Channel, StampedInbox
from common.messages import JointVelocityCommand
from common.node import NodeBase, NodeConfig, Timing, serve, spin_wait, wait_until
from common.paths import PlannedPath
from services.robot_sim.core import SimCore

log = logging.getLogger(__name__)

WATCHDOG_S = 0.2  # lockstep: how often the watchdog looks for progress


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
        self.overrun_ticks = 0  # real time: servo ticks that started > half a period late
        self.stale_events = 0
        sc = cfg.scenario
        if sc.run.max_time == 0.0:  # auto, and not resolved by a launcher: from the plan
            sc = sc.resolved(PlannedPath(sc).duration)
        self.max_time = sc.run.max_time
        self.max_ticks = int(round(self.max_time / sc.run.dt))
        self.control_ticks = sc.run.control_ticks  # servo ticks per state and command
        self.failure = ""  # why robot_sim ended the run (saved in its summary)
        # per tick: state(k) published, command(k) received [ns]: the State -> Command latency
        self.timing = Timing(("state_out", "command_in", "late"))
        self.late_commands = 0  # real time: ticks whose command did not arrive in time
        self.ahead_commands = 0  # commands for a tick not simulated yet (refused)
        self.stale_starts: list[int] = []  # ticks at which zero velocity was first applied
        self._t_prev = 0.0  # monotonic time of the previous real-time tick
        self.inbox: StampedInbox | None = (
            None
            if cfg.scenario.mode == "lockstep"
            else StampedInbox(
                self.session, self.keys.robot_command, JointVelocityCommand, self.track
            )  # fmt: skip
        )
        # after the controller's terminal phase no more commands come: none is late then; a
        # loop peer whose liveliness token went stops the arm (real time)
        self.watch_loop()
        self._t_put = 0
        # lockstep: a FIFO, every command in order (real time: an inbox stamping arrivals)
        self.commands = (
            Channel(
                self.session,
                self.keys.robot_command,
                JointVelocityCommand,
                self.track,
                spin_s=spin_wait(cfg.scenario, "robot_sim", "controller"),
            )  # fmt: skip
            if cfg.scenario.mode == "lockstep"
            else None
        )
        for inp in (self.inbox, self.commands):
            if inp is not None:
                self.register_input(inp)

    # ---------------------------------------------------------------------------------------
    def _state(self):  # type: ignore[no-untyped-def]
        """The state with the robot's link figures: the previous tick's latency."""
        rows = self.timing.rows
        lat = -1.0
        if rows and rows[-1][2] > 0:
            lat = (rows[-1][2] - rows[-1][1]) / 1e3
        return self.core.state(self.late_ticks, self.dropped, lat, self.late_commands)

    def publish(self) -> None:
        tick = self.core.tick
        state = self._state().encode()
        if self.record is not None:  # the state for export and replay, recorded before it is
            self.record.append(state)  # sent: a stop meanwhile cannot lose one others saw
        self._t_put = time.time_ns()
        self.pub_state.put(state)
        truth = self.core.truth().encode()
        if self.record is not None:  # the truth for the samples
            self.record.append(truth)
        self.tele_state(tick, state)
        self.tele_truth(tick, truth)
        self.pub_truth.put(truth)
        self.resend = ((self.pub_state, state), (self.pub_truth, truth))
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
                "late_ticks": self.late_ticks, "overrun_ticks": self.overrun_ticks,
                "stale_events": self.stale_events, "dropped": self.dropped,
                "stale_starts": self.stale_starts[:100],
                "clamped": self.core.clamped_count, "failure": self.failure,
                "lost_commands": self.core.command_path.lost,
                "late_commands": self.late_commands, "ahead_commands": self.ahead_commands,
                "overwritten_commands": self.inbox.overwritten if self.inbox else 0,
            }  # fmt: skip
            log.info(
                "robot_sim stops at tick %d: %d late ticks, %d stale-command events, "
                "%d dropped commands, %d clamped commands",
                self.core.tick, self.late_ticks, self.stale_events, self.dropped,
                self.core.clamped_count,
            )  # fmt: skip

    def run_lockstep(self) -> int:
        """Block on the command channel; a watchdog thread times out."""
        commands = self.commands
        assert commands is not None
        timeout = self.cfg.scenario.run.lockstep_timeout
        self._progress = time.monotonic()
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
                if cmd.tick > self.core.tick:
                    self.ahead_commands += 1  # for a tick not simulated yet: refused
                continue  # a duplicate for an older tick
            t_cmd = time.time_ns()
            if self.core.tick == 0:
                self._loop_t0 = time.monotonic()  # lockstep time runs from the first command
            self.timing.add(self.core.tick, self._t_put, t_cmd, 0)
            self.core.step_period(cmd.dq)  # the period's target: the servo's ticks follow it
            self._check_stopped()
            self.publish()
            self._progress = time.monotonic()
        self.dropped = commands.dropped
        if self._failure:
            self.failure = self._failure
            raise ServiceError(self._failure, kind="timeout")
        return self._end_of_time()

    def _check_stopped(self) -> None:
        """The robot stopped itself at a limit (force, workspace) and retracted: end the run."""
        if self.core.stopped:
            self.failure = self.core.fault
            raise ServiceError(self.failure, kind="limit")

    def _end_of_time(self) -> int:
        """The loop left: if run.max_time was reached, that is a failure of the run."""
        if self.core.tick >= self.max_ticks and not self.stop_event.is_set():
            self.failure = f"run.max_time ({self.max_time:g} s) reached before the trace was done"
            raise ServiceError(self.failure, kind="time_limit")
        return 0

    def _lockstep_watchdog(self, timeout: float) -> None:
        """No command for ``timeout`` s: end the node with an error (the state is re-sent
        meanwhile by the heartbeat thread, as every node's last outputs are)."""
        while not self.stop_event.wait(WATCHDOG_S):
            idle = time.monotonic() - self._progress
            if idle > timeout:
                self._failure = f"lockstep: no command for tick {self.core.tick} within {timeout} s"
                log.error("%s", self._failure)
                self.exit_code = 1
                self.stop_event.set()
                os.kill(os.getpid(), signal.SIGTERM)
                return

    def _stamp_late(self, tick: int, t_arr: int) -> None:
        rows = self.timing.rows
        i = tick // self.control_ticks  # one row per state sent
        if 0 <= i < len(rows) and rows[i][0] == tick and rows[i][2] == 0:
            rows[i] = (tick, rows[i][1], t_arr, rows[i][3])

    def run_realtime(self) -> int:
        """The servo ticks by the wall clock at ``run.dt`` and never waits for the network; a
        state goes out every control period (``run.control_rate``). Command(k), the target
        for the period after State(k), is applied the tick it arrives; one that has not come
        when the next state goes out makes that period late (``late_commands``) and the
        previous target is held meanwhile (the motion generator moves on toward it, as the
        Franka controller extrapolates). ``robot.max_late`` ticks of late periods in a row, or
        a stall of this loop as long, stop the arm and end the run; a target older than
        ``robot.command_timeout`` brings the arm to a stop within its limits."""
        sc = self.cfg.scenario
        dt, n = sc.run.dt, self.control_ticks
        self.rt = _RealtimeLink(sc, n)
        self.publish()
        next_t = time.monotonic() + dt
        while not self.stop_event.is_set() and self.core.tick < self.max_ticks:
            wait_until(next_t)
            now = time.monotonic()
            if now - next_t > 0.5 * dt:  # this tick started more than half a period late
                self.overrun_ticks += 1
            self._servo_tick(now)
            next_t += dt
            if time.monotonic() > next_t:
                self.late_ticks += 1
                if time.monotonic() > next_t + 10 * dt:  # far behind: resynchronise
                    next_t = time.monotonic() + dt
        return self._end_of_time()

    def _servo_tick(self, now: float) -> None:
        """One real-time servo tick at monotonic time ``now``: take what arrived, check the
        link, step, and on a control tick account the period and publish the state."""
        rt, k = self.rt, self.core.tick
        assert self.inbox is not None
        fresh = self._take_commands(k, now)
        gap = round((now - self._t_prev) / self.cfg.scenario.run.dt) if self._t_prev else 1
        self._t_prev = now
        if self.peer_lost and not self.trace_over:
            self._stop_arm(
                f"robot: the {self.peer_lost}'s session closed (its liveliness token went) "
                f"at tick {k}: arm stopped", who=self.peer_lost, kind="peer_lost",
            )  # fmt: skip
        if gap >= rt.max_late:
            self._stop_arm(f"robot: its own loop stalled for {gap} ticks (robot.max_late = "
                           f"{rt.max_late}) at tick {k}: arm stopped", kind="stall")  # fmt: skip
        started = np.isfinite(rt.cmd_wall)
        stale = started and now - rt.cmd_wall > rt.timeout
        if stale and not self.trace_over and now - rt.cmd_wall > rt.max_hold:
            self._stop_arm(
                f"robot: held {now - rt.cmd_wall:.2f} s without a command (robot.max_hold = "
                f"{rt.max_hold:g} s) at tick {k}: arm stopped", who="controller", kind="starved",
            )  # fmt: skip
        if stale and not rt.stale_logged:
            self.stale_events += 1
            self.stale_starts.append(k)
            log.warning("command stale (> %.0f ms) at tick %d: the arm stops",
                        rt.timeout * 1e3, k)  # fmt: skip
        rt.stale_logged = stale
        if stale:
            self.core.step(np.zeros(7), stale=True)
        else:
            self.core.step(fresh.dq if fresh is not None else None)  # None: hold
        self._check_stopped()
        if self.core.tick % self.control_ticks == 0:
            self._end_period(k)
            self.publish()

    def _take_commands(self, k: int, now: float) -> JointVelocityCommand | None:
        """The newest command that arrived for a state already sent (None: none new); the
        one for the last state sent is noted with its arrival stamp."""
        rt, inbox = self.rt, self.inbox
        assert inbox is not None
        fresh: JointVelocityCommand | None = None
        for t_arr, cmd in inbox.take():
            if cmd.tick > k:
                self.ahead_commands += 1  # for a state not sent yet: refused
                continue
            if cmd.tick == rt.awaiting and rt.t_in == 0:
                rt.t_in = t_arr
            elif cmd.tick < rt.awaiting:  # came after its period: its latency still counts
                self._stamp_late(cmd.tick, t_arr)
            if cmd.tick > rt.newest_tick:
                rt.newest_tick = cmd.tick
                fresh = cmd
        self.dropped = inbox.dropped
        if fresh is not None:
            rt.cmd_wall = now
        return fresh

    def _end_period(self, k: int) -> None:
        """The period after the state of ``rt.awaiting`` ends: was its command in time?"""
        rt = self.rt
        late = rt.t_in == 0 and np.isfinite(rt.cmd_wall) and not self.trace_over
        self.timing.add(rt.awaiting, self._t_put, rt.t_in, int(late))
        if late:
            self.late_commands += 1
            rt.late_run += self.control_ticks
        else:
            rt.late_run = 0
        if rt.late_run >= rt.max_late:
            self._stop_arm(
                f"robot: {rt.late_run} consecutive ticks without a new command (robot.max_late "
                f"= {rt.max_late}) at tick {k}: arm stopped", who="controller", kind="starved",
            )  # fmt: skip
        rt.awaiting = self.core.tick
        rt.t_in = 0

    def _stop_arm(self, reason: str, who: str = "", kind: str = "") -> None:
        """Bring the arm to rest within its limits (the run ends: the rest of the stop is
        simulated at once, at most 1 s of it), say why, and end the run. The cause is noted
        first: a stop request meanwhile (the launcher's, on the same event) keeps it."""
        self.failure = reason
        self.note_cause(reason, who, kind)
        log.error("%s", reason)
        self.stale_starts.append(self.core.tick)
        for _ in range(int(1.0 / self.cfg.scenario.run.dt)):
            self.core.step(np.zeros(7), stale=True)
            if not self.core.motion.v.any():
                break
        self.publish()
        raise ServiceError(reason, who=who, kind=kind)


class _RealtimeLink:
    """The real-time loop's view of its command link."""

    def __init__(self, sc: Scenario, control_ticks: int) -> None:
        self.timeout = sc.robot.command_timeout
        self.max_late = sc.robot.max_late
        self.max_hold = sc.robot.max_hold
        self.cmd_wall = -np.inf  # when the newest applied command arrived (monotonic)
        self.newest_tick = -1
        self.stale_logged = False
        self.late_run = 0  # ticks of late periods in a row
        self.awaiting = 0  # the tick of the last state sent, whose command is due
        self.t_in = 0  # when that command arrived [ns] (0: not yet)


def main(cfg: NodeConfig) -> int:
    return serve(SimNode(cfg))
