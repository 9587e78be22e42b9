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
    def load(cls, source: str | Path) -> Recording:
        """A run folder, or an MCAP file written by ``forcetrace export``."""
        p = Path(source)
        if p.is_file() and p.suffix == ".mcap":
            return cls.from_mcap(p)
        return cls.from_run(p)

    @classmethod
    def from_mcap(cls, file: str | Path) -> Recording:
        """The ``/forcetrace/*`` topics of an exported MCAP (forcetrace's messages as sent).
        A log with only JointState and WrenchStamped is refused: the estimator also needs the
        controller's status every tick (its tare offset, commanded contact velocity, phase)."""
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        from services.export import PACKED

        kinds = {"RobotState": RobotState, "ControllerStatus": ControllerStatus,
                 "GroundTruth": GroundTruth, "Estimate": Estimate}  # fmt: skip
        got: dict[str, list[bytes]] = {t: [] for t in PACKED}
        try:
            with open(file, "rb") as fh:
                reader = make_reader(fh, decoder_factories=[DecoderFactory()])
                for _s, channel, _m, msg in reader.iter_decoded_messages(topics=list(PACKED)):
                    got[channel.topic].append(bytes(msg.data))
        except Exception as exc:  # not an MCAP, or a broken one
            raise ConfigError("recording", f"{file}: not a readable MCAP file ({exc})") from None
        if not got["/forcetrace/robot_state"] or not got["/forcetrace/controller_status"]:
            raise ConfigError(
                "recording",
                f"{file} has no /forcetrace/robot_state and /forcetrace/controller_status "
                "topics (written by forcetrace export): a log of JointState and WrenchStamped "
                "alone lacks the controller status the estimator needs every tick",
            )
        by = {t: _by_tick(got[t], kinds[PACKED[t]]) for t in PACKED}
        return cls(
            states=by["/forcetrace/robot_state"], statuses=by["/forcetrace/controller_status"],
            truth=by["/forcetrace/truth"], estimates=by["/forcetrace/estimate"],
        )  # fmt: skip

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
