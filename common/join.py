"""Joining messages of several topics by tick, for the nodes' loops.

All subscriptions of a node feed one queue (the Zenoh callbacks only enqueue bytes), so the
loop blocks on a single ``get``. Decoding happens on the node's thread; a payload that fails
to decode is dropped, counted and logged, never applied.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable

import zenoh

from common.errors import MessageError
from common.messages import Message

log = logging.getLogger(__name__)

KEEP_TICKS = 64  # how many ticks of history each topic keeps


class TickJoin:
    """Subscribes to ``topics`` ({name: (key, message class)}) and indexes them by tick."""

    def __init__(
        self,
        session: zenoh.Session,
        topics: dict[str, tuple[str, type[Message]]],
        track: Callable[[Callable[[], None]], None],
    ) -> None:
        self._queue: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._types = {name: cls for name, (_key, cls) in topics.items()}
        self.latest: dict[str, Message | None] = {name: None for name in topics}
        self._by_tick: dict[str, dict[int, Message]] = {name: {} for name in topics}
        self.dropped = 0
        for name, (key, _cls) in topics.items():
            sub = session.declare_subscriber(key, self._callback(name))
            track(sub.undeclare)

    def _callback(self, name: str) -> Callable[[zenoh.Sample], None]:
        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((name, sample.payload.to_bytes()))

        return on_sample

    def poll(self, timeout: float) -> tuple[str, Message, bool] | None:
        """Wait for one message: (topic, message, is_new_tick) or None on timeout/drop."""
        try:
            name, payload = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        try:
            msg = self._types[name].decode(payload)
        except MessageError as exc:
            self.dropped += 1
            log.warning("dropped a %s message that failed to decode (#%d): %s", name, self.dropped, exc)
            return None
        store = self._by_tick[name]
        fresh = msg.tick not in store
        store[msg.tick] = msg
        if len(store) > KEEP_TICKS:
            for t in sorted(store)[: len(store) - KEEP_TICKS]:
                del store[t]
        latest = self.latest[name]
        if latest is None or msg.tick >= latest.tick:
            self.latest[name] = msg
        return name, msg, fresh

    def at(self, name: str, tick: int) -> Message | None:
        return self._by_tick[name].get(tick)
