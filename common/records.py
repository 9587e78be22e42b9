"""A run folder's records: what each service published, read back.

Each service keeps the per-tick messages it published and writes them to
``<run>/records/<service>.msgpack`` when it stops (``<service>.msgpack.part`` while it runs);
the recording, the export and the replay read them here, so none of them depends on
another's code.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

import msgpack

from common.errors import MessageError
from common.messages import TERMINAL_PHASES, ControllerStatus, Estimate, GroundTruth
from common.runfolder import Samples

# MCAP topic -> message type of the packed forcetrace messages
PACKED = {
    "/forcetrace/robot_state": "RobotState",
    "/forcetrace/controller_status": "ControllerStatus",
    "/forcetrace/truth": "GroundTruth",
    "/forcetrace/estimate": "Estimate",
}


def read_record(path: Path) -> list[bytes]:
    """A service's record: the file it wrote at exit, else what it flushed while running
    (``<name>.part``: a stream of lists, cut short if the service was killed)."""
    if not path.is_file():
        part = path.with_name(path.name + ".part")
        if not part.is_file():
            return []
        out: list[bytes] = []
        unpacker = msgpack.Unpacker(raw=False)
        unpacker.feed(part.read_bytes())
        try:
            for chunk in unpacker:
                out += [p for p in chunk if isinstance(p, bytes)]
        except Exception:  # a chunk cut by the kill
            pass
        return out
    try:
        data = msgpack.unpackb(path.read_bytes())
    except Exception:
        return []
    return [p for p in data if isinstance(p, bytes)]


def by_tick(payloads: list[bytes], cls: type, raw: bool = False) -> dict:
    """The first message of each tick among ``payloads`` that decodes as ``cls`` (a record
    mixes types; the others are skipped); ``raw``: its payload bytes instead."""
    out: dict = {}
    for p in payloads:
        try:
            m = cls.decode(p)
        except MessageError:
            continue
        out.setdefault(m.tick, p if raw else m)
    return out


def assemble_samples(records: Path, robot: str = "robot_sim") -> Samples:
    """Rows for ticks present in truth, estimate and status, up to the first ``done``
    (``robot``: the service in the robot's place, whose record carries the truth)."""
    truth = by_tick(read_record(records / f"{robot}.msgpack"), GroundTruth)
    est = by_tick(read_record(records / "estimator.msgpack"), Estimate)
    status = by_tick(read_record(records / "controller.msgpack"), ControllerStatus)
    samples = Samples()
    for k in sorted(set(truth) & set(est) & set(status)):
        samples.add(truth[k], est[k], status[k])
        if status[k].phase in TERMINAL_PHASES:
            break
    return samples


def write_record(
    records: str | os.PathLike[str], service: str, payloads: list[bytes],
    summary: dict[str, Any] | None = None,
) -> None:  # fmt: skip
    """Write a service's record (``<service>.msgpack``, atomically; the running flush
    ``.part`` removed) and its summary (``<service>.json``): the one format every run
    folder has, distributed or in-process."""
    os.makedirs(records, exist_ok=True)
    path = os.path.join(records, f"{service}.msgpack")
    with open(path + ".tmp", "wb") as fh:
        fh.write(msgpack.packb(payloads, use_bin_type=True))
    os.replace(path + ".tmp", path)
    with contextlib.suppress(OSError):
        os.remove(path + ".part")
    if summary is not None:
        with open(os.path.join(records, f"{service}.json"), "w") as fh:
            json.dump(summary, fh)
