"""Zenoh session helpers shared by every service: CLI flags and session opening.

Flags follow zenoh-python's examples: ``--mode``, ``--connect``, ``--listen``, ``--config``,
plus ``--namespace`` and ``--no-multicast-scouting``. Default: peer mode listening on
loopback only, multicast scouting off, so a demo never exposes the robot to the network.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:0"


@dataclass(frozen=True)
class ZenohArgs:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    config: str | None = None
    multicast_scouting: bool = False
    lowlatency: bool = True
    extra: dict[str, str] = field(default_factory=dict)

    def to_cli(self) -> list[str]:
        """The flags that reproduce these settings in a child process."""
        out = ["--mode", self.mode]
        for e in self.connect:
            out += ["--connect", e]
        for e in self.listen:
            out += ["--listen", e]
        if self.config:
            out += ["--config", self.config]
        if self.multicast_scouting:
            out += ["--multicast-scouting"]
        return out


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["peer", "client", "router"], default="peer")
    g.add_argument(
        "-e", "--connect", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.2:7447 (repeatable)",
    )  # fmt: skip
    g.add_argument(
        "-l", "--listen", action="append", default=None, metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN}: loopback only)",
    )  # fmt: skip
    g.add_argument("-c", "--config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    g.add_argument(
        "--multicast-scouting", action="store_true",
        help="enable multicast scouting (off by default)",
    )  # fmt: skip


def zenoh_args_from(ns: argparse.Namespace) -> ZenohArgs:
    listen = tuple(ns.listen) if ns.listen is not None else (DEFAULT_LISTEN,)
    return ZenohArgs(
        mode=ns.mode,
        connect=tuple(ns.connect),
        listen=listen,
        config=ns.config,
        multicast_scouting=ns.multicast_scouting,
    )


def make_config(args: ZenohArgs) -> zenoh.Config:
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(args.connect)))
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(args.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(args.multicast_scouting))
    if args.lowlatency:
        # One message per network write, no priority queues: lower latency per 1 kHz hop.
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


def open_session(args: ZenohArgs) -> zenoh.Session:
    log.debug("opening zenoh session: %s", args)
    return zenoh.open(make_config(args))


class Latest:
    """A subscriber keeping only the newest payload (real-time mode: latest command wins)."""

    def __init__(
        self, session: zenoh.Session, key: str, on_new: Callable[[], None] | None = None
    ) -> None:
        self._lock = threading.Lock()
        self._payload: bytes | None = None
        self._count = 0
        self._on_new = on_new
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self._payload = data
            self._count += 1
        if self._on_new:
            self._on_new()

    def take(self) -> tuple[bytes | None, int]:
        with self._lock:
            data, self._payload = self._payload, None
            return data, self._count

    def undeclare(self) -> None:
        self._sub.undeclare()
