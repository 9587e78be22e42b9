"""Security of whole runs: rogue sessions against a distributed run, and a run split over two
network namespaces through a TLS router (``forcetrace router``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from common.keys import Keys
from common.messages import JointVelocityCommand, PhaseChange, RobotState, RunControl, now_ns
from common.security import Secrets
from common.transport import ZenohArgs, free_port, open_session

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parent.parent
SHORT = ["--set", "path.end=[-0.035, 0.0]"]
ACCURACY = (
    "lateral_error_rms_mm", "force_error_rms_n", "normal_error_rms_deg", "no_contact_ticks",
    "coverage", "total_ticks", "alignment_rms_deg",
)  # fmt: skip


def _cli(*args: str, timeout: float = 300) -> subprocess.Popen[str]:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.Popen(
        [sys.executable, "-m", "forcetrace", *args], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


class Rogue(threading.Thread):
    """Joins a run's endpoint and, for as long as the run goes, publishes well-formed
    commands for the current tick at 0.5 rad/s on every joint, ``done`` phases, ``stop``
    requests and a spoofed robot_sim heartbeat, i.e. everything that moved or ended runs
    before authentication existed."""

    def __init__(self, endpoint: str, ns: str, auth: str | None, role: str | None) -> None:
        super().__init__(daemon=True)
        self.args = ZenohArgs(
            mode="client", connect=(endpoint,), listen=(), auth=auth, role=role,
            namespace=ns if auth else None,
        )  # fmt: skip
        self.keys = Keys(ns)
        self.stop = threading.Event()
        self.joined = False
        self.states_seen = 0
        self.sent = 0
        self.error = ""

    def run(self) -> None:
        # tried until the run's launcher listens (a fast machine may run the whole trace
        # in the seconds a fixed wait would give it), or the test says stop
        while True:
            try:
                session = open_session(self.args)
                break
            except zenoh.ZError as exc:  # a client that cannot open its link fails to open
                self.error = str(exc)
                if self.stop.wait(0.05):
                    return
        self.joined = bool(list(session.info.routers_zid()) + list(session.info.peers_zid()))
        tick = [0]

        def on_state(sample: zenoh.Sample) -> None:
            try:
                tick[0] = RobotState.decode(sample.payload.to_bytes()).tick
                self.states_seen += 1
            except Exception:
                pass

        sub = session.declare_subscriber(self.keys.robot_state, on_state)
        k = self.keys
        try:
            while not self.stop.is_set():
                t = tick[0]
                w = now_ns()
                dq = np.full(7, 0.5)
                for kk in (t, t + 1):  # this tick's and the next one's
                    cmd = JointVelocityCommand(tick=kk, stamp=kk * 1e-3, wall_ns=w, dq=dq)
                    session.put(k.robot_command, cmd.encode())
                if self.sent % 50 == 0:
                    done = PhaseChange(tick=t, stamp=0.0, wall_ns=w, phase="done")
                    session.put(k.phase, done.encode())
                    session.put(k.run_control, RunControl(tick=0, stamp=0.0, wall_ns=w).encode())
                    beat = {"service": "robot_sim", "tick": t + 10**6, "stage": "running"}
                    session.put(k.heartbeat("robot_sim"), msgpack.packb(beat))
                self.sent += 1
                time.sleep(0.0005)
        finally:
            sub.undeclare()
            session.close()


def test_rogue_sessions_change_nothing_in_a_run(tmp_path: Path) -> None:
    """Without credentials a session cannot join; with the estimator's it reads the robot's
    state but its commands, phases and stop requests reach nobody: the run's metrics equal
    the in-process run's to the bit (lockstep is deterministic)."""
    secrets = Secrets.create(tmp_path / "secrets")
    ns = f"ft-sec/{uuid.uuid4().hex}"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run"
    auth = str(secrets.directory)
    run = _cli("run", "plate_line", "--out", str(out), "--namespace", ns, "--no-report",
               "--no-dashboard", "--auth", auth, "--listen", ep, *SHORT)  # fmt: skip
    ref = _cli("run", "plate_line", "--out", str(tmp_path / "ref"), "--inprocess", "--no-report",
               *SHORT)  # fmt: skip
    anon = Rogue(ep, ns, None, None)  # each joins as soon as the launcher listens
    other = Rogue(ep, ns, str(secrets.directory), "estimator")
    for r in (anon, other):
        r.start()
    _, err = run.communicate(timeout=300)
    for r in (anon, other):
        r.stop.set()
        r.join(timeout=10)
    _, ref_err = ref.communicate(timeout=300)
    assert ref.returncode == 0, ref_err
    assert run.returncode == 0, err
    assert not anon.joined and anon.states_seen == 0
    assert other.joined and other.states_seen > 100 and other.sent > 1000, vars(other)
    m, m_ref = _metrics(out), _metrics(tmp_path / "ref")
    assert m["status"] == "ok" and m["coverage"] > 0.99
    assert {k: m[k] for k in ACCURACY} == {k: m_ref[k] for k in ACCURACY}


# ---------------------------------------------------------------------------------------------
NS_A, NS_B = "ft-hostA", "ft-hostB"
IP_A, IP_B = "10.231.7.1", "10.231.7.2"


def _sh(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


@pytest.fixture
def two_hosts():  # type: ignore[no-untyped-def]
    """Two network namespaces joined by a veth pair: host A (the router, the controller)
    and host B (the launcher, robot_sim, estimator, planner). Skipped without root."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 (ip netns)")
    tag = uuid.uuid4().hex[:6]
    a, b = f"{NS_A}-{tag}", f"{NS_B}-{tag}"
    va, vb = f"fta{tag}", f"ftb{tag}"
    steps = [
        ("netns", "add", a), ("netns", "add", b),
        ("link", "add", va, "type", "veth", "peer", "name", vb),
        ("link", "set", va, "netns", a), ("link", "set", vb, "netns", b),
        ("-n", a, "addr", "add", f"{IP_A}/24", "dev", va),
        ("-n", b, "addr", "add", f"{IP_B}/24", "dev", vb),
        ("-n", a, "link", "set", va, "up"), ("-n", b, "link", "set", vb, "up"),
        ("-n", a, "link", "set", "lo", "up"), ("-n", b, "link", "set", "lo", "up"),
    ]  # fmt: skip
    try:
        for s in steps:
            res = _sh("ip", *s)
            if res.returncode != 0:
                pytest.skip(f"ip {' '.join(s)}: {res.stderr.strip()}")
        yield a, b
    finally:
        _sh("ip", "netns", "del", a)
        _sh("ip", "netns", "del", b)


def _in(ns: str, *args: str, **kw) -> subprocess.Popen[str]:  # type: ignore[no-untyped-def]
    env = dict(os.environ, RERUN_ANALYTICS="0", FORCETRACE_AFFINITY="")
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, *args], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )  # fmt: skip


ROGUE_SCRIPT = """
import sys, time
sys.path.insert(0, {root!r})
from tests.test_security_run import Rogue
r = Rogue({ep!r}, {ns!r}, {auth!r}, {role!r})
r.start(); time.sleep({seconds}); r.stop.set(); r.join(10)
print(int(r.joined), r.states_seen, r.sent)
"""


def test_two_hosts_through_a_tls_router(two_hosts, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Host A runs ``forcetrace router`` (TLS, mutual certificates, passwords) and the
    controller; host B runs the launcher with the other services, connected to the router
    over the veth link: commands cross hosts through the router. On host B a session
    without credentials cannot join the router, one with the estimator's credentials
    cannot move the arm: the run equals the in-process one."""
    host_a, host_b = two_hosts
    secrets = Secrets.create(tmp_path / "secrets", tls_hosts=(IP_A,))
    auth = str(secrets.directory)
    ns = f"ft-2h/{uuid.uuid4().hex}"
    router_ep = f"tls/{IP_A}:7447"
    out = tmp_path / "run"
    router = _in(host_a, "-m", "forcetrace", "router", "--auth", auth, "--namespace", ns,
                 "--listen", router_ep)  # fmt: skip
    procs = [router]
    try:
        time.sleep(2.0)
        ctl = _in(host_a, "-m", "services.controller", "--scenario", "plate_line", *SHORT,
                  "--namespace", ns, "--auth", auth, "--connect", router_ep)  # fmt: skip
        procs.append(ctl)
        run = _in(host_b, "-m", "forcetrace", "run", "plate_line", "--out", str(out),
                  "--namespace", ns, "--no-report", "--no-dashboard", "--auth", auth,
                  "--connect", router_ep, "--remote", "controller", *SHORT)  # fmt: skip
        procs.append(run)
        rogues = [
            _in(
                host_b,
                "-c",
                ROGUE_SCRIPT.format(
                    root=str(ROOT), ep=router_ep, ns=ns, auth=a, role=r, seconds=12
                ),
            )  # fmt: skip
            for a, r in ((None, None), (auth, "estimator"))
        ]
        procs += rogues
        _, err = run.communicate(timeout=400)
        results = [r.communicate(timeout=60)[0].split() for r in rogues]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    assert run.returncode == 0, err[-3000:]
    anon, other = ([int(v) for v in r] for r in results)
    assert anon[0] == 0 and anon[1] == 0, anon  # never joined, saw nothing
    assert other[0] == 1 and other[1] > 100 and other[2] > 1000, other
    ref = tmp_path / "ref"
    res = subprocess.run(
        [sys.executable, "-m", "forcetrace", "run", "plate_line", "--out", str(ref),
         "--inprocess", "--no-report", *SHORT], cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    m, m_ref = _metrics(out), _metrics(ref)
    assert {k: m[k] for k in ACCURACY} == {k: m_ref[k] for k in ACCURACY}
