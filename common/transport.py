"""Zenoh session helpers shared by every service: CLI flags and session opening.

Flags follow zenoh-python's examples: ``--mode``, ``--connect``, ``--listen``, ``--config``,
plus ``--namespace`` and ``--no-multicast-scouting``. Default: peer mode listening on
loopback only, multicast scouting off, so a demo never exposes the robot to the network.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import socket
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import zenoh

from common.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:0"
_EPHEMERAL_RANGE_FILE = "/proc/sys/net/ipv4/ip_local_port_range"
_FIXED_PORTS = (10000, 32767)  # below Linux's default ephemeral range (32768-60999)


def _ephemeral_range() -> tuple[int, int]:
    try:
        with open(_EPHEMERAL_RANGE_FILE) as fh:
            lo, hi = (int(v) for v in fh.read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_port(host: str = "127.0.0.1", exclude: Iterable[int] = ()) -> int:
    """A TCP port that is free now and that the kernel will not hand out by itself.

    A port chosen for a process that binds it seconds later (a service listening on the
    endpoint the launcher gave it) must lie outside the ephemeral range: otherwise the kernel
    may give the same number meanwhile to any ``bind(port 0)`` (another process listening on
    ``tcp/127.0.0.1:0``) or to the source port of an outgoing connection, and the service's
    listen fails or its peers reach the wrong process. Ports are drawn at random from
    10000-32767 minus the ephemeral range and checked by binding them. ``exclude``: ports
    already given out and not bound yet (a launcher choosing one for each of its services:
    the check by binding cannot see them, and two services given one port collide).
    """
    e_lo, e_hi = _ephemeral_range()
    taken = set(exclude)
    candidates = [
        p
        for p in range(_FIXED_PORTS[0], _FIXED_PORTS[1] + 1)
        if not e_lo <= p <= e_hi and p not in taken
    ]
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.choice(candidates) if candidates else 0
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise OSError(f"no free TCP port on {host} in {_FIXED_PORTS} outside {e_lo}-{e_hi}")


def free_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` ports as :func:`free_port` draws them, no two the same (none is bound until
    the processes they are for start)."""
    ports: list[int] = []
    for _ in range(count):
        ports.append(free_port(host, exclude=ports))
    return ports


@dataclass(frozen=True)
class ZenohArgs:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    config: str | None = None
    multicast_scouting: bool = False
    lowlatency: bool = True
    extra: dict[str, str] = field(default_factory=dict)
    auth: str | None = None  # secrets directory (common.security); None: no authentication
    role: str | None = None  # the identity to authenticate as (default: the service's name)
    namespace: str | None = None  # the run's namespace: the ACL's keys
    insecure: bool = False  # explicitly without authentication (a CLI without --auth)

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
        if self.auth:
            out += ["--auth", self.auth]
        if self.role:
            out += ["--role", self.role]
        if self.insecure:
            out += ["--insecure"]
        return out

    def secured(self, role: str, namespace: str) -> ZenohArgs:
        """These settings for a process of ``role`` under ``namespace`` (an explicit
        ``--role`` wins)."""
        return replace(self, role=self.role or role, namespace=namespace)


def add_zenoh_args(parser: argparse.ArgumentParser, auto_mode: bool = False) -> None:
    """``auto_mode``: without ``--mode``, a process given ``--connect`` is a client of that
    router (the dashboard: it joins through a router, never becomes part of the loop's peer
    mesh), else a peer."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--mode", choices=["peer", "client", "router"], default=None if auto_mode else "peer",
        help="zenoh mode" + (" (default: client with --connect, else peer)" if auto_mode else ""),
    )  # fmt: skip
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
    g.add_argument(
        "--auth", default=os.environ.get("FORCETRACE_AUTH"), metavar="DIR",
        help="credentials directory made by 'forcetrace secrets DIR' (env FORCETRACE_AUTH)",
    )  # fmt: skip
    g.add_argument("--role", default=None, help="identity to authenticate as (default: own)")
    g.add_argument(
        "--insecure", action="store_true",
        help="no authentication: anyone who reaches an endpoint may publish anything",
    )  # fmt: skip


def zenoh_args_from(ns: argparse.Namespace) -> ZenohArgs:
    mode = ns.mode or ("client" if ns.connect else "peer")
    if mode == "client":
        listen = tuple(ns.listen or ())  # a client listens only where asked to
    else:
        listen = tuple(ns.listen) if ns.listen is not None else (DEFAULT_LISTEN,)
    return ZenohArgs(
        mode=mode,
        connect=tuple(ns.connect),
        listen=listen,
        config=ns.config,
        multicast_scouting=ns.multicast_scouting,
        auth=getattr(ns, "auth", None),
        role=getattr(ns, "role", None),
        insecure=getattr(ns, "insecure", False),
    )


def require_auth(args: ZenohArgs, what: str) -> None:
    """A process started from its CLI authenticates unless told ``--insecure``."""
    if not args.auth and not args.insecure:
        raise ConfigError(
            "auth",
            f"{what} needs credentials: --auth DIR (make them with 'forcetrace secrets DIR', "
            "or use the DIR a 'forcetrace run --auth DIR' was given), or --insecure to join "
            "a run without authentication",
        )


def make_config(args: ZenohArgs) -> zenoh.Config:
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(args.connect)))
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(args.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(args.multicast_scouting))
    if args.auth:
        from common.security import Secrets

        if not args.role or not args.namespace:
            raise ConfigError("auth", "an authenticated session needs its role and namespace")
        for path, value in (
            Secrets.load(args.auth).zenoh_settings(args.role, args.namespace).items()
        ):
            conf.insert_json5(path, json.dumps(value))
    if args.lowlatency:
        # One message per network write, no priority queues: lower latency per 1 kHz hop.
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


def open_session(args: ZenohArgs) -> zenoh.Session:
    # (ZENOH_RUNTIME with one rx thread measured +1-23 % lockstep speed, but with it the
    # planner's path queryable stopped answering in some runs of the test suite: not used)
    log.debug("opening zenoh session: %s", args)
    return zenoh.open(make_config(args))
