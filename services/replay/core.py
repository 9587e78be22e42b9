"""Pure core of the replay service: a recorded stream of robot states, the controller
statuses and the ground truth that came with them, read from a run folder's records."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.config import Scenario
from common.errors import ConfigError
from common.messages import ControllerStatus, Estimate, GroundTruth, Message, RobotState


def _by_tick(payloads: list[bytes], cls: type[Message]) -> dict[int, bytes]:
    """The first payload of each tick that decodes as ``cls`` (raw bytes: replayed as is)."""
    from common.records import by_tick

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

    def answered_ticks(self) -> list[int]:
        """The states a lockstep replay plays: each whose previous state the controller
        answered (its status recorded); robot_sim may have sent a period or two more, whose
        status the estimator would wait for for ever."""
        out: list[int] = []
        prev = -1
        for k in self.ticks:
            if prev >= 0 and prev not in self.statuses:
                break
            out.append(k)
            prev = k
        return out

    @classmethod
    def load(
        cls, source: str | Path, scenario: Scenario | None = None, joint_topic: str = "",
        wrench_topic: str = "",
    ) -> Recording:  # fmt: skip
        """A run folder, or an MCAP file (``forcetrace export``'s, or another tool's log of
        JointState + WrenchStamped with ``scenario``)."""
        from services.replay.foreign import is_rosbag2

        p = Path(source)
        if (p.is_file() and p.suffix == ".mcap") or is_rosbag2(p):
            return cls.from_mcap(p, scenario, joint_topic, wrench_topic)
        return cls.from_run(p)

    @staticmethod
    def is_foreign(file: str | Path) -> bool:
        """Whether an MCAP lacks forcetrace's own topics (another tool's log; a rosbag2
        folder always is)."""
        from mcap.reader import make_reader

        from common.records import PACKED
        from services.replay.foreign import is_rosbag2

        if is_rosbag2(file):
            return True
        try:
            with open(file, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception:
            return False  # refused, named, by from_mcap
        topics = {ch.topic for ch in summary.channels.values()} if summary else set()
        return not {"/forcetrace/robot_state", "/forcetrace/controller_status"} <= topics & set(
            PACKED
        )

    @classmethod
    def from_mcap(
        cls, file: str | Path, scenario: Scenario | None = None, joint_topic: str = "",
        wrench_topic: str = "",
    ) -> Recording:  # fmt: skip
        """The ``/forcetrace/*`` topics of an exported MCAP (forcetrace's messages as sent).
        A log with only JointState and WrenchStamped (an MCAP, or a rosbag2 folder of either
        storage) needs ``scenario`` (the probe and the
        nominal part): the controller status the estimator needs every tick is then derived
        from the log (:mod:`services.replay.foreign`); without it, it is refused."""
        if cls.is_foreign(file) and scenario is not None:
            from services.replay.foreign import derive, read_streams

            states, statuses = derive(
                scenario, read_streams(Path(file), joint_topic or None, wrench_topic or None)
            )
            return cls(
                states={s.tick: s.encode() for s in states},
                statuses={s.tick: s.encode() for s in statuses},
            )
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        from common.records import PACKED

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
                "topics (written by forcetrace export); a log of JointState and WrenchStamped "
                "alone lacks the controller status the estimator needs every tick: give "
                "--scenario (the probe and the nominal part) to derive it from the log",
            )
        by = {t: _by_tick(got[t], kinds[PACKED[t]]) for t in PACKED}
        return cls(
            states=by["/forcetrace/robot_state"], statuses=by["/forcetrace/controller_status"],
            truth=by["/forcetrace/truth"], estimates=by["/forcetrace/estimate"],
        )  # fmt: skip

    @classmethod
    def from_run(cls, folder: str | Path) -> Recording:
        from common.records import read_record

        rec = Path(folder) / "records"
        if not rec.is_dir():
            raise ConfigError("recording", f"{folder}: no records/ (not a run folder)")
        sim = read_record(rec / "robot_sim.msgpack")
        states = _by_tick(sim, RobotState)
        if not states:
            raise ConfigError(
                "recording",
                f"{rec / 'robot_sim.msgpack'}: no robot states recorded (a run folder "
                "written before runs recorded their states)",
            )
        return cls(
            states=states,
            statuses=_by_tick(read_record(rec / "controller.msgpack"), ControllerStatus),
            truth=_by_tick(sim, GroundTruth),
            estimates=_by_tick(read_record(rec / "estimator.msgpack"), Estimate),
        )
