"""In-process Zenoh tests: real sessions on explicit loopback endpoints, multicast off."""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from contextlib import contextmanager

import msgpack
import numpy as np
import pytest
import zenoh

from common.config import RunConfig, load_scenario
from common.errors import NodeStop
from common.keys import Keys
from common.messages import Estimate, JointVelocityCommand, RobotState, now_ns
from common.node import NodeConfig
from common.transport import ZenohArgs, free_port, open_session
from services.robot_sim.node import SimNode


def sessions(endpoint: str | None = None) -> tuple[zenoh.Session, zenoh.Session]:
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    server = open_session(ZenohArgs(listen=(endpoint,)))
    client = open_session(ZenohArgs(connect=(endpoint,), listen=("tcp/127.0.0.1:0",)))
    return server, client


def node_config(
    namespace: str, mode: str, max_time: float, spin: float = 0.0, max_late: int = 100_000,
    max_hold: float = 3600.0,
) -> NodeConfig:  # fmt: skip
    sc = load_scenario(
        "plate_line", [f"mode={mode}", f"robot.max_late={max_late}", f"robot.max_hold={max_hold}"]
    )
    # the node's mechanics tick by tick: one command and one state per servo tick
    run = RunConfig(max_time=max_time, lockstep_timeout=5.0, spin_wait=spin, control_rate=1000.0)
    sc = dataclasses.replace(sc, run=run)
    return NodeConfig(scenario=sc, zenoh=ZenohArgs(), namespace=namespace)


def command(tick: int, dq: np.ndarray) -> bytes:
    return JointVelocityCommand(tick=tick, stamp=tick * 1e-3, wall_ns=now_ns(), dq=dq).encode()


@contextmanager
def rig(
    namespace: str, mode: str, max_time: float, handler: object, spin: float = 0.0,
    max_late: int = 100_000, max_hold: float = 3600.0, endpoint: str | None = None,
):  # fmt: skip
    """A SimNode on its own session (listening on ``endpoint``) in a thread, and a client
    publishing commands and receiving states; everything undeclared and closed afterwards.
    What ``node.run`` raised is in ``node.raised``."""
    server, client = sessions(endpoint)
    keys = Keys(namespace)
    node = SimNode(node_config(namespace, mode, max_time, spin, max_late, max_hold), server)
    states = client.declare_subscriber(keys.robot_state, handler)
    pub = client.declare_publisher(keys.robot_command)
    time.sleep(0.3)  # let the subscriptions reach the other session
    node.raised = []

    def run() -> None:
        try:
            node.run()
        except Exception as exc:  # the test asserts on it
            node.raised.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield node, pub, states, thread
    finally:
        node.stop_event.set()
        states.undeclare()
        pub.undeclare()
        node.close()
        client.close()
        server.close()


@pytest.mark.parametrize("spin", [0.0, 0.002], ids=["block", "spin-then-block"])
def test_lockstep_1000_ticks_in_order(namespace: str, spin: float) -> None:
    dq = np.array([0.05, 0, 0, 0, 0, 0, 0])
    with rig(namespace, "lockstep", 1.0, zenoh.handlers.FifoChannel(4096), spin) as (
        node,
        pub,
        states,
        thread,
    ):
        received: list[int] = []
        deadline = time.monotonic() + 60
        while len(received) < 1001 and time.monotonic() < deadline:
            st = RobotState.decode(states.recv().payload.to_bytes())
            if received and st.tick == received[-1]:
                continue  # a re-send while we were slow
            received.append(st.tick)
            if st.tick < 1000:
                pub.put(command(st.tick, dq))
        thread.join(timeout=10)
        assert received == list(range(1001))
        assert node.core.tick == 1000
        assert node.core.data.qvel[0] == pytest.approx(0.05, rel=0.05)  # it really moved


def test_bad_command_dropped_and_counted_not_applied(namespace: str) -> None:
    with rig(namespace, "lockstep", 0.002, zenoh.handlers.FifoChannel(64)) as (
        node,
        pub,
        _,
        thread,
    ):
        pub.put(b"\x00garbage")
        raw = msgpack.unpackb(command(0, np.ones(7)))
        raw["_v"] = 7  # unknown schema version
        pub.put(msgpack.packb(raw))
        time.sleep(0.3)
        assert node.core.tick == 0  # nothing applied
        pub.put(command(0, np.zeros(7)))
        pub.put(command(1, np.zeros(7)))
        thread.join(timeout=10)
        assert not thread.is_alive()
        assert node.core.tick == 2
        assert node.dropped == 2


@pytest.mark.realtime
def test_realtime_stale_command_stops_the_arm(namespace: str) -> None:
    with rig(namespace, "realtime", 2.0, zenoh.handlers.RingChannel(8)) as (node, pub, _, thread):
        dq = np.array([0.3, 0, 0, 0, 0, 0, 0])
        t_end = time.monotonic() + 0.4
        seen = []
        while time.monotonic() < t_end:
            pub.put(command(node.core.tick, dq))
            time.sleep(0.002)
            seen.append(node.core.state())
        assert max(st.dq[0] for st in seen) > 0.2  # it moved on the commands
        assert any(not st.stale for st in seen)
        # >> 15 ms (robot.command_timeout) without commands: the arm stops within its
        # acceleration limits, and the joint servo settles
        time.sleep(0.6)
        st1 = node.core.state()
        time.sleep(0.1)
        st2 = node.core.state()
        assert st1.stale and st2.stale
        assert abs(st2.dq[0]) < 1e-3
        assert abs(st2.q[0] - st1.q[0]) < 1e-4  # it does not creep
        assert node.stale_events >= 1  # (a loaded machine may add a gap at the start)
        thread.join(timeout=5)


@pytest.mark.realtime
def test_realtime_late_commands_counted_and_a_burst_stops_the_run(namespace: str) -> None:
    """A command that misses its tick is counted and the previous one held; robot.max_late
    missed ticks in a row stop the arm and end the run, naming the limit; a command for a
    tick not simulated yet is refused and counted."""
    # max_late 100 ticks: a loaded 2-vCPU VM stalled this test's own sender for 30 ticks
    with rig(namespace, "realtime", 5.0, None, max_late=100) as (node, pub, _, thread):
        dq = np.array([0.2, 0, 0, 0, 0, 0, 0])
        t_end = time.monotonic() + 0.3
        ahead_sent = False
        while thread.is_alive() and (
            time.monotonic() < t_end or (not ahead_sent and time.monotonic() < t_end + 10)
        ):
            pub.put(command(node.core.tick, dq))  # answers the tick now running: in time
            if not ahead_sent and node.timing.arrays()["command_in"].any():  # link is up
                pub.put(command(node.core.tick + 500, dq))  # ahead of the simulator
                ahead_sent = True
            time.sleep(0.001)
        assert ahead_sent
        thread.join(timeout=5)  # no more commands: the burst ends the run
        assert not thread.is_alive()
        assert node.raised and "robot.max_late = 100" in str(node.raised[0])
        assert "max_late" in node.failure
        assert node.ahead_commands == 1
        assert node.late_commands >= 100
        st = node.core.state()
        assert st.stale and abs(st.dq_applied[0]) < 1e-9  # stopped, not holding 0.2 rad/s
        timing = node.timing.arrays()
        got = timing["command_in"] > 0
        assert got.sum() > 50  # the in-time commands (0.3 s of them) stamped on arrival
        lat = timing["command_in"][got] - timing["state_out"][got]
        assert np.all(lat > -1_000_000)  # an answer to tick k arrives after state(k) (1 ms slack)


@pytest.mark.realtime
def test_realtime_a_hold_longer_than_max_hold_ends_the_run(namespace: str) -> None:
    """No command at all for robot.max_hold: the arm is already stopped (stale-command stop
    after 15 ms); after max_hold the run ends, exit 1, naming the limit."""
    with rig(namespace, "realtime", 10.0, None, max_hold=0.2) as (node, pub, _, thread):
        dq = np.array([0.2, 0, 0, 0, 0, 0, 0])
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            pub.put(command(node.core.tick, dq))
            time.sleep(0.001)
        t_stop = time.monotonic()
        thread.join(timeout=5)
        assert not thread.is_alive()
        assert node.raised and "robot.max_hold = 0.2 s" in str(node.raised[0])
        assert time.monotonic() - t_stop < 2.0
        assert node.stale_events >= 1 and node.core.state().stale


def test_lockstep_a_lost_estimate_is_sent_again_while_the_loop_stands_still(
    namespace: str,
) -> None:
    """Estimate(0) goes out before anyone listens (lost, as when the link to a peer came up
    after tick 0, a stall CI once hit); State(1) then waits for Status(0), and the
    estimator's heartbeat re-sends Estimate(0) (the controller's wait for it would
    otherwise never end). Status(0) then brings Estimate(1), and only one of each."""
    from services.estimator.node import EstimatorNode
    from tests.test_estimator_core import state_with_force, status

    server, client = sessions()
    keys = Keys(namespace)
    node = EstimatorNode(node_config(namespace, "lockstep", 1.0), server)
    pub_state = client.declare_publisher(keys.robot_state)
    pub_status = client.declare_publisher(keys.controller_status)

    def run() -> None:
        with contextlib.suppress(NodeStop):
            node.run()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    estimates = None
    try:
        time.sleep(0.3)  # the subscriptions reach the other session
        f = np.array([0.0, 0.0, -2.0])
        pub_state.put(state_with_force(0, f).encode())
        deadline = time.monotonic() + 5
        while node.last_tick < 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert node.last_tick == 0  # Estimate(0) went out to nobody
        estimates = client.declare_subscriber(keys.estimate, zenoh.handlers.FifoChannel(64))
        time.sleep(0.3)
        t0 = time.monotonic()
        pub_state.put(state_with_force(1, f).encode())
        while (got := estimates.try_recv()) is None and time.monotonic() < t0 + 3:
            time.sleep(0.005)
        waited = time.monotonic() - t0
        assert got is not None, "Estimate(0) never came again: the loop would stall"
        first = Estimate.decode(got.payload.to_bytes())
        assert first.tick == 0 and node.last_tick == 0
        assert 0.05 < waited < 1.5  # one to two heartbeats (0.25 s)
        assert node.resent >= 1
        pub_status.put(status(0, np.zeros(3)).encode())
        deadline = time.monotonic() + 5
        while node.last_tick < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert node.last_tick == 1
        time.sleep(0.1)
        ticks = []
        while (s := estimates.try_recv()) is not None:
            ticks.append(Estimate.decode(s.payload.to_bytes()).tick)
        assert 1 in ticks and ticks.count(1) == 1
    finally:
        node.stop_event.set()
        if estimates is not None:
            estimates.undeclare()
        node.close()
        client.close()
        server.close()


@pytest.mark.realtime
def test_realtime_a_loop_peer_whose_session_closes_stops_the_arm_at_once(namespace: str) -> None:
    """A killed controller's links close and its liveliness token goes: the robot stops the
    arm on its next tick, before the 15 ms command timeout, and ends the run naming it. A
    viewer's token going (a dashboard) changes nothing."""
    keys = Keys(namespace)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with rig(namespace, "realtime", 10.0, None, endpoint=endpoint) as (node, pub, _, thread):
        peer = open_session(ZenohArgs(connect=(endpoint,), listen=("tcp/127.0.0.1:0",)))
        viewer = open_session(ZenohArgs(connect=(endpoint,), listen=("tcp/127.0.0.1:0",)))
        try:
            token = peer.liveliness().declare_token(keys.alive("controller"))
            viewer.liveliness().declare_token(keys.alive("dashboard"))
            dq = np.array([0.1, 0, 0, 0, 0, 0, 0])
            deadline = time.monotonic() + 5
            while "controller" not in node.peers_seen and time.monotonic() < deadline:
                pub.put(command(node.core.tick, dq))
                time.sleep(0.001)
            assert "controller" in node.peers_seen
            viewer.close()
            for _ in range(200):  # 0.2 s: the viewer's going stops nothing
                pub.put(command(node.core.tick, dq))
                time.sleep(0.001)
            assert thread.is_alive() and not node.peer_lost
            pub.put(command(node.core.tick, dq))
            k_close = node.core.tick
            token.undeclare()  # as a closing session does
            thread.join(timeout=5)
            assert not thread.is_alive()
            assert node.raised and "controller's session closed" in str(node.raised[0])
            assert node.core.state().stale and abs(node.core.state().dq_applied[0]) < 1e-9
            # the stop began within the command timeout (15 ticks) of the token's going
            assert node.stale_starts and node.stale_starts[-1] - k_close < 15
        finally:
            peer.close()


def test_a_real_time_drain_accounts_for_every_payload_of_a_backlog(namespace: str) -> None:
    """300 payloads queued between two drains (a flood, an overloaded machine): the newest
    64 are decoded (the bad ones dropped and counted), the older ones skipped undecoded and
    counted as overwritten, and the newest valid message is what the drain returns."""
    from common.join import DRAIN_DECODE, Channel
    from tests.test_estimator_core import state_with_force

    server, client = sessions()
    keys = Keys(namespace)
    undo: list = []
    ch = Channel(server, keys.robot_state, RobotState, undo.append, ring=True)
    pub = client.declare_publisher(keys.robot_state)
    try:
        time.sleep(0.3)
        f = np.array([0.0, 0.0, -2.0])
        for i in range(299):
            pub.put(state_with_force(i, f).encode() if i % 3 == 0 else b"\x00bad")
        pub.put(state_with_force(299, f).encode())
        time.sleep(0.5)
        newest = ch.drain()
        assert newest is not None and newest.tick == 299
        assert ch.overwritten == 300 - DRAIN_DECODE
        bad_in_newest = sum(1 for i in range(300 - DRAIN_DECODE, 299) if i % 3 != 0)
        assert ch.dropped == bad_in_newest
    finally:
        pub.undeclare()
        for u in undo:
            u()
        client.close()
        server.close()


def test_a_stop_that_comes_as_the_loop_ends_does_not_cut_the_record_short(
    namespace: str, tmp_path
) -> None:  # type: ignore[no-untyped-def]
    """The launcher's stop, once the trace is done, may reach a node just as its loop ends
    (its signal handled inside serve's clean-up): the node still writes its record and its
    summary, instead of being killed half-way with neither."""
    import os
    import signal

    from common.node import NodeBase, serve

    class EndsThenStopped(NodeBase):
        service = "planner"  # a role the test's open session may take

        def run(self) -> int:
            self.record = [b"sample"]
            self.summary = {"ticks": 1}
            return 0

    class StopAtTheEnd(threading.Event):
        """The stop event, whose first setting (serve's clean-up, once run() returned)
        brings the launcher's stop signal with it."""

        sent = False

        def set(self) -> None:
            super().set()
            if not self.sent:
                self.sent = True
                os.kill(os.getpid(), signal.SIGTERM)

    cfg = dataclasses.replace(node_config(namespace, "lockstep", 1.0), record_dir=str(tmp_path))
    server, _client = sessions()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        node = EndsThenStopped(cfg, server)
        node.stop_event = StopAtTheEnd()
        serve(node)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        server.close()
        _client.close()
    assert (tmp_path / "planner.json").is_file()
    assert (tmp_path / "planner.msgpack").is_file()


def test_a_stop_while_the_process_is_tuned_still_closes_the_node(
    namespace: str, tmp_path: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stop signal that comes before the loop starts, while serve() tunes the process
    (its start-up collection took over a second on a loaded machine), still closes the
    node: a dashboard stopped then kept its session and its viewer's stream open and hung
    on exit instead of going."""
    import os
    import signal

    import common.node as node_mod
    from common.node import NodeBase, serve

    class NeverRuns(NodeBase):
        service = "planner"

        def run(self) -> int:
            raise AssertionError("the loop must not start after the stop")

    closed: list[bool] = []

    def tuned_when_stopped(service: str, realtime: bool = False) -> None:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)  # the handler runs here

    monkeypatch.setattr(node_mod, "tune_process", tuned_when_stopped)
    cfg = dataclasses.replace(node_config(namespace, "lockstep", 1.0), record_dir=str(tmp_path))
    server, client = sessions()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        node = NeverRuns(cfg, server)
        node.track(lambda: closed.append(True))
        code = serve(node)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        server.close()
        client.close()
    assert code == node.exit_code
    assert closed == [True]


def test_a_stop_signal_while_the_node_holds_its_stop_event_does_not_deadlock(
    namespace: str,
) -> None:
    """A node's loop waits on its own stop event (the planner: ``stop_event.wait(0.5)``);
    a stop signal handled while that wait holds the event's lock must end the loop at
    once, not wait for the lock the same thread holds (the planner hung until killed)."""
    import os
    import signal

    from common.node import NodeBase

    class Waits(NodeBase):
        service = "planner"

    server, client = sessions()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    cond = None
    release = None
    try:
        node = Waits(node_config(namespace, "lockstep", 1.0), server)
        node.install_signal_handlers()
        cond = node.stop_event._cond  # the lock Event.wait() holds around its checks
        release = threading.Timer(2.0, cond.release)  # frees a handler that blocked on it
        t0 = time.monotonic()
        with pytest.raises(NodeStop):
            cond.acquire()
            release.start()
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(3.0)  # the handler runs here
        assert time.monotonic() - t0 < 1.0
    finally:
        if release is not None:
            release.cancel()
        if cond is not None and cond._lock.locked():  # type: ignore[attr-defined]
            cond.release()
        for s, h in previous.items():
            signal.signal(s, h)
        server.close()
        client.close()
