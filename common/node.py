"""What every service node shares: CLI, session, keys, liveliness, run control, shutdown."""

from __future__ import annotations

import argparse
import ctypes
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import zenoh

from common.bulk import Reassembler
from common.config import Scenario, load_scenario
from common.errors import ConfigError, ForcetraceError, MessageError, NodeStop, ServiceError
from common.join import Channel, RateLimitedLog
from common.keys import (
    TELEMETRY_BATCH,
    TELEMETRY_EVERY,
    TELEMETRY_MAX_BYTES,
    Keys,
    default_namespace,
    pack_telemetry,
)
from common.messages import TERMINAL_PHASES, PhaseChange, RunControl
from common.records import write_record
from common.security import role_of
from common.transport import (
    ZenohArgs,
    add_zenoh_args,
    open_session,
    require_auth,
    zenoh_args_from,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeConfig:
    """Everything a service's ``main(cfg)`` needs."""

    scenario: Scenario
    zenoh: ZenohArgs
    namespace: str
    record_dir: str | None = None  # write the published per-tick messages here at exit
    options: dict[str, Any] = field(default_factory=dict)  # a service's own flags

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace)


def build_parser(prog: str, description: str, auto_mode: bool = False) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--scenario", default="dome_arc", help="scenario file or built-in name")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override one scenario key, e.g. task.normal_update=false (repeatable)",
    )  # fmt: skip
    p.add_argument("--namespace", default=None, help="key prefix (default forcetrace/<robot>)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.add_argument("--record", default=None, metavar="DIR", help="save published messages at exit")
    add_zenoh_args(p, auto_mode=auto_mode)
    return p


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def parse_node_config(
    argv: list[str] | None, prog: str, description: str,
    extra: Callable[[argparse.ArgumentParser], list[str]] | None = None,
) -> NodeConfig:  # fmt: skip
    """Parse a service's CLI; a bad scenario exits 2 with the key named. ``extra`` adds a
    service's own flags and returns their names (they land in ``NodeConfig.options``)."""
    # a service started alone with --connect joins as a client of that router: a router
    # forwards between its clients and peers, not between peers that are not linked
    parser = build_parser(prog, description, auto_mode=True)
    names = extra(parser) if extra else []
    args = parser.parse_args(argv)
    setup_logging(args.log_level, prog)
    try:
        scenario = load_scenario(args.scenario, args.set)
        keys = Keys(args.namespace or default_namespace(scenario.robot.name))
        zargs = zenoh_args_from(args)
        require_auth(zargs, prog)
    except ConfigError as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")
    return NodeConfig(
        scenario=scenario, zenoh=zargs, namespace=keys.namespace, record_dir=args.record,
        options={n: getattr(args, n) for n in names},
    )  # fmt: skip


def run_main(
    main: Callable[[NodeConfig], int], argv: list[str] | None, prog: str, doc: str,
    extra: Callable[[argparse.ArgumentParser], list[str]] | None = None,
) -> None:  # fmt: skip
    cfg = parse_node_config(argv, prog, doc, extra)
    profile_dir = os.environ.get("FORCETRACE_PROFILE")
    try:
        if profile_dir:  # developer aid: FORCETRACE_PROFILE=DIR writes DIR/<service>.prof
            import cProfile

            prof = cProfile.Profile()
            code = prof.runcall(main, cfg)
            prof.dump_stats(os.path.join(profile_dir, f"{prog}.prof"))
        else:
            code = main(cfg)
    except ForcetraceError as exc:
        logging.getLogger(prog).error("%s", exc)
        code = 1
    sys.exit(code)


def query_bulk(session: zenoh.Session, key: str, timeout_s: float = 0.5) -> bytes | None:
    """Ask a queryable for a chunked payload (common.bulk) and reassemble its replies; None
    if no complete payload came within ``timeout_s``. Malformed chunks are dropped, logged."""
    asm = Reassembler()
    # every chunk replies on the same key: no consolidation, or only the last one is kept
    # (replies follow the query's congestion control: block, never drop a chunk)
    replies = session.get(
        key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )  # fmt: skip
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            whole = asm.add(reply.ok.payload.to_bytes())
        except ForcetraceError as exc:
            log.warning("dropped a bad chunk on %s: %s", key, exc)
            continue
        if whole is not None:
            return whole
    return None


class BulkFetch:
    """A chunked payload (common.bulk) asked of its publisher's queryable and taken from its
    puts as well: Zenoh's query routing can miss a live queryable for the whole of a start
    (each get answered at once with no reply, while pub/sub works: eclipse-zenoh/zenoh#2516;
    a controller's 200 queries over 10 s on a 2-core machine). While it waits, the node's
    heartbeat names ``topic`` in its ``wants``, and the publisher puts the payload again
    (``wanted``); whichever way it comes first is taken."""

    def __init__(self, node: NodeBase, key: str, topic: str) -> None:
        self.node, self.key, self.topic = node, key, topic
        self._asm = Reassembler()
        self._whole: bytes | None = None
        self._sub = node.session.declare_subscriber(key, self._on_chunk)

    def _on_chunk(self, sample: zenoh.Sample) -> None:  # (a Zenoh thread)
        try:
            whole = self._asm.add(sample.payload.to_bytes())
        except ForcetraceError as exc:
            log.warning("dropped a bad chunk on %s: %s", self.key, exc)
            return
        if whole is not None:
            self._whole = whole

    def poll(self, query_timeout_s: float) -> bytes | None:
        """The payload if it came (put or reply to a query made now), else None."""
        if self._whole is None:
            payload = query_bulk(self.node.session, self.key, timeout_s=query_timeout_s)
            if payload is not None and self._whole is None:
                self._whole = payload
            elif self._whole is None and self.topic not in self.node.wants:
                self.node.wants.add(self.topic)  # no reply: ask for a put, at once
                self.node.announce(self.node.stage)
        return self._whole

    def close(self) -> None:
        self._sub.undeclare()
        self.node.wants.discard(self.topic)


def wanted(beat_payload: bytes, topic: str) -> bool:
    """Whether a heartbeat's payload says its node waits for ``topic`` (BulkFetch)."""
    try:
        beat = msgpack.unpackb(beat_payload)
        return isinstance(beat, dict) and topic in beat.get("wants", ())
    except (ValueError, TypeError, msgpack.UnpackException):
        return False


class Timing:
    """Per-tick wall-clock stamps of one node [ns, ``time.time_ns``: one clock for every
    process on a host], saved as ``records/<service>.timing.npz`` (tick + one column per
    stamp) for the latency metrics and ``benchmarks/bench_loop.py``'s per-node budget."""

    def __init__(self, columns: tuple[str, ...]) -> None:
        self.columns = columns
        self.rows: list[tuple[int, ...]] = []

    def add(self, *row: int) -> None:
        """One tick: ``add(tick, stamp_1, ..., stamp_n)`` in the order of ``columns``."""
        self.rows.append(row)

    def arrays(self) -> dict[str, np.ndarray]:
        a = np.array(self.rows, dtype=np.int64).reshape(-1, 1 + len(self.columns))
        out = {"tick": a[:, 0]}
        out.update({c: a[:, i + 1] for i, c in enumerate(self.columns)})
        return out


def load_timing(records: str | os.PathLike[str], service: str) -> dict[str, np.ndarray] | None:
    """A node's saved :class:`Timing` (None if it saved none)."""
    path = os.path.join(records, f"{service}.timing.npz")
    if not os.path.exists(path):
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# the services whose session closing stops the arm at once in real time (their liveliness
# token goes when their links close: a killed process; a pause keeps it, the command and
# estimate timeouts catch that); a dashboard or any viewer may come and go
LOOP_PEERS = ("controller", "estimator", "planner")


class TelemetryPublisher:
    """Every ``every``-th tick's payload, up to ``batch`` of them to a put
    (``pack_telemetry``) and no more than ``max_bytes``: a dashboard's deliveries cost the
    loop's processes fewer puts (a topic of small messages: one every 0.1 s of sim time
    instead of every 20 ms). The size cap: Zenoh stalls a link's first message over ~3 KB
    for ~10 ms (measured on loopback TCP, with and without the low-latency transport, once a
    link), and the stall held the services' other puts too: five 1.7 kB states to a put made
    2-4 real-time periods late ~0.4 s into every run."""

    def __init__(
        self, pub: zenoh.Publisher, every: int, batch: int = TELEMETRY_BATCH,
        max_bytes: int = TELEMETRY_MAX_BYTES,
    ) -> None:  # fmt: skip
        self.pub, self.every, self.batch, self.max_bytes = pub, every, batch, max_bytes
        self.held: list[bytes] = []
        self._bytes = 0

    def __call__(self, tick: int, payload: bytes) -> None:
        if tick % self.every == 0:
            if self.held and self._bytes + len(payload) > self.max_bytes:
                self.flush()
            self.held.append(payload)
            self._bytes += len(payload)
            if len(self.held) >= self.batch:
                self.flush()

    def flush(self) -> None:
        if self.held:
            held, self.held, self._bytes = self.held, [], 0
            self.pub.put(pack_telemetry(held))


class NodeBase:
    """Session, liveliness token, stop (SIGINT/SIGTERM or RunControl stop), cleanup.

    The loops block in Zenoh channel ``recv`` calls; a stop request raises :class:`NodeStop`
    in the main thread (signals interrupt ``recv``). A RunControl ``stop`` arriving on a
    Zenoh thread signals the own process to get there.
    """

    service = "node"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self.record: list[bytes] | None = [] if cfg.record_dir else None
        self.keys = cfg.keys
        self._own_session = session is None
        if session is None:
            role = role_of(self.service)
            session = open_session(cfg.zenoh.secured(role, self.keys.namespace))
        self.session = session
        self.stop_event = threading.Event()
        self.run_ended = False  # the stop came from the run's control (its end), not a signal
        self._undeclare: list[Callable[[], None]] = []
        # every input's drop counts go into the summary (records/<service>.json)
        self.inputs: dict[str, Any] = {}
        self.bad_messages = {
            self.keys.run_control: RateLimitedLog(log, f"{self.service}: dropped bad run-control")
        }
        token = self.session.liveliness().declare_token(self.keys.alive(self.service))
        self._undeclare.append(token.undeclare)
        sub = self.session.declare_subscriber(self.keys.run_control, self._on_run_control)
        self._undeclare.append(sub.undeclare)
        log.info(
            "%s: zenoh session open (%s, listen %s, connect %s)", self.service,
            cfg.zenoh.mode, list(cfg.zenoh.listen), list(cfg.zenoh.connect),
        )  # fmt: skip
        # Beat from here on, so a supervisor tells "alive but still starting" (building its
        # model) from "never connected"; serve() switches the stage to "running".
        self.stage = "starting"
        # what this node waits for from another (its heartbeat says so: BulkFetch)
        self.wants: set[str] = set()
        self.start_heartbeat()

    def _on_run_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = RunControl.decode(sample.payload.to_bytes())
        except ForcetraceError as exc:
            self.bad_messages[self.keys.run_control].add(str(exc))
            return
        if msg.command == "stop" and not self.stop_event.is_set():
            self.run_ended = True
            self.stop_event.set()
            if self._signals_installed:
                os.kill(os.getpid(), signal.SIGTERM)

    # the robot side's view of the loop (watch_loop): the controller's terminal phase came
    # (no command is late after it), and a loop peer whose liveliness token went
    trace_over = False
    peer_lost = ""

    def watch_loop(self) -> None:
        """For the robot side (robot_sim, a real arm's driver): note the controller's
        terminal phase, and a loop peer (``LOOP_PEERS``) whose session closed (its liveliness
        token went: a killed process; a pause keeps it) before it; the node's loop acts."""
        self.bad_messages[self.keys.phase] = RateLimitedLog(
            log, f"{self.service}: dropped bad phases"
        )
        self.peers_seen: set[str] = set()  # the loop peers whose token came

        def on_phase(sample: zenoh.Sample) -> None:
            try:
                msg = PhaseChange.decode(sample.payload.to_bytes())
            except MessageError as exc:
                self.bad_messages[self.keys.phase].add(str(exc))
                return
            self.phase_seen = msg.phase
            if msg.phase in TERMINAL_PHASES:
                self.trace_over = True

        def on_token(sample: zenoh.Sample) -> None:  # on a Zenoh thread: note it only
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if name not in LOOP_PEERS:
                return
            if sample.kind == zenoh.SampleKind.PUT:
                self.peers_seen.add(name)
            elif name in self.peers_seen and not self.trace_over and not self.peer_lost:
                self.peer_lost = name

        sub = self.session.declare_subscriber(self.keys.phase, on_phase)
        self.track(sub.undeclare)
        tokens = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, on_token, history=True
        )
        self.track(tokens.undeclare)

    last_tick = -1  # newest tick this node has handled (heartbeats report it)
    # lockstep: what this node published for ``last_tick`` (publisher, payload), re-sent by
    # the heartbeat thread while the loop stands still (see start_heartbeat)
    resend: tuple[tuple[zenoh.Publisher, bytes], ...] = ()
    resent = 0  # how many times ``resend`` went out again (the summary's "resent")
    exit_code = 0  # returned when a stop request ends the node (non-zero: a failure)
    summary: dict[str, int | float | str] | None = None  # saved beside the record
    # why the node ended the run: {"who", "kind", "phase", "reason"} (None: it did not)
    cause: dict[str, str] | None = None

    def note_cause(self, reason: str, who: str = "", kind: str = "") -> None:
        """Why this service ends, as data for the launcher: who, kind, phase, reason."""
        self.cause = {"who": who or self.service, "kind": kind or "error",
                      "phase": self.phase_seen, "reason": reason}  # fmt: skip

    phase_seen = ""  # the controller's last phase as this node saw it ("" if it does not)

    def announce(self, stage: str) -> None:
        """Say ``stage`` now (one heartbeat at once), not at the next beat."""
        self.stage = stage
        self._beat_pub.put(self._beat())

    def _beat(self) -> bytes:
        beat: dict[str, Any] = {
            "service": self.service, "tick": self.last_tick, "stage": self.stage
        }  # fmt: skip
        if self.wants:
            beat["wants"] = sorted(self.wants)
        return msgpack.packb(beat)

    def start_heartbeat(self, period_s: float = 0.25) -> None:
        """Publish ``{ns}/heartbeat/<service>`` = last tick handled, a few times a second.

        Lockstep: a node whose ``last_tick`` did not move since the previous beat publishes
        its outputs for that tick (``resend``) again. Each node waits for the others'
        previous tick, so a message lost once (sent before the link to a peer was up: at
        tick 0 nothing waits, so the first messages go out as soon as the state comes)
        would otherwise stall the loop for good; every receiver takes a repeated tick
        idempotently."""
        pub = self._beat_pub = self.publisher(self.keys.heartbeat(self.service))
        lockstep = self.cfg.scenario.mode == "lockstep"

        def beat() -> None:
            seen = -1
            while not self.stop_event.wait(period_s):
                self.flush_record()
                tick, payloads = self.last_tick, self.resend
                if lockstep and tick >= 0 and tick == seen:
                    try:
                        for out, payload in payloads:
                            out.put(payload)
                    except Exception:  # session closing
                        return
                    self.resent += bool(payloads)
                seen = tick
                try:
                    pub.put(self._beat())
                except Exception:  # session closing
                    return

        threading.Thread(target=beat, name=f"{self.service}-heartbeat", daemon=True).start()

    def channel(self, key: str, cls: Any, critical: bool = False, sender: str | None = None) -> Any:
        """An input channel: FIFO in lockstep, a ring (newest wins) in real time.
        ``critical``: on the per-tick chain (the controller's state input), where
        ``run.spin_wait`` polls before blocking in lockstep, unless ``sender`` (the service
        publishing ``key``) is pinned to a CPU of this one's (:func:`spin_wait`); other
        inputs block at once."""
        sc = self.cfg.scenario
        spin = spin_wait(sc, self.service, sender) if critical else 0.0
        ch = Channel(self.session, key, cls, self.track, ring=sc.mode != "lockstep", spin_s=spin)
        return self.register_input(ch)

    def register_input(self, inp: Any) -> Any:
        """Count ``inp``'s dropped (and overwritten) payloads in the summary."""
        self.inputs[inp.key] = inp
        return inp

    def input_counts(self) -> dict[str, dict[str, int]]:
        """Per input key: payloads that failed to decode, and ring overwrites apart."""
        out = {
            k: {"dropped": int(i.dropped), "overwritten": int(getattr(i, "overwritten", 0))}
            for k, i in self.inputs.items()
        }
        for k, rl in self.bad_messages.items():
            out.setdefault(k, {"dropped": 0, "overwritten": 0})["dropped"] += rl.total
        return out

    def follow_states(
        self,
        states: Any,
        statuses: Any,
        compute: Callable[[Any, Any], bytes],
        publish: Callable[[int, bytes, bool], None],
        out: zenoh.Publisher | None = None,
    ) -> None:
        """The estimator's loop: for each new state tick k, ``compute(state(k), status(k-N))``
        (N: servo ticks per control period; lockstep waits for that status, the previous
        state's; real time takes the newest) and
        ``publish(k, payload, repeat)``; a re-sent state gets the same payload again
        (``repeat`` True), so a re-send never updates a filter twice. ``out``: the publisher
        ``publish`` puts on, for the heartbeat's re-sends while the loop stands still."""
        lockstep = self.cfg.scenario.mode == "lockstep"
        step = self.cfg.scenario.run.control_ticks
        cached = b""
        clock = time.time_ns
        timing = self.timing = Timing(("state_in", "status_in", "done", "out"))
        while not self.stop_event.is_set():
            state = states.recv()
            t_state = clock()
            if state.tick <= self.last_tick:
                if state.tick == self.last_tick:
                    publish(state.tick, cached, True)
                continue
            if not lockstep:
                state = states.drain() or state
            k = state.tick
            status = statuses.wait_tick(k - step) if lockstep and k > 0 else statuses.drain()
            t_status = clock()
            cached = compute(state, status)
            t_done = clock()
            publish(k, cached, False)
            timing.add(k, t_state, t_status, t_done, clock())
            if out is not None:
                self.resend = ((out, cached),)
            self.last_tick = k

    def telemetry_publisher(self, topic: str) -> TelemetryPublisher:
        """A function(tick, payload) that keeps every TELEMETRY_EVERY-th servo tick's payload
        (a state's at most, at a lower control rate) and puts them TELEMETRY_BATCH at a
        time; what it holds goes out when the node closes."""
        step = self.cfg.scenario.run.control_ticks
        tele = TelemetryPublisher(
            self.publisher(self.keys.telemetry(topic)), max(TELEMETRY_EVERY // step, 1) * step
        )
        self.track(tele.flush)  # closed newest first: before the publisher is undeclared
        return tele

    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self.session.declare_publisher(key, express=True)
        self._undeclare.append(pub.undeclare)
        return pub

    def track(self, undeclare: Callable[[], None]) -> None:
        self._undeclare.append(undeclare)

    _signals_installed = False

    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: object) -> None:
            # no stop_event.set() here: the main thread may hold the event's lock (inside
            # its own stop_event.wait()), and setting it from the handler would deadlock;
            # the exception ends the loop, serve() sets the event
            log.info("%s: signal %d, stopping", self.service, signum)
            if not self.saving:  # once its loop is over the node finishes its record
                raise NodeStop

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, handler)
            signal.signal(signal.SIGTERM, handler)
            self._signals_installed = True

    timing: Timing | None = None  # per-tick stamps, saved beside the record
    saving = False  # the loop is over: a stop signal no longer interrupts (serve)

    _flushed = 0  # entries of self.record already appended to <service>.msgpack.part

    def flush_record(self) -> None:
        """Append what was published since the last flush to ``<service>.msgpack.part`` (a
        stream of msgpack lists), a few times a second: a service killed by SIGKILL still
        leaves its record up to the last quarter second (``read_record`` falls back to it)."""
        if self.record is None or not self.cfg.record_dir:
            return
        n = len(self.record)
        if n <= self._flushed:
            return
        chunk = self.record[self._flushed : n]
        try:
            os.makedirs(self.cfg.record_dir, exist_ok=True)
            part = os.path.join(self.cfg.record_dir, f"{self.service}.msgpack.part")
            with open(part, "ab") as fh:
                fh.write(msgpack.packb(chunk, use_bin_type=True))
        except OSError as exc:
            log.warning("%s: record not flushed: %s", self.service, exc)
            return
        self._flushed = n

    def save_record(self) -> None:
        """Write what this node published per tick (run folder assembly) to record_dir."""
        if self.timing is not None:
            self.save_timing(self.timing)
        if self.record is None or not self.cfg.record_dir:
            return
        summary = {**(self.summary or {}), "inputs": self.input_counts(), "resent": self.resent}
        if self.cause is not None:
            summary["cause"] = self.cause
        write_record(self.cfg.record_dir, self.service, self.record, summary)

    def save_timing(self, timing: Timing) -> None:
        if not self.cfg.record_dir:
            return
        os.makedirs(self.cfg.record_dir, exist_ok=True)
        path = os.path.join(self.cfg.record_dir, f"{self.service}.timing.npz")
        np.savez(path, **timing.arrays())

    def close(self) -> None:
        """Undeclare everything (newest first), then close the session if we opened it."""
        self.stop_event.set()  # ends the heartbeat thread
        while self._undeclare:
            fn = self._undeclare.pop()
            try:
                fn()
            except Exception as exc:  # undeclaring twice or after close
                log.debug("undeclare failed: %s", exc)
        if self._own_session:
            self.session.close()


def set_timer_slack(ns: int = 1000) -> None:
    """Linux: timed sleeps of this process may overshoot by ``ns`` at most, not the default
    50 us (prctl PR_SET_TIMERSLACK; halves the median overshoot of a 0.7 ms sleep here)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(29, ns, 0, 0, 0)
    except (OSError, AttributeError):
        pass


# the loop's services: in real time they run above the rest of the machine (a viewer, a
# browser), as robot control stacks run theirs
CRITICAL_SERVICES = ("robot_sim", "controller", "estimator")


# real-time priorities: the servo above the controller and the estimator, as on a robot
FIFO_PRIORITY = {"robot_sim": 20, "controller": 10, "estimator": 10, "dashboard": 1}
NICE = {"robot_sim": -15, "controller": -10, "estimator": -10}


def raise_priority(kind: str, service: str = "robot_sim") -> bool:
    """Every thread of this process (Zenoh's included) above the rest of the machine:
    ``nice`` (nice -15 robot_sim, -10 the others) or ``fifo`` (SCHED_FIFO, robot_sim 20, the
    others 10; needs root or CAP_SYS_NICE), as robot control stacks do for their loop.
    Not allowed: False, nothing changed."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            if kind == "fifo":
                prio = FIFO_PRIORITY.get(service, 10)
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
            else:
                os.setpriority(os.PRIO_PROCESS, tid, NICE.get(service, -10))
        except (OSError, AttributeError):
            return False
    return True


def tune_process(service: str, realtime: bool = False) -> None:
    """Process settings for the 1 kHz loop, from the environment (benchmarks/bench_loop.py
    measures each): ``FORCETRACE_GC`` = ``freeze`` (default: move everything allocated at
    start-up out of the collector's view, so a collection scans only what the loop made;
    +5-8 % lockstep speed) or ``off`` (no cyclic collection in the loop) or ``default``;
    ``FORCETRACE_PRIORITY`` = ``fifo``, ``nice``, ``auto`` (``fifo`` where allowed, else
    none, the dashboard too at the lowest real-time priority: what the launcher passes on
    for one lockstep run at a time, forcetrace.launcher.lockstep_priority) or ``none``
    (default: in real time ``fifo`` where allowed, else ``nice``; in lockstep none);
    ``FORCETRACE_AFFINITY`` =
    ``service:cpu+cpu,...`` pins it."""
    mode = os.environ.get("FORCETRACE_GC", "freeze")
    if mode == "freeze":
        gc.collect()
        gc.freeze()
    elif mode == "off":
        gc.collect()
        gc.freeze()
        gc.disable()
    set_timer_slack()
    prio = os.environ.get("FORCETRACE_PRIORITY", "")
    # "auto" raises the dashboard too (below the loop, above the rest of the machine): at
    # the normal priority beside three SCHED_FIFO services it took >10 s to start
    raise_it = service in CRITICAL_SERVICES or (prio == "auto" and service == "dashboard")
    if raise_it and prio != "none" and (prio or realtime):
        # the default in real time: SCHED_FIFO where allowed, else nice, else as it is;
        # "auto" (the launcher's in lockstep): SCHED_FIFO where allowed, else as it is
        kinds = ["fifo"] if prio == "auto" else [prio] if prio else ["fifo", "nice"]
        done = next((k for k in kinds if raise_priority(k, service)), None)
        if done is None and prio == "auto":
            log.info("%s: SCHED_FIFO not allowed: the normal priority", service)
        elif done is None:
            log.warning(
                "%s: real-time priority not allowed (%s): it runs at the normal priority, "
                "so a busy machine delays its loop", service, "/".join(kinds),
            )  # fmt: skip
        else:
            log.info("%s: priority %s", service, done)
    pin_process(service)


def affinity_cpus(spec: str, service: str) -> set[int] | None:
    """The CPUs an affinity ``spec`` (``FORCETRACE_AFFINITY``'s ``service:cpu+cpu,...``)
    gives ``service``, None if it names none; ValueError naming a bad item of it."""
    for item in filter(None, spec.split(",")):
        name, _, cpus = item.partition(":")
        if name == service and cpus:
            try:
                return {int(c) for c in cpus.split("+")}
            except ValueError:
                raise ValueError(f"{item!r}: CPUs must be integers joined by '+'") from None
    return None


def shares_cpu(a: str, b: str, spec: str | None = None) -> bool:
    """Whether the affinity ``spec`` (None: ``FORCETRACE_AFFINITY``) pins services ``a`` and
    ``b`` to a CPU in common (False where either is not pinned)."""
    spec = os.environ.get("FORCETRACE_AFFINITY", "") if spec is None else spec
    try:
        ca, cb = affinity_cpus(spec, a), affinity_cpus(spec, b)
    except ValueError:
        return False
    return ca is not None and cb is not None and bool(ca & cb)


def spin_wait(scenario: Scenario, service: str, sender: str | None) -> float:
    """How long [s] ``service`` polls for ``sender``'s next message before it blocks:
    ``run.spin_wait`` in lockstep, where a blocked thread's wake-up costs ~0.1-0.4 ms per
    hop on a loaded 2-core machine; 0 in real time (the clock paces the loop, and a poll
    would take the CPU from the dashboard or a viewer on the same machine) and where the
    two share a CPU (the poll would take it from the very sender it waits for)."""
    if scenario.mode != "lockstep" or (sender is not None and shares_cpu(service, sender)):
        return 0.0
    return float(scenario.run.spin_wait)


def pin_process(service: str) -> None:
    """Pin this process's calling (main) thread to the CPUs ``FORCETRACE_AFFINITY``
    (``service:cpu+cpu,...``) gives ``service`` (the launcher sets a default:
    forcetrace.launcher.default_affinity). Zenoh's threads, started with the session before,
    keep the process's CPUs: pinning them too measured no gain (docs/results.md)."""
    spec = os.environ.get("FORCETRACE_AFFINITY", "")
    try:
        cpus = affinity_cpus(spec, service)
        if cpus is not None:
            os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as exc:
        log.warning("%s: FORCETRACE_AFFINITY %r not applied: %s", service, spec, exc)


def serve(node: NodeBase) -> int:
    """Run a node until it ends or is stopped; save its record and close it."""
    node.install_signal_handlers()
    try:
        # inside the try: a stop that comes while the process is tuned (a collection can
        # take a while) still closes the node, its viewer server and session with it
        tune_process(node.service, node.cfg.scenario.mode == "realtime")
        node.stage = "running"
        log.info("%s: running", node.service)
        return node.run()  # type: ignore[attr-defined, no-any-return]
    except NodeStop:
        return node.exit_code
    except ServiceError as exc:  # the structured cause, for the launcher (no log parsing)
        if node.cause is None:
            node.note_cause(exc.reason, exc.who, exc.kind)
        raise
    finally:
        # a stop that comes as the loop ends (the launcher's, once the trace is done) must
        # not cut the record short: once ``saving`` is set a signal raises nothing
        while True:
            try:
                node.saving = True
                node.stop_event.set()
                if threading.current_thread() is threading.main_thread():
                    signal.signal(signal.SIGTERM, signal.SIG_IGN)
                    signal.signal(signal.SIGINT, signal.SIG_IGN)
                break
            except NodeStop:  # raised before ``saving`` was set
                continue
        node.save_record()
        node.close()


# s polled (yielding the CPU) before a real-time tick: 0 by default, a plain sleep, whose
# 50-250 us overshoot (p50-p99 on a 2-vCPU VM) is well inside the servo's half period
SLEEP_MARGIN_S = float(os.environ.get("FORCETRACE_SLEEP_MARGIN", "0"))


def wait_until(t_mono: float) -> None:
    """Sleep until ``time.monotonic()`` reaches ``t_mono``, the last SLEEP_MARGIN_S polled
    (yielding the CPU): a sleep overshoots by 50-250 us on this kind of VM (p50-p99,
    measured), a poll by ~0-100 us."""
    delay = t_mono - time.monotonic() - SLEEP_MARGIN_S
    if delay > 0:
        time.sleep(delay)
    while time.monotonic() < t_mono:
        os.sched_yield()


def die_with_parent() -> None:
    """In a child before exec (``preexec_fn``): it gets SIGTERM when its parent dies
    (PR_SET_PDEATHSIG), so a killed launcher or dashboard leaves no orphan."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:  # pragma: no cover - not Linux
        pass
