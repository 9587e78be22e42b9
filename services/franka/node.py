"""franka node: a real Franka (or franky-sim) behind the robot interface, through franky.

The arm's 1 kHz loop runs in libfranka's real-time thread inside franky-control; this node
runs at ``run.control_rate``: it reads the robot's state and the wrist sensor's samples,
publishes a ``RobotState`` (the samples batched, as robot_sim does), and turns each new
``JointVelocityCommand`` into a franky ``JointVelocityMotion`` whose target is the command
(clamped to the arm's limits) held for ``robot.command_timeout``: a controller that stops
sending brings the arm to rest within its acceleration and jerk limits in the real-time
thread, without this process. A libfranka error (a reflex, a joint limit,
communication_constraints_violation), the guard's force or workspace limit, a silent
sensor or a lost loop peer end the run non-zero naming it; recovery only when the user
asks (``franky``'s ``recover_from_errors``, not called here).

``--truth HOST:PORT``: a test bench's ground truth (``forcetrace bench-robot``), received
over UDP with the bench's robot time and recorded on this node's ticks; a real arm has none.
"""

from __future__ import annotations

import argparse
import logging
import socket
import threading
import time
from collections import deque
from dataclasses import replace
from typing import Any

import numpy as np

from common.errors import ConfigError, MessageError, ServiceError
from common.join import StampedInbox
from common.messages import GroundTruth, JointVelocityCommand
from common.netft import NetFTReader, SensorError
from common.node import NodeBase, NodeConfig, serve, wait_until
from common.paths import PlannedPath
from services.franka.core import FrankaCore

log = logging.getLogger(__name__)

# the arm's own force reflex in the real-time thread (a franky reaction on O_F_ext_hat_K, the
# arm's estimate of the external wrench): at the guard's force limit plus the estimate's own
# error (offsets of 1-2 N that change with the pose, docs/realism.md), from its value at rest
# when the driver connected; the guard at the control rate, on the wrist sensor, comes first
REFLEX_MARGIN_N = 3.0
CONNECT_TIMEOUT_S = 3.0  # s: franky-sim answers in ~10 ms, a real FCI within a second
FLANGE_TOLERANCE_M = 1e-3  # the robot's flange pose against robot.model's, at connection
FLANGE_TOLERANCE_DEG = 0.5
TRUTH_REQUEST = b"truth"


def connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> Any:
    """A franky ``Robot`` at ``address``; ServiceError naming the address and libfranka's
    reason (a refused connection, a protocol version this libfranka does not speak), or
    that nothing answered within ``timeout_s``."""
    try:
        import franky  # noqa: PLC0415 (the franka extra)
    except ImportError as exc:
        raise ConfigError(
            "robot", "the franka driver needs pip install 'forcetrace[franka]'"
        ) from exc
    box: dict[str, Any] = {}

    def attempt() -> None:
        try:
            box["robot"] = franky.Robot(address, realtime_config=franky.RealtimeConfig.Ignore)
        except Exception as exc:  # noqa: BLE001 - libfranka's exceptions, named below
            box["error"] = exc

    th = threading.Thread(target=attempt, daemon=True)
    th.start()
    th.join(timeout_s)
    if "robot" in box:
        return box["robot"]
    if "error" in box:
        exc = box["error"]
        raise ServiceError(
            f"franka: no robot at {address}: {type(exc).__name__}: {exc}", kind="connect"
        )
    raise ServiceError(f"franka: no answer from {address} within {timeout_s:g} s", kind="connect")


def _reported_arm(robot: Any) -> str:
    """The arm model the robot reports in its URDF ("fr3", "panda"; "" if unknown)."""
    try:
        urdf = str(robot.model_urdf)
    except Exception:  # noqa: BLE001 - an older libfranka has no model_urdf
        return ""
    head = urdf[:2000].lower()
    return "fr3" if "fr3" in head else ("panda" if "panda" in head else "")


def _mode_name(s: Any) -> str:
    """libfranka's RobotMode as its name ("Idle", "Move", "Reflex", ...)."""
    return str(getattr(s, "robot_mode", "")).rsplit(".", 1)[-1]


def _errors_text(s: Any) -> str:
    """The robot's current errors ("" while none): libfranka's Errors print as a list of the
    active ones' names."""
    text = str(getattr(s, "current_errors", ""))
    return "" if text in ("", "[]") else text


class TruthLink:
    """The bench's truth over UDP: asks once, then keeps the newest records by robot time."""

    def __init__(self, address: str) -> None:
        host, _, port = address.partition(":")
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.1)
        self.by_ms: deque[tuple[int, GroundTruth]] = deque(maxlen=400)
        self._lock = threading.Lock()  # the receiver appends while the loop looks up
        self._stop = threading.Event()
        self.sock.sendto(TRUTH_REQUEST, self.addr)
        self._th = threading.Thread(target=self._rx, daemon=True, name="truth")
        self._th.start()

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            try:
                msg = GroundTruth.decode(data)
            except MessageError:
                continue
            with self._lock:
                self.by_ms.append((msg.tick, msg))

    def at(self, robot_ms: int) -> GroundTruth | None:
        """The newest truth at or before ``robot_ms``."""
        with self._lock:  # iterating the deque while the receiver appends would raise
            for ms, msg in reversed(self.by_ms):
                if ms <= robot_ms:
                    return msg
        return None

    def close(self) -> None:
        self._stop.set()
        self._th.join(timeout=1.0)
        self.sock.close()


def add_flags(parser: argparse.ArgumentParser) -> list[str]:
    parser.add_argument(
        "--truth",
        default="",
        metavar="HOST:PORT",
        help="a test bench's ground truth (forcetrace bench-robot)",
    )
    return ["truth"]


class FrankaNode(NodeBase):
    service = "franka"

    def __init__(self, cfg: NodeConfig, session=None) -> None:  # type: ignore[no-untyped-def]
        sc = cfg.scenario
        truth = str(cfg.options.get("truth") or "")
        if sc.mode != "realtime":
            raise ConfigError("mode", "the franka driver runs a real arm: mode must be realtime")
        if not sc.robot.address:
            raise ConfigError("robot.address", "the franka driver needs the robot's address")
        if sc.sensor.source == "sim":
            raise ConfigError(
                "sensor.source",
                "a real arm has no simulated sensor: netft (with sensor.address) or robot",
            )
        if sc.sensor.source == "netft" and not sc.sensor.address:
            raise ConfigError("sensor.address", "sensor.source = netft needs the box's address")
        super().__init__(cfg, session)
        self.core = FrankaCore(sc)
        self.pub_state = self.publisher(self.keys.robot_state)
        self.pub_truth = self.publisher(self.keys.sim_truth)
        self.inbox = StampedInbox(
            self.session, self.keys.robot_command, JointVelocityCommand, self.track
        )
        self.register_input(self.inbox)
        if sc.run.max_time == 0.0:
            sc = sc.resolved(PlannedPath(sc).duration)
        self.max_time = sc.run.max_time
        self.failure = ""
        self.late_commands = 0
        self.motions = 0
        self.watch_loop()
        self.stage = "connecting"
        self.sensor: NetFTReader | None = None
        self.truth: TruthLink | None = None
        try:
            self.robot = connect(sc.robot.address)
            self.robot.relative_dynamics_factor = sc.robot.dynamics_factor
            reported = _reported_arm(self.robot)
            if reported and reported != sc.robot.model:
                raise ConfigError(
                    "robot.model",
                    f"the robot at {sc.robot.address} reports an "
                    f"{reported}, the scenario says {sc.robot.model!r}",
                )
            self._check_kinematics()
            self._arm_reflex()
            log.info("franka: connected to %s", sc.robot.address)
            if sc.sensor.source == "netft":
                self.sensor = NetFTReader(
                    sc.sensor.address,
                    sc.sensor.counts_per_force,
                    sc.sensor.counts_per_torque,
                    sc.sensor.timeout,
                )
                try:
                    self.sensor.start()
                except SensorError as exc:
                    raise ServiceError(f"franka: {exc}", who="sensor", kind="sensor") from exc
                log.info("franka: Net F/T streaming from %s", sc.sensor.address)
            self.truth = TruthLink(truth) if truth else None
        except BaseException as exc:
            # a robot, sensor or bench that is not there: say so in the summary the launcher
            # reads, and close the session, so the process ends at once
            self.failure = str(exc)
            self.note_cause(
                str(exc),
                "sensor" if isinstance(exc, ServiceError) and exc.who == "sensor" else "",
                "connect",
            )
            self.summary = {"failure": self.failure}
            self.save_record()
            self.close()
            raise

    def _check_kinematics(self) -> None:
        """The robot's own flange pose (O_T_EE F_T_EE^-1) against this model's at the same
        joint angles: the controller, planner and IK must use the arm the robot is."""
        s = self.robot.state
        O_T_F = np.asarray(s.O_T_EE.matrix) @ np.linalg.inv(np.asarray(s.F_T_EE.matrix))
        dp, angle = self.core.flange_mismatch(np.asarray(s.q), O_T_F)
        log.info("franka: the robot's flange pose and robot.model's differ by %.3f mm, %.3f deg",
                 dp * 1e3, angle)  # fmt: skip
        if dp > FLANGE_TOLERANCE_M or angle > FLANGE_TOLERANCE_DEG:
            raise ConfigError(
                "robot.model",
                f"the robot at {self.cfg.scenario.robot.address} puts its flange "
                f"{dp * 1e3:.1f} mm and {angle:.2f} deg from robot.model "
                f"{self.cfg.scenario.robot.model!r}'s (allowed {FLANGE_TOLERANCE_M * 1e3:g} mm, "
                f"{FLANGE_TOLERANCE_DEG:g} deg): another arm or description",
            )

    def _arm_reflex(self) -> None:
        """The condition of the real-time force reflex every motion carries: the arm's
        estimated external force, less its value at rest now, over ``reflex_limit_n``."""
        import franky  # noqa: PLC0415

        sc = self.cfg.scenario
        o = np.asarray(self.robot.state.O_F_ext_hat_K, dtype=float)[:3]
        self.reflex_limit_n = sc.robot.force_limit(sc.task.force) + REFLEX_MARGIN_N
        M = franky.Measure
        fx, fy, fz = M.FORCE_X - float(o[0]), M.FORCE_Y - float(o[1]), M.FORCE_Z - float(o[2])
        self._reflex_condition = fx * fx + fy * fy + fz * fz > self.reflex_limit_n**2
        self.reflexes = 0

    def _on_reflex(self, state: Any, *_: Any) -> None:
        # libfranka's real-time thread: a counter only, the node's loop names it
        self.reflexes += 1

    # ---------------------------------------------------------------------------------------
    def _readings(self, s: Any) -> list[np.ndarray] | None:
        """The Net F/T's records since the last state (None: the arm's own estimate)."""
        if self.sensor is not None:
            got = [w for _, w in self.sensor.take()]
            if (
                not got
                and time.monotonic() - self.sensor.last_rx > self.cfg.scenario.sensor.timeout
            ):
                self._stop_arm(
                    f"franka: the Net F/T at {self.sensor.address} sent nothing for "
                    f"{self.cfg.scenario.sensor.timeout:g} s (sensor.timeout)",
                    who="sensor",
                    kind="sensor",
                )
            return got
        return None

    def publish(self, s: Any, stale: bool) -> None:
        robot_ms = int(s.time.to_msec())
        state = self.core.state(
            robot_ms,
            np.asarray(s.q),
            np.asarray(s.dq),
            self._readings(s),
            stale=stale,
            late_commands=self.late_commands,
            robot_mode=_mode_name(s),
            robot_errors=_errors_text(s),
            o_f_ext=None if self.sensor is not None else np.asarray(s.O_F_ext_hat_K),
        )
        payload = state.encode()
        if self.record is not None:
            self.record.append(payload)
        self.pub_state.put(payload)
        if self.truth is not None:
            t = self.truth.at(robot_ms)
            if t is not None:
                tp = replace(t, tick=state.tick, stamp=state.stamp).encode()
                if self.record is not None:
                    self.record.append(tp)
                self.pub_truth.put(tp)
        self.last_tick = state.tick

    def _move(self, dq: np.ndarray) -> None:
        import franky  # noqa: PLC0415

        ms = max(1, int(round(self.cfg.scenario.robot.command_timeout * 1e3)))
        motion = franky.JointVelocityMotion(dq, duration=franky.Duration(ms))
        if np.any(dq):  # every motion but a stop carries the reflex
            stop = franky.JointVelocityMotion(np.zeros(7), duration=franky.Duration(ms))
            reaction = franky.JointVelocityReaction(self._reflex_condition, stop)
            reaction.register_callback(self._on_reflex)
            motion.add_reaction(reaction)
        try:
            self.robot.move(motion, asynchronous=True)
        except Exception as exc:  # noqa: BLE001 - libfranka's ControlException & co.
            self._fail(f"franka: the motion was refused: {type(exc).__name__}: {exc}", "libfranka")
        self.motions += 1

    def _fail(self, reason: str, kind: str, who: str = "") -> None:
        self.failure = reason
        self.note_cause(reason, who, kind)
        log.error("%s", reason)
        raise ServiceError(reason, who=who, kind=kind)

    def _stop_arm(self, reason: str, who: str = "", kind: str = "") -> None:
        """Zero velocity within the arm's limits (the real-time thread decelerates), then
        end the run naming why."""
        try:
            self._move(np.zeros(7))
            self.robot.join_motion(timeout=1.0)  # at rest before the process lets go of it
        except Exception:  # noqa: BLE001 - refused or errored: libfranka stops the arm itself
            pass
        self._fail(reason, kind, who)

    def _check_robot(self) -> None:
        try:
            has = bool(self.robot.has_errors)
        except Exception:  # noqa: BLE001
            has = False
        if has:
            s = self.robot.state
            self._fail(
                f"franka: libfranka error: {s.current_errors} (last motion: "
                f"{s.last_motion_errors})",
                "libfranka",
            )

    def run(self) -> int:
        sc = self.cfg.scenario
        period = sc.run.control_ticks * sc.run.dt
        timeout = sc.robot.command_timeout
        t_start = time.monotonic()
        cmd_wall = -np.inf
        newest = -1
        awaiting = 0
        got_awaited = False
        self._loop_t0 = t_start
        try:
            s = self.robot.state
            self.publish(s, False)
            next_t = time.monotonic() + period
            while not self.stop_event.is_set():
                wait_until(next_t)
                next_t += period
                now = time.monotonic()
                if now - t_start > self.max_time:
                    self._stop_arm(
                        f"run.max_time ({self.max_time:g} s) reached before the trace was done",
                        kind="time_limit",
                    )
                if self.peer_lost and not self.trace_over:
                    self._stop_arm(
                        f"robot: the {self.peer_lost}'s session closed (its liveliness"
                        " token went): arm stopped",
                        who=self.peer_lost,
                        kind="peer_lost",
                    )
                fresh = None
                for _, cmd in self.inbox.take():
                    if cmd.tick == awaiting:
                        got_awaited = True
                    if cmd.tick > newest:
                        newest, fresh = cmd.tick, cmd
                if self.reflexes:
                    self._stop_arm(
                        "robot: the arm's force reflex stopped the motion (its estimated "
                        f"external force over {self.reflex_limit_n:.1f} N: robot.max_force and "
                        f"{REFLEX_MARGIN_N:g} N for the estimate's offsets)",
                        kind="limit",
                    )
                if fresh is not None:
                    cmd_wall = now
                    self._move(self.core.clamp(fresh.dq))
                elif np.isfinite(cmd_wall) and not got_awaited and not self.trace_over:
                    self.late_commands += 1
                self._check_robot()
                s = self.robot.state
                stale = np.isfinite(cmd_wall) and now - cmd_wall > timeout
                self.publish(s, bool(stale))
                awaiting, got_awaited = self.core.tick, False
                if self.core.fault:
                    self._stop_arm(f"robot: {self.core.fault}", kind="limit")
                if time.monotonic() > next_t + 10 * period:
                    next_t = time.monotonic() + period
            return 0
        finally:
            self.summary = {
                "ticks": self.core.tick,
                "loop_wall_s": time.monotonic() - t_start,
                "late_commands": self.late_commands,
                "motions": self.motions,
                "clamped": self.core.clamped_count,
                "held_samples": self.core.held_samples,
                "dropped_samples": self.core.dropped_samples,
                "sensor_lost": self.sensor.lost if self.sensor else 0,
                "reflexes": getattr(self, "reflexes", 0),
                "failure": self.failure,
            }

    def close(self) -> None:  # type: ignore[override]
        for part in (self.sensor, self.truth):
            if part is not None:
                try:
                    part.stop() if isinstance(part, NetFTReader) else part.close()
                except Exception:  # noqa: BLE001
                    pass
        super().close()


def main(cfg: NodeConfig) -> int:
    return serve(FrankaNode(cfg))
