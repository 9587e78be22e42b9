"""Start every service as its own OS process, supervise them, record the run.

The launcher opens its own Zenoh session (listening on a free loopback port), starts the
services connected to it, records the per-tick messages (callbacks only store the raw bytes;
they are decoded once at the end), and ends the run when the controller reports ``done``.

Supervision: a service that exits early or with an error, or a lockstep loop that stops
advancing, ends the run: the launcher stops the others and raises :class:`RunFailed` naming
the service and its last log lines. Ctrl-C (SIGINT/SIGTERM) stops everything within ~2 s and
still writes the run folder. Children get PR_SET_PDEATHSIG, so even a killed launcher
leaves no orphans.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import zenoh

from common.bulk import Reassembler
from common.config import Scenario, scenario_to_toml
from common.errors import ConfigError, ForcetraceError, Interrupted, MessageError
from common.keys import Keys
from common.messages import (
    TERMINAL_PHASES,
    PathMsg,
    PhaseChange,
    RunControl,
    now_ns,
)
from common.node import affinity_cpus, die_with_parent
from common.records import assemble_samples
from common.runfolder import Samples
from common.security import Secrets
from common.transport import DEFAULT_LISTEN, ZenohArgs, free_ports, open_session

log = logging.getLogger(__name__)
# services whose heartbeat tick advances (replay: in place of robot_sim, the run's clock)
TICKING = ("robot_sim", "controller", "estimator", "replay", "franka")
# the robot side of a run: robot_sim, or a real arm's driver in its place
ROBOT_SIDES = ("robot_sim", "franka")


def default_affinity(cpus: set[int] | None = None, mode: str = "realtime") -> str:
    """CPU pinning for a local run (``FORCETRACE_AFFINITY``, see ``common.node``).

    In real time the controller gets a CPU of its own and the others share the rest (with 4
    CPUs or more robot_sim gets one too): robot_sim servos on its own clock while the
    controller computes, so the two ends of the per-period chain each wake on a warm CPU of
    their own, and the estimator fills robot_sim's CPU (in lockstep this layout was +28 % over
    no pinning on this 2-core machine, benchmarks/bench_loop.py --transport). In lockstep robot_sim
    and the controller never run at once (each waits for the other's message), so with 2-3
    CPUs they share one and the estimator, the one service working beside them, gets the
    rest: the command no longer waits for the estimator to leave robot_sim's CPU
    (docs/results.md: dome_real distributed at 2.49-2.57x real time against 2.08-2.27x).
    One CPU: none."""
    cpus = sorted(cpus if cpus is not None else os.sched_getaffinity(0))
    if len(cpus) < 2:
        return ""
    ctl, rest = cpus[-1], cpus[:-1]
    if len(cpus) >= 4:
        sim, rest = rest[-1], rest[:-1]
    elif mode == "lockstep":
        sim = ctl
    else:
        sim = None
    others = "+".join(str(c) for c in rest)
    parts = [f"controller:{ctl}", f"robot_sim:{sim if sim is not None else others}"]
    parts += [f"{s}:{others}" for s in ("estimator", "planner", "dashboard")]
    return ",".join(parts)


# FORCETRACE_PRIORITY=auto: a lockstep run's services at SCHED_FIFO where allowed (the
# dashboard just above the rest of the machine), one run on the machine at a time. They then
# preempt everything else at once (the dashboard's flushes, the launcher, Zenoh's other
# threads) and block between their messages, ~1.5 of 2 CPUs. Distributed dome_real at 200 Hz,
# four triples in turn: 2.15-2.52x at the normal priority, 2.01-2.46x at nice, 3.00-3.28x at
# SCHED_FIFO (docs/results.md). Not the default: the rest of the machine gets what is left
# (a dashboard joining such a run late took >10 s to start; the test suite's two workers
# took 15 % longer, and a test's dashboard missed more than a fifth of its run's start). A
# second run meanwhile keeps the normal priority: two at SCHED_FIFO would want more than the
# machine has.
PRIORITY_LOCK = Path(tempfile.gettempdir()) / "forcetrace-lockstep-priority.lock"


def lockstep_priority(lock_path: Path = PRIORITY_LOCK) -> tuple[str, int | None]:
    """The services' ``FORCETRACE_PRIORITY`` for a lockstep run asked to run at ``auto``,
    and the descriptor that holds the machine's lock while the run goes on (None: not
    held): "auto" for the run that got the lock, "none" while another run holds it (or it
    cannot be opened)."""
    try:
        fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o666)
    except OSError:
        return "none", None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return "none", None
    return "auto", fd


# A real-time run keeps the controller's CPU from idling: a process that spins at
# SCHED_IDLE (it runs only when nothing else on that CPU wants to) pinned there, what a robot
# PC does with idle=poll or its C-states off. On this 2-vCPU VM an idle vCPU is halted and
# each state then wakes the controller on a cold CPU: its update took 690-790 us at p50
# against 480-490 us with the spinner, the state's hop 370-390 us against 230-260
# (docs/results.md). FORCETRACE_WARM=0: none.
WARM_CODE = """
import os, sys
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
print("idle", flush=True)
while True:
    pass
"""


def warm_cpu(affinity: str, service: str = "controller") -> int | None:
    """The one CPU ``affinity`` (``FORCETRACE_AFFINITY``'s form) pins ``service`` to, if it
    names exactly one: the one a real-time run keeps warm."""
    try:
        cpus = affinity_cpus(affinity, service)
    except ValueError:
        return None
    return next(iter(cpus)) if cpus is not None and len(cpus) == 1 else None


def start_warmer(cpu: int, timeout_s: float = 5.0) -> subprocess.Popen[bytes] | None:
    """The idle spinner on ``cpu``, once it says it spins at SCHED_IDLE there; None where
    that is not allowed (or the CPU is not there): it is ended, and nothing spins at a
    priority that could take a service's time."""
    proc = subprocess.Popen(
        [sys.executable, "-c", WARM_CODE, str(cpu)], stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, preexec_fn=die_with_parent,
    )  # fmt: skip
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if ready else b""
    proc.stdout.close()
    if line.strip() == b"idle":
        return proc
    proc.kill()
    proc.wait()
    log.info("no idle spinner on CPU %d: the controller's CPU may idle", cpu)
    return None


SERVICES = ("planner", "estimator", "controller", "robot_sim")
# the per-tick stream the recording reads from each service (common.keys.Keys attribute)
REMOTE_RECORDED = {
    "robot_sim": "sim_truth",
    "franka": "sim_truth",
    "estimator": "estimate",
    "controller": "controller_status",
}
STOP_GRACE_S = 1.5  # s: services asked to stop (a failure, Ctrl-C) before they are killed
# s: the same once the trace is done: each service is writing its record (seconds on a
# loaded machine); one killed then leaves only what it flushed, and robot_sim's summary
# (loop time, late commands) and stamps (latency) are lost
DONE_GRACE_S = 15.0
START_TIMEOUT_S = 60.0  # imports and model builds on a loaded machine
# s: the loop starts once the dashboard is subscribed, so its recording holds the run from
# its first tick (a dashboard still importing when a short run ended recorded neither the
# path nor the start); past this the run goes on without waiting, and says so
DASHBOARD_START_S = 30.0
LAUNCHER_MODE = "router"  # see Launcher.__init__


class RunFailed(ForcetraceError):
    def __init__(self, service: str, reason: str, log_tail: str) -> None:
        self.service = service
        self.reason = reason
        self.log_tail = log_tail
        super().__init__(
            f"service {service!r} failed: {reason}\n--- last lines of its log ---\n{log_tail}"
        )


def tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


@dataclass
class Recorder:
    """What the launcher watches live (rare messages only) and the records read at the end.

    The per-tick streams are not subscribed to here: each service keeps what it published
    and writes it to ``<run>/records/<service>.msgpack`` when it stops (``--record``), so
    recording costs the 1 kHz loop no extra Zenoh deliveries.
    """

    phases: list[PhaseChange] = field(default_factory=list)
    done_event: threading.Event = field(default_factory=threading.Event)
    # set with done_event and when a service's liveliness token goes (its process died: its
    # links closed), so the supervisor looks at once instead of at its next 50 ms poll
    wake: threading.Event = field(default_factory=threading.Event)
    heartbeats: dict[str, int] = field(default_factory=dict)
    beat_time: dict[str, float] = field(default_factory=dict)  # last heartbeat (monotonic)
    tick_time: dict[str, float] = field(default_factory=dict)  # when its tick last moved
    stages: dict[str, str] = field(default_factory=dict)
    sim_tick: int = -1
    last_progress: float = field(default_factory=time.monotonic)
    path: PathMsg | None = None
    known: tuple[str, ...] = SERVICES  # heartbeats of other names are ignored
    clock: str = "robot_sim"  # the service whose tick is the run's progress
    remote_records: dict[str, list[bytes]] = field(default_factory=dict)
    _path_chunks: Reassembler = field(default_factory=Reassembler)

    def subscribe(
        self, session: zenoh.Session, keys: Keys, remote: tuple[str, ...] = ()
    ) -> list[zenoh.Subscriber]:
        """``remote``: services whose per-tick messages the recording needs are recorded
        here (raw bytes; decoded at the end), as the service's own record would be."""

        def on_phase(sample: zenoh.Sample) -> None:
            try:
                msg = PhaseChange.decode(sample.payload.to_bytes())
            except MessageError:
                return
            self.phases.append(msg)
            if msg.phase in TERMINAL_PHASES:
                self.done_event.set()
                self.wake.set()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.wake.set()

        def on_path(sample: zenoh.Sample) -> None:  # chunks (common.bulk)
            try:
                whole = self._path_chunks.add(sample.payload.to_bytes())
                if whole is not None:
                    self.path = PathMsg.decode(whole)
            except MessageError:
                pass

        def on_heartbeat(sample: zenoh.Sample) -> None:
            service = str(sample.key_expr).rsplit("/", 1)[-1]  # the key: what the ACL checks
            if service not in self.known:
                return
            try:
                beat = msgpack.unpackb(sample.payload.to_bytes())
                tick, stage = int(beat["tick"]), str(beat.get("stage", "running"))
                if str(beat["service"]) != service:
                    return
            except Exception:
                return
            now = time.monotonic()
            self.beat_time[service] = now
            if self.heartbeats.get(service) != tick:
                self.tick_time[service] = now
            self.heartbeats[service] = tick
            self.stages[service] = stage
            if service == self.clock and tick != self.sim_tick:
                self.sim_tick = tick
                self.last_progress = time.monotonic()

        subs = [
            session.declare_subscriber(keys.phase, on_phase),
            session.declare_subscriber(keys.path, on_path),
            session.declare_subscriber(keys.heartbeat_all, on_heartbeat),
            session.liveliness().declare_subscriber(keys.alive_all, on_token),
        ]
        for service in remote:
            key = REMOTE_RECORDED.get(service)
            if key is None:
                continue
            store = self.remote_records.setdefault(service, [])
            subs.append(
                session.declare_subscriber(
                    getattr(keys, key), lambda s, store=store: store.append(s.payload.to_bytes())
                )
            )
        return subs

    def save_remote(self, records: Path) -> None:
        """Write what was recorded for remote services as their records (never over a
        record the service wrote itself, e.g. on a shared file system)."""
        for service, payloads in self.remote_records.items():
            path = records / f"{service}.msgpack"
            if payloads and not path.exists():
                records.mkdir(parents=True, exist_ok=True)
                path.write_bytes(msgpack.packb(payloads))

    def wait_for_last_estimate(self, timeout_s: float = 1.0) -> None:
        """The controller's terminal phase ends the run, but the estimator (beside it, not
        after it) may not have answered that tick's state yet: wait until its heartbeat says
        it has (up to ``timeout_s``), so the run's last sample row is not lost."""
        if "estimator" not in self.known or not self.phases:
            return
        last = self.phases[-1].tick
        deadline = time.monotonic() + timeout_s
        while self.heartbeats.get("estimator", -1) < last and time.monotonic() < deadline:
            time.sleep(0.01)

    @property
    def controller_failure(self) -> str | None:
        """The controller's reason when it ended in ``failed``."""
        for msg in reversed(self.phases):
            if msg.phase == "failed":
                return msg.reason or "the controller reported a failure"
        return None

    def silent_service(self, services: tuple[str, ...], stall: float) -> str | None:
        """A service gone quiet while the loop goes on (real time: the robot ticks on its
        clock whatever the others do): no heartbeat for ``stall`` s, or (a per-tick service)
        its tick stuck for ``stall`` s while robot_sim's moved on."""
        now = time.monotonic()
        sim_moved = now - self.tick_time.get(self.clock, now) < stall
        for s in services:
            if self.stages.get(s) == "planning":  # seconds of IK before its loop (bounded)
                continue
            if now - self.beat_time.get(s, now) > stall:
                return f"{s}: no heartbeat for {now - self.beat_time[s]:.1f} s"
            if s in TICKING and s != self.clock and sim_moved:
                if now - self.tick_time.get(s, now) > stall:
                    # the one furthest behind holds up the others (a frozen controller
                    # stops the estimator that waits for its status a period later): named
                    s = self.stalled_service(tuple(t for t in services if t != self.clock))
                    return (
                        f"{s}: stuck at tick {self.heartbeats.get(s)} for "
                        f"{now - self.tick_time.get(s, now):.1f} s while {self.clock} went on "
                        f"to tick {self.heartbeats.get(self.clock)}"
                    )
        return None

    def stalled_service(self, services: tuple[str, ...]) -> str:
        """The service furthest behind by its heartbeat (the one the loop waits for)."""
        known = {s: self.heartbeats.get(s, -2) for s in services if s in TICKING}
        return min(known, key=lambda s: known[s]) if known else services[0]

    def describe(self, services: tuple[str, ...]) -> str:
        """Each service's last heartbeat: its tick and stage, or that none arrived."""
        parts = []
        for s in services:
            if s not in self.heartbeats:
                parts.append(f"{s}: no heartbeat (not connected, or stuck before its session)")
            else:
                parts.append(f"{s}: tick {self.heartbeats[s]} ({self.stages.get(s, '?')})")
        return "; ".join(parts)


@dataclass
class DistributedResult:
    samples: Samples
    path: PathMsg
    wall_s: float
    late_ticks: int
    interrupted: bool = False
    sim_summary: dict = field(default_factory=dict)  # what robot_sim wrote at exit
    failure: RunFailed | None = None  # why the run did not complete (None: it did)
    killed: list[str] = field(default_factory=list)  # services that did not exit when asked


class Launcher:
    def __init__(
        self,
        scenario: Scenario,
        out: Path,
        namespace: str,
        zenoh_args: ZenohArgs | None = None,
        services: tuple[str, ...] = SERVICES,
        log_level: str = "INFO",
        dashboard: list[str] | None = None,
        remote: tuple[str, ...] = (),
        extra_args: dict[str, list[str]] | None = None,
    ) -> None:
        """``dashboard``: extra flags for a dashboard process (None: no dashboard). It is
        optional: its death is logged, never a failure of the run. ``remote``: services of
        ``services`` started elsewhere (another host, through ``--connect``): not spawned,
        but waited for and supervised by their heartbeats; their per-tick messages the
        recording needs are recorded here.

        Security (``common.security``): with ``zenoh_args.auth`` the run uses those
        credentials (so other processes given the same directory may join it); without it
        the launcher makes fresh ones for this run in a private temporary directory,
        removed at the end; only ``zenoh_args.insecure`` runs without."""
        self.scenario = scenario
        self.out = out
        self.keys = Keys(namespace)
        self.services = services
        unknown = [r for r in remote if r not in services]
        if unknown:
            raise ConfigError("remote", f"{unknown} are not services of this run {services}")
        self.remote = tuple(remote)
        self.extra_args = extra_args or {}  # a service's own flags (replay: --recording)
        self.log_level = log_level
        # the launcher's own port and each local service's: all distinct
        port, *service_ports = free_ports(1 + len(self.local))
        self.endpoint = f"tcp/127.0.0.1:{port}"
        base = zenoh_args or ZenohArgs()
        self._secrets_dir: str | None = None
        auth = base.auth
        if not auth and not base.insecure:
            auth = self._secrets_dir = tempfile.mkdtemp(prefix="ft-secrets-")  # 0700
            Secrets.create(auth)
        self.auth = auth
        extra_listen = tuple(e for e in base.listen if e != DEFAULT_LISTEN)  # e.g. for a dashboard
        self.zargs = ZenohArgs(
            mode=LAUNCHER_MODE, connect=base.connect, listen=(self.endpoint, *extra_listen),
            config=base.config,
            multicast_scouting=base.multicast_scouting,
            auth=auth, role="launcher", namespace=self.keys.namespace, insecure=base.insecure,
        )  # fmt: skip
        # An explicit full mesh on loopback: every service listens on a port of its own and
        # connects to all the others, so no pair depends on discovery (gossip) timing.
        self._sock_dir: str | None = None
        if os.environ.get("FORCETRACE_LOCAL_LINK", "tcp") == "unix":
            sock_dir = self._sock_dir = tempfile.mkdtemp(prefix="ft-zenoh-")  # sun_path <= 107
            self.service_endpoints = {
                name: f"unixsock-stream/{sock_dir}/{name}.sock" for name in self.local
            }
        else:
            ports = zip(self.local, service_ports, strict=True)
            self.service_endpoints = {name: f"tcp/127.0.0.1:{p}" for name, p in ports}
        self.child_zargs = {
            name: ZenohArgs(
                mode="peer",
                connect=(
                    self.endpoint,
                    *[e for n, e in self.service_endpoints.items() if n != name],
                    *base.connect,
                ),
                listen=(self.service_endpoints[name],),
                config=base.config,
                multicast_scouting=base.multicast_scouting,
                auth=auth,
                insecure=base.insecure,
            )  # fmt: skip
            for name in self.local
        }
        self.dashboard = dashboard
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.optional: set[str] = set()
        self.killed: list[str] = []  # services killed at the shutdown (did not exit when asked)
        self.logs: dict[str, Path] = {}
        self._stop = threading.Event()

    # ---------------------------------------------------------------------------------------
    def _spawn(self, name: str, scenario_file: Path) -> None:
        log_dir = self.out / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        self.logs[name] = log_dir / f"{name}.log"
        if name == "dashboard":
            # A client of the launcher's router, not a peer of the loop's mesh: the router
            # forwards it what it subscribes to, and its death or late start touches no link
            # of the loop (as a gossiping peer it had the services connect to it).
            zargs = ZenohArgs(
                mode="client", connect=(self.endpoint,), listen=(), auth=self.auth,
                insecure=self.zargs.insecure,
            )  # fmt: skip
            cmd = [
                sys.executable, "-m", "dashboards", "--scenario", str(scenario_file),
                "--namespace", self.keys.namespace, "--log-level", self.log_level,
                *zargs.to_cli(), *(self.dashboard or []),
            ]  # fmt: skip
        else:
            cmd = [
                sys.executable, "-m", f"services.{name}", "--scenario", str(scenario_file),
                "--namespace", self.keys.namespace, "--log-level", self.log_level,
                "--record", str(self.out / "records"), *self.child_zargs[name].to_cli(),
                *self.extra_args.get(name, []),
            ]  # fmt: skip
        fh = self.logs[name].open("wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("FORCETRACE_AFFINITY", default_affinity(mode=self.scenario.mode))
        if self._priority:  # FORCETRACE_PRIORITY=auto: this run's answer to it
            env["FORCETRACE_PRIORITY"] = self._priority
        self.procs[name] = subprocess.Popen(
            cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent, env=env,
        )  # fmt: skip
        fh.close()

    @property
    def robot_side(self) -> str:
        """The service in the robot's place: robot_sim, or franka for a real arm."""
        return next((s for s in self.services if s in ROBOT_SIDES), "robot_sim")

    @property
    def clock(self) -> str:
        """The service whose tick is the run's progress."""
        return "replay" if "replay" in self.services else self.robot_side

    @property
    def local(self) -> tuple[str, ...]:
        """The services this launcher spawns."""
        return tuple(s for s in self.services if s not in self.remote)

    def _send_stop(self, session: zenoh.Session) -> None:
        msg = RunControl(tick=0, stamp=0.0, wall_ns=now_ns(), command="stop").encode()
        session.put(self.keys.run_control, msg)

    def _shutdown(self, session: zenoh.Session, grace_s: float = STOP_GRACE_S) -> None:
        """Ask every service to stop, for ``grace_s`` [s], then terminate and kill what is
        left (named in ``self.killed`` and the log)."""
        t0 = time.monotonic()
        deadline = t0 + grace_s
        while time.monotonic() < deadline:
            if all(p.poll() is not None for p in self.procs.values()):
                break
            self._send_stop(session)
            time.sleep(0.05)
        for name, p in self.procs.items():
            if p.poll() is None:
                log.warning(
                    "%s did not exit within %.1f s of the stop: terminated (its record is what "
                    "it flushed)", name, time.monotonic() - t0,
                )  # fmt: skip
                if name not in self.optional:
                    self.killed.append(name)
                p.terminate()
        deadline = time.monotonic() + 0.5
        for p in self.procs.values():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    warmer: subprocess.Popen[bytes] | None = None  # the idle spinner of a real-time run
    _priority = ""  # the services' FORCETRACE_PRIORITY set by the run ("": theirs)
    _priority_fd: int | None = None  # holds PRIORITY_LOCK while the run goes on

    def _start_warmer(self) -> None:
        if (
            self.scenario.mode != "realtime"
            or "controller" not in self.local
            or os.environ.get("FORCETRACE_WARM", "1") == "0"
        ):
            return
        cpu = warm_cpu(os.environ.get("FORCETRACE_AFFINITY") or default_affinity())
        if cpu is not None:
            self.warmer = start_warmer(cpu)

    def request_stop(self) -> None:
        self._stop.set()

    def run(self, planned_path: PathMsg | None = None) -> DistributedResult:
        """Run to the end; a failure is returned with whatever was recorded, not raised,
        so the run folder is always written. ``planned_path``: used when the planner's own
        never arrived (it is the same deterministic path)."""
        sc = self.scenario
        self.out.mkdir(parents=True, exist_ok=True)
        scenario_file = self.out / "scenario.toml"
        scenario_file.write_text(scenario_to_toml(sc))
        session = open_session(self.zargs)
        known = self.services + (("dashboard",) if self.dashboard is not None else ())
        rec = Recorder(known=known, clock=self.clock)
        subs = rec.subscribe(session, self.keys, remote=self.remote)
        t0 = time.monotonic()
        grace = STOP_GRACE_S
        if sc.mode == "lockstep" and os.environ.get("FORCETRACE_PRIORITY") == "auto":
            self._priority, self._priority_fd = lockstep_priority()
        try:
            if self.dashboard is not None:
                self._spawn("dashboard", scenario_file)
                self.optional.add("dashboard")
            # the robot side last: its first tick starts the run, after the dashboard is up
            for name in self.local:
                if name != self.robot_side:
                    self._spawn(name, scenario_file)
            if self.dashboard is not None:
                self._await_dashboard(rec)
            if self.robot_side in self.local:
                self._spawn(self.robot_side, scenario_file)
            self._start_warmer()
            failure, interrupted = self._supervise(rec)
            t_end = time.monotonic()
            if failure is None and not interrupted:  # done: the services write their records
                grace = DONE_GRACE_S
        finally:
            self._shutdown(session, grace)
            if self._priority_fd is not None:
                os.close(self._priority_fd)  # the lock goes with it
                self._priority_fd = None
            if self.warmer is not None:
                self.warmer.kill()
                self.warmer.wait()
            for s in subs:
                s.undeclare()
            session.close()
            for d in (self._sock_dir, self._secrets_dir):
                if d:
                    shutil.rmtree(d, ignore_errors=True)
            rec.save_remote(self.out / "records")
        return self._result(rec, planned_path, failure, interrupted, t_end - t0)

    def _await_dashboard(self, rec: Recorder) -> None:
        """Until the dashboard says "running" (subscribed: its ring holds the telemetry while
        it loads Rerun), its exit, Ctrl-C or ``DASHBOARD_START_S``; an exit or the timeout is
        named in the log and the run goes on."""
        t0 = time.monotonic()
        proc = self.procs["dashboard"]
        while rec.stages.get("dashboard") != "running":
            if self._stop.is_set():
                return
            if proc.poll() is not None:
                log.warning("the dashboard exited at its start (code %s): no recording; see %s",
                            proc.returncode, self.logs["dashboard"])  # fmt: skip
                return
            if time.monotonic() - t0 > DASHBOARD_START_S:
                log.warning(
                    "the dashboard did not start within %.0f s: the run goes on, its recording "
                    "starts late (see %s)", DASHBOARD_START_S, self.logs["dashboard"],
                )  # fmt: skip
                return
            time.sleep(0.02)
        log.debug("dashboard running after %.2f s", time.monotonic() - t0)

    def _supervise(self, rec: Recorder) -> tuple[RunFailed | None, bool]:
        """Watch the run until it is done, interrupted or failed: (failure, interrupted)."""
        sc = self.scenario
        # before the simulator's own lockstep timeout fires, so the service the loop waits
        # for is named, not the simulator that gave up waiting
        stall = 0.8 * sc.run.lockstep_timeout if sc.mode == "lockstep" else 2.0
        t_spawn = time.monotonic()
        started = False  # every service reported "running" (imports, model build done)
        while True:
            if rec.wake.wait(0.05) and not rec.done_event.is_set():
                rec.wake.clear()  # a token went: the process is reaped within moments
                for _ in range(20):
                    if any(p.poll() is not None for p in self.procs.values()):
                        break
                    time.sleep(0.001)
            if rec.done_event.is_set():
                rec.wait_for_last_estimate()
                return None, False
            if self._stop.is_set():
                return None, True
            failure = self._exited(rec)
            if failure is None and not started:
                if all(rec.stages.get(n) == "running" for n in self.services):
                    started = True
                    rec.last_progress = max(rec.last_progress, time.monotonic())
                elif time.monotonic() - t_spawn > START_TIMEOUT_S:
                    culprit = next(n for n in self.services if rec.stages.get(n) != "running")
                    failure = RunFailed(
                        culprit, f"did not start within {START_TIMEOUT_S:.0f} s "
                        f"(heartbeats: {rec.describe(self.services)})", tail(self.logs[culprit]),
                    )  # fmt: skip
                if failure is None:
                    continue
            if failure is None:
                failure = self._stalled(rec, stall)
            if failure is not None:
                return failure, False

    def _exited(self, rec: Recorder) -> RunFailed | None:
        """A service that exited: the run failed, named by the structured cause the service
        wrote (``records/<service>.json``: who, kind, phase, reason), not by its log text."""
        for name, p in list(self.procs.items()):
            code = p.poll()
            if code is None:
                continue
            if name in self.optional:
                log.warning("%s exited (code %s); the run goes on", name, code)
                del self.procs[name]
                continue
            reason = f"exited with code {code}" if code != 0 else "exited before the run ended"
            cause = self._summary(name).get("cause") or {}
            if cause:
                reason = f"{reason}: {cause['reason']} (heartbeats: {rec.describe(self.services)})"
            culprit = name
            who = str(cause.get("who", name))
            if who != name and who in self.services:
                culprit = who
                if cause.get("kind") == "starved":  # the robot stopped for want of commands
                    reason = f"sent no commands the robot could use; {name} {reason}"
                else:  # a peer's session closed: that peer
                    code_of = self.procs[who].poll() if who in self.procs else None
                    how = f"exited with code {code_of}" if code_of is not None else "gone"
                    reason = f"{how} (its session closed); {name} {reason}"
            log_of = self.logs.get(culprit) or self.logs[name]
            return RunFailed(culprit, reason, tail(log_of))
        return None

    def _stalled(self, rec: Recorder, stall: float) -> RunFailed | None:
        """A service gone silent, or a loop that made no progress for ``stall`` s."""
        silent = rec.silent_service(self.services, stall)
        if silent is not None:
            culprit = silent.split(":", 1)[0]
            return RunFailed(
                culprit, f"stopped answering ({silent.split(': ', 1)[1]}; heartbeats: "
                f"{rec.describe(self.services)})", tail(self.logs[culprit]),
            )  # fmt: skip
        if time.monotonic() - rec.last_progress > stall:
            culprit = rec.stalled_service(self.services)
            others = "".join(
                f"\n--- last lines of {n}'s log ---\n{tail(self.logs[n], 5)}"
                for n in self.services if n != culprit
            )  # fmt: skip
            return RunFailed(
                culprit, f"stopped answering: the loop made no progress for {stall:.1f} s "
                f"(heartbeats: {rec.describe(self.services)})",
                tail(self.logs[culprit]) + others,
            )  # fmt: skip
        return None

    def _result(
        self, rec: Recorder, planned_path: PathMsg | None, failure: RunFailed | None,
        interrupted: bool, wall_s: float,
    ) -> DistributedResult:  # fmt: skip
        if failure is None and not interrupted and rec.controller_failure:
            failure = RunFailed(
                "controller", rec.controller_failure, tail(self.logs.get("controller", Path()))
            )
        path = rec.path
        if path is None and not interrupted and failure is None and "planner" in self.services:
            failure = RunFailed(
                "planner", "no path was received", tail(self.logs.get("planner", Path()))
            )
        if path is None:
            if planned_path is None:
                raise failure or Interrupted(
                    f"interrupted before the planner published the path: nothing ran; "
                    f"scenario and service logs are in {self.out}"
                )
            path = planned_path
        samples = assemble_samples(self.out / "records", self.robot_side)
        # the simulator's loop time (from its first tick), not the processes' start-up
        loop_s = float(self._sim_summary().get("loop_wall_s", wall_s))
        return DistributedResult(
            samples=samples, path=path, wall_s=loop_s, late_ticks=self._late_ticks(),
            sim_summary=self._sim_summary(), interrupted=interrupted, failure=failure,
            killed=list(self.killed),
        )  # fmt: skip

    def _summary(self, service: str) -> dict:
        """What a service wrote at exit beside its record (robot_sim: ticks, loop time, late
        ticks, and ``failure`` when it stopped the run)."""
        try:
            return dict(json.loads((self.out / "records" / f"{service}.json").read_text()))
        except (OSError, ValueError):
            return {}

    def _sim_summary(self) -> dict:
        return self._summary(self.robot_side)

    def _late_ticks(self) -> int:
        """The simulator's late-tick count from its summary (-1: unknown)."""
        return int(self._sim_summary().get("late_ticks", -1))
