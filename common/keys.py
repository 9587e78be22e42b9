"""Every Zenoh key expression of forcetrace, in one place, under a configurable namespace.

Default namespace: ``forcetrace/<robot name>``. See docs/architecture.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack

from common.errors import ConfigError, MessageError

DEFAULT_PREFIX = "forcetrace"
TELEMETRY_EVERY = 20  # ticks: 50 Hz telemetry for dashboards, so they never load the loop
# telemetry samples per put: a msgpack list of that many payloads every 100 ticks, so a
# dashboard costs the loop's processes one delivery a topic every 0.1 s of sim time
TELEMETRY_BATCH = 5
TELEMETRY_MAX_BYTES = 2500  # and no put over this (common.node.TelemetryPublisher: why)


def default_namespace(robot_name: str) -> str:
    return f"{DEFAULT_PREFIX}/{robot_name}"


@dataclass(frozen=True)
class Keys:
    """Key expressions under ``namespace``."""

    namespace: str

    def __post_init__(self) -> None:
        ns = self.namespace
        bad = not ns or ns.startswith("/") or ns.endswith("/") or any(c in ns for c in "*$?#")
        if bad or "//" in ns:
            raise ConfigError(
                "namespace", f"must be a plain key expression like 'forcetrace/panda', got {ns!r}"
            )

    def _k(self, suffix: str) -> str:
        return f"{self.namespace}/{suffix}"

    # robot interface (robot_sim, or a driver for a real arm)
    @property
    def robot_state(self) -> str:
        return self._k("robot/state")

    @property
    def robot_command(self) -> str:
        return self._k("robot/command")

    # evaluation only: never read by estimator or controller
    @property
    def sim_truth(self) -> str:
        return self._k("sim/truth")

    @property
    def estimate(self) -> str:
        return self._k("estimator/estimate")

    @property
    def controller_status(self) -> str:
        return self._k("controller/status")

    @property
    def phase(self) -> str:
        return self._k("controller/phase")

    @property
    def path(self) -> str:
        """Published once and served by a queryable (late joiners ``get`` it)."""
        return self._k("planner/path")

    @property
    def run_control(self) -> str:
        return self._k("run/control")

    def telemetry(self, topic: str) -> str:
        """Decimated copies (every TELEMETRY_EVERY ticks) of a per-tick topic, for dashboards,
        TELEMETRY_BATCH to a put (``pack_telemetry``)."""
        return self._k(f"telemetry/{topic}")

    @property
    def telemetry_all(self) -> str:
        return self._k("telemetry/*")

    def heartbeat(self, service: str) -> str:
        return self._k(f"heartbeat/{service}")

    @property
    def heartbeat_all(self) -> str:
        return self._k("heartbeat/*")

    def alive(self, service: str) -> str:
        """Liveliness token of a service."""
        return self._k(f"alive/{service}")

    @property
    def alive_all(self) -> str:
        return self._k("alive/*")

    def table(self) -> list[tuple[str, str, str]]:
        """(key, message, meaning) rows, for the docs and ``forcetrace keys``."""
        return [
            (self.robot_state, "RobotState", "robot_sim -> all: q, dq, F/T wrench, tip pose"),
            (self.robot_command, "JointVelocityCommand", "controller -> robot_sim"),
            (self.sim_truth, "GroundTruth", "robot_sim -> recorder/dashboard only"),
            (self.estimate, "Estimate", "estimator -> controller"),
            (self.path, "PathMsg", "planner -> all: the timed trajectory (put once + queryable)"),
            (self.controller_status, "ControllerStatus", "controller -> estimator, recorder"),
            (self.phase, "PhaseChange", "controller -> launcher, dashboard (on change)"),
            (self.run_control, "RunControl", "launcher -> all"),
            (
                self.telemetry_all,
                "(as the source)",
                "every 20th tick of state, truth, estimate, status; 5 a put",
            ),
            (
                self.heartbeat_all,
                "msgpack {service, tick, stage, wants}",
                "each service, 4 Hz: last tick",
            ),
            (self.alive_all, "liveliness", "one token per running service"),
        ]


def pack_telemetry(payloads: list[bytes]) -> bytes:
    """A telemetry put: the payloads of several samples as one msgpack list."""
    return msgpack.packb(payloads, use_bin_type=True)


def unpack_telemetry(data: bytes) -> list[bytes]:
    """The payloads of a telemetry put (``MessageError`` if it is not a list of bytes)."""
    try:
        out = msgpack.unpackb(data, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError("telemetry", "<payload>", f"not valid msgpack ({exc})") from None
    if type(out) is not list or any(type(p) is not bytes for p in out):
        raise MessageError("telemetry", "<payload>", "must be a list of message payloads")
    return out
