"""Per-tick input channels for the nodes' loops.

Each input is a Zenoh subscriber with a FIFO channel handler: the node's loop blocks in
``recv`` on the input it needs next (Zenoh's threads never run Python code, and a local
delivery costs ~1 us instead of ~11 us for a Python callback plus a queue hand-over,
measured). ``recv`` is interrupted by signals: a node stops by a signal raising
:class:`NodeStop` (see :mod:`common.node`). A payload that fails to decode is dropped,
counted and logged, never applied.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

import zenoh

from common.errors import MessageError, NodeStop
from common.messages import Message

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)
CHANNEL_CAPACITY = 4096
RING_CAPACITY = 1024
DRAIN_DECODE = 64  # payloads a real-time drain decodes at most (the newest)


class _Input(Generic[M]):
    """What every input shares: decode into ``cls`` on the node's own thread; a payload that
    fails is dropped, counted (``dropped``) and logged at most once a second."""

    def __init__(self, key: str, cls: type[M]) -> None:
        self.key = key
        self.cls = cls
        self.dropped = 0
        self.bad_log = RateLimitedLog(log, f"dropped messages on {key} that failed to decode")

    def _decode_payload(self, payload: bytes) -> M | None:
        try:
            return self.cls.decode(payload)
        except MessageError as exc:
            self.dropped += 1
            self.bad_log.add(str(exc))
            return None


class Channel(_Input[M]):
    """One subscribed topic, decoded into ``cls`` on the node's own thread."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[M],
        track: Callable[[Callable[[], None]], None],
        ring: bool = False,
        spin_s: float = 0.0,
    ) -> None:
        """``ring``: a ring buffer that drops the oldest when full (real time) instead of a
        FIFO, which applies back-pressure to the whole session's receive path when full.
        ``spin_s``: ``recv`` polls for up to this long (yielding the CPU between polls)
        before it blocks: a blocked thread's wake-up costs ~0.1-0.4 ms per hop on a loaded
        2-core machine, a poll a few microseconds."""
        super().__init__(key, cls)
        self.spin_s = spin_s
        handler = (
            zenoh.handlers.RingChannel(RING_CAPACITY)
            if ring
            else zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)
        )
        self._sub = session.declare_subscriber(key, handler)
        track(self._sub.undeclare)
        self.latest: M | None = None

    def _decode(self, sample: zenoh.Sample) -> M | None:
        msg = self._decode_payload(sample.payload.to_bytes())
        if msg is None:
            return None
        if self.latest is None or msg.tick >= self.latest.tick:
            self.latest = msg
        return msg

    def recv(self) -> M:
        """Block until the next valid message."""
        while True:
            sample = None
            if self.spin_s > 0.0:
                t_end = time.perf_counter() + self.spin_s
                while True:
                    try:
                        sample = self._sub.try_recv()
                    except zenoh.ZError:
                        raise NodeStop from None
                    if sample is not None or time.perf_counter() > t_end:
                        break
                    os.sched_yield()
            try:
                if sample is None:
                    sample = self._sub.recv()
            except zenoh.ZError:  # the subscriber was undeclared: the node is closing
                raise NodeStop from None
            msg = self._decode(sample)
            if msg is not None:
                return msg

    def try_recv(self) -> M | None:
        sample = self._sub.try_recv()
        return None if sample is None else self._decode(sample)

    overwritten = 0  # payloads a drain skipped undecoded (more than DRAIN_DECODE queued)

    def drain(self) -> M | None:
        """Consume everything queued; return the newest message (or the last one seen).
        Only the newest DRAIN_DECODE payloads are decoded: under a flood or an overloaded
        machine the older ones are skipped and counted (``overwritten``), so a backlog costs
        no more CPU than a ring of that size, yet every payload is accounted for (the ring
        holds RING_CAPACITY: Zenoh overwrites uncounted only beyond that)."""
        pending = []
        while (sample := self._sub.try_recv()) is not None:
            pending.append(sample)
        if len(pending) > DRAIN_DECODE:
            self.overwritten += len(pending) - DRAIN_DECODE
            pending = pending[-DRAIN_DECODE:]
        for sample in pending:
            self._decode(sample)
        return self.latest

    def wait_tick(self, tick: int) -> M:
        """Block until a message with ``tick`` (or a newer one) arrives; older ones are skipped."""
        latest = self.latest
        if latest is not None and latest.tick >= tick:
            return latest
        while True:
            msg = self.recv()
            if msg.tick >= tick:
                return msg


class StampedInbox(_Input[M]):
    """A subscribed topic whose samples are stamped on arrival (``time.time_ns``) by a short
    Zenoh callback (append to a bounded deque) and decoded later on the node's own thread.

    For the robot's command input in real time: the arrival stamp gives the State -> Command
    latency and tells a command that came in time from one that came late, although the
    robot's loop only looks at its inbox once per tick. When more than ``capacity`` samples
    wait, the oldest are overwritten and counted (``overwritten``), apart from payloads that
    fail to decode (``dropped``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[M],
        track: Callable[[Callable[[], None]], None],
        capacity: int = RING_CAPACITY,
    ) -> None:
        super().__init__(key, cls)
        self._q: deque[tuple[int, bytes]] = deque(maxlen=capacity)
        self._arrived = 0
        self._taken = 0
        self._sub = session.declare_subscriber(key, self._on_sample)
        track(self._sub.undeclare)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # on a Zenoh thread: stamp, queue
        self._q.append((time.time_ns(), sample.payload.to_bytes()))
        self._arrived += 1

    @property
    def overwritten(self) -> int:
        return self._arrived - self._taken - len(self._q)

    def take(self) -> list[tuple[int, M]]:
        """Every valid message that arrived since the last call, with its arrival stamp."""
        out: list[tuple[int, M]] = []
        q = self._q
        while q:
            try:
                t, payload = q.popleft()
            except IndexError:
                break
            self._taken += 1
            msg = self._decode_payload(payload)
            if msg is not None:
                out.append((t, msg))
        return out


class RateLimitedLog:
    """At most one warning per ``period_s`` for a recurring event, with the count since the
    last line and the newest detail (a flood of bad messages is one line a second)."""

    def __init__(self, logger: logging.Logger, what: str, period_s: float = 1.0) -> None:
        self.logger = logger
        self.what = what
        self.period_s = period_s
        self._last = -math.inf
        self._pending = 0
        self.total = 0

    def add(self, detail: str) -> None:
        self.total += 1
        self._pending += 1
        now = time.monotonic()
        if now - self._last >= self.period_s:
            self.logger.warning(
                "%s: %d (total %d), newest: %s", self.what, self._pending, self.total, detail
            )
            self._pending = 0
            self._last = now
