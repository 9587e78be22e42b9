"""Zenoh CLI flags and port choice (no sessions opened here)."""

from __future__ import annotations

import argparse
import socket

from common.transport import DEFAULT_LISTEN, _ephemeral_range, add_zenoh_args, free_port
from common.transport import zenoh_args_from as parse


def _args(argv: list[str], auto_mode: bool = False):  # type: ignore[no-untyped-def]
    p = argparse.ArgumentParser()
    add_zenoh_args(p, auto_mode=auto_mode)
    return parse(p.parse_args(argv))


def test_services_default_to_a_loopback_peer() -> None:
    z = _args([])
    assert z.mode == "peer" and z.listen == (DEFAULT_LISTEN,) and not z.multicast_scouting
    z = _args(["--connect", "tcp/10.0.0.2:7447"])
    assert z.mode == "peer" and z.connect == ("tcp/10.0.0.2:7447",)


def test_auto_mode_joins_a_router_as_client_when_given_connect() -> None:
    z = _args(["--connect", "tcp/127.0.0.1:7447"], auto_mode=True)
    assert z.mode == "client" and z.listen == ()  # a client listens nowhere unless asked
    assert _args([], auto_mode=True).mode == "peer"
    z = _args(["--connect", "tcp/127.0.0.1:7447", "--mode", "peer"], auto_mode=True)
    assert z.mode == "peer" and z.listen == (DEFAULT_LISTEN,)
    assert _args(["--mode", "client", "--listen", "tcp/127.0.0.1:0"]).listen == ("tcp/127.0.0.1:0",)


def test_child_flags_round_trip() -> None:
    z = _args(["--mode", "client", "--connect", "tcp/127.0.0.1:7000"])
    assert _args(z.to_cli()) == z


def test_free_ports_lie_outside_the_ephemeral_range_and_are_bindable() -> None:
    lo, hi = _ephemeral_range()
    ports = {free_port() for _ in range(50)}
    assert len(ports) > 40  # drawn at random, not one fixed number
    for port in ports:
        assert not lo <= port <= hi and 10000 <= port <= 32767
    with socket.socket() as s:
        s.bind(("127.0.0.1", ports.pop()))
