"""Zenoh CLI flags, port choice and the processes' CPUs (no sessions opened here)."""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

import pytest

from common.transport import (
    DEFAULT_LISTEN,
    _ephemeral_range,
    add_zenoh_args,
    free_port,
    free_ports,
)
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


def test_a_port_given_out_and_not_bound_yet_is_never_drawn_again() -> None:
    """The launcher chooses a port per service before any of them binds: the check by
    binding cannot see those, so they are excluded by number (two services given one port
    collide: "Address already in use" in one of them)."""
    keep = free_port()
    others = [p for p in range(10000, 32768) if p != keep]
    assert free_port(exclude=others) == keep  # the one left
    assert len(set(free_ports(30))) == 30


def test_lockstep_pins_robot_sim_beside_the_controller_and_the_estimator_apart() -> None:
    """In lockstep robot_sim and the controller wait for each other: on 2-3 CPUs they share
    one and the estimator (with the planner and the dashboard) gets the rest; in real time
    the controller keeps a CPU of its own; with 4 CPUs robot_sim gets one in both modes."""
    from common.node import affinity_cpus, shares_cpu
    from forcetrace.launcher import default_affinity

    two = default_affinity({0, 1}, mode="lockstep")
    assert affinity_cpus(two, "controller") == affinity_cpus(two, "robot_sim") == {1}
    assert affinity_cpus(two, "estimator") == affinity_cpus(two, "dashboard") == {0}
    real = default_affinity({0, 1}, mode="realtime")
    assert affinity_cpus(real, "controller") == {1}
    assert affinity_cpus(real, "robot_sim") == affinity_cpus(real, "estimator") == {0}
    assert shares_cpu("robot_sim", "controller", two)
    assert not shares_cpu("robot_sim", "controller", real)
    assert not shares_cpu("robot_sim", "controller", "")  # not pinned: nothing shared
    for mode in ("lockstep", "realtime"):
        four = default_affinity({0, 1, 2, 3}, mode=mode)
        assert affinity_cpus(four, "controller") == {3}
        assert affinity_cpus(four, "robot_sim") == {2}
        assert affinity_cpus(four, "estimator") == {0, 1}
    assert default_affinity({0}, mode="lockstep") == ""


def test_a_receiver_polls_only_in_lockstep_and_never_for_a_sender_on_its_own_cpu(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A poll on the CPU the sender needs would delay the very message it waits for."""
    from common.config import load_scenario
    from common.node import spin_wait

    lock = load_scenario("plate_line")
    wait = lock.run.spin_wait
    assert wait > 0
    monkeypatch.setenv("FORCETRACE_AFFINITY", "controller:1,robot_sim:0,estimator:0")
    assert spin_wait(lock, "robot_sim", "controller") == wait
    assert spin_wait(lock, "controller", "robot_sim") == wait
    monkeypatch.setenv("FORCETRACE_AFFINITY", "controller:1,robot_sim:1,estimator:0")
    assert spin_wait(lock, "robot_sim", "controller") == 0.0
    assert spin_wait(lock, "controller", "robot_sim") == 0.0
    assert spin_wait(lock, "controller", None) == wait
    real = load_scenario("plate_line", overrides=["mode=realtime"])
    monkeypatch.setenv("FORCETRACE_AFFINITY", "")
    assert spin_wait(real, "robot_sim", "controller") == 0.0


def test_telemetry_goes_out_five_small_samples_a_put_never_a_large_put() -> None:
    from common.errors import MessageError
    from common.keys import TELEMETRY_BATCH, TELEMETRY_MAX_BYTES, unpack_telemetry
    from common.node import TelemetryPublisher

    class Pub:
        def __init__(self) -> None:
            self.puts: list[bytes] = []

        def put(self, data: bytes) -> None:
            self.puts.append(data)

    pub = Pub()
    tele = TelemetryPublisher(pub, every=20)  # type: ignore[arg-type]
    for tick in range(0, 20 * (2 * TELEMETRY_BATCH + 2), 5):  # a state every 5 servo ticks
        tele(tick, f"s{tick}".encode())
    assert len(pub.puts) == 2 and len(tele.held) == 2  # two full batches; two held
    assert unpack_telemetry(pub.puts[0]) == [f"s{20 * i}".encode() for i in range(5)]
    tele.flush()
    tele.flush()  # nothing held: no empty put
    assert [len(unpack_telemetry(p)) for p in pub.puts] == [5, 5, 2]
    # samples of 1.7 kB (a state at 200 Hz): one a put, never over the cap
    big = TelemetryPublisher(pub := Pub(), every=20)  # type: ignore[arg-type]
    for tick in range(0, 200, 20):
        big(tick, bytes(1700))
    big.flush()
    assert len(pub.puts) == 10 and max(map(len, pub.puts)) <= TELEMETRY_MAX_BYTES
    for bad in (b"\xc1", b"\x91\x01"):  # not msgpack; a list of an int
        with pytest.raises(MessageError, match="telemetry"):
            unpack_telemetry(bad)


def test_one_lockstep_run_at_a_time_gets_the_real_time_priority(tmp_path: Path) -> None:
    import os

    from forcetrace.launcher import lockstep_priority

    lock = tmp_path / "priority.lock"
    first, fd = lockstep_priority(lock)
    assert first == "auto" and fd is not None
    assert lockstep_priority(lock) == ("none", None)  # another run meanwhile: the normal one
    os.close(fd)  # the first run ended
    again, fd2 = lockstep_priority(lock)
    assert again == "auto" and fd2 is not None
    os.close(fd2)
    assert lockstep_priority(tmp_path / "no" / "such" / "dir") == ("none", None)
