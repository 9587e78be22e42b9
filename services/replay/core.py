"""Pure core of the replay service: a recorded stream of robot states, the controller
statuses and the ground truth that came with them, read from a run folder's records."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.errors import ConfigError
from common.messages import ControllerStatus, Estimate, GroundTruth, Message, RobotState


def _by_tick(payloads: list[bytes], cls: type[Message]) -> dict[int, bytes]:
    """The first payload of each tick that decodes as ``cls`` (raw bytes: replayed as is)."""
    from services.launcher import by_tick

    return by_tick(payloads, cls, raw=True)


@dataclass
class Recording:
    """Per tick, the payloads as they were published: states (robot_sim), statuses
    (controller), truth (robot_sim; evaluation only) and the estimator's own output."""

    states: dict[int, bytes]
    statuses: dict[int, bytes] = field(default_factory=dict)
    truth: dict[int, bytes] = field(default_factory=dict)
    estimates: dict[int, bytes] = field(default_factory=dict)

    @property
    def ticks(self) -> list[int]:
        return sorted(self.states)

    @classmethod
    def from_run(cls, folder: str | Path) -> Recording:
        from services.launcher import read_record

        rec = Path(folder) / "records"
        if not rec.is_dir():
            raise ConfigError("recording", f"{folder}: no records/ (not a distributed run folder)")
        sim = read_record(rec / "robot_sim.msgpack")
        states = _by_tick(sim, RobotState)
        if not states:
            raise ConfigError(
                "recording",
                f"{rec / 'robot_sim.msgpack'}: no robot states recorded (a run made before "
                "robot_sim recorded its states, or an in-process run)",
            )
        return cls(
            states=states,
            statuses=_by_tick(read_record(rec / "controller.msgpack"), ControllerStatus),
            truth=_by_tick(sim, GroundTruth),
            estimates=_by_tick(read_record(rec / "estimator.msgpack"), Estimate),
        )
