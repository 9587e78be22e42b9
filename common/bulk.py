"""Messages of any size over a transport that drops what does not fit in one batch.

Zenoh's low-latency transport does not fragment: a message over ~64 KiB is dropped without a
word. Anything big (a path of 10^5 points is 5.6 MB) is therefore sent as numbered chunks of
at most ``CHUNK_BYTES``, each a small msgpack map validated on decode, and reassembled by the
receiver; a payload is only handed on when every chunk of it arrived and its length matches.

    for part in split(payload): publisher.put(part)        # or query.reply(key, part)
    asm = Reassembler()
    whole = asm.add(part_bytes)                             # None until complete
"""

from __future__ import annotations

import hashlib
from typing import Any

import msgpack

from common.errors import MessageError

CHUNK_BYTES = 32_000  # payload bytes per chunk: well inside one 64 KiB batch with headers
MAX_CHUNKS = 20_000  # 640 MB at most: a bound on what a receiver buffers
_KEYS = {"_t", "id", "i", "n", "size", "data"}


def split(payload: bytes, chunk_bytes: int = CHUNK_BYTES) -> list[bytes]:
    """``payload`` as encoded chunks (one at least, even for an empty payload)."""
    digest = hashlib.blake2b(payload, digest_size=8).hexdigest()
    n = max(1, -(-len(payload) // chunk_bytes))
    if n > MAX_CHUNKS:
        raise MessageError("Chunk", "n", f"{n} chunks exceed the limit of {MAX_CHUNKS}")
    return [
        msgpack.packb(
            {
                "_t": "Chunk",
                "id": digest,
                "i": i,
                "n": n,
                "size": len(payload),
                "data": payload[i * chunk_bytes : (i + 1) * chunk_bytes],
            },
            use_bin_type=True,
        )  # fmt: skip
        for i in range(n)
    ]


def decode_chunk(raw_bytes: bytes) -> dict[str, Any]:
    """One chunk, fully validated (MessageError naming the field otherwise)."""
    try:
        raw = msgpack.unpackb(raw_bytes, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError("Chunk", "<payload>", f"not valid msgpack ({exc})") from None
    if not isinstance(raw, dict) or raw.get("_t") != "Chunk":
        raise MessageError("Chunk", "_t", "not a chunk")
    if set(raw) != _KEYS:
        raise MessageError("Chunk", "<fields>", f"fields must be {sorted(_KEYS)}")
    if not isinstance(raw["id"], str) or len(raw["id"]) != 16:
        raise MessageError("Chunk", "id", "must be a 16-character digest")
    for name in ("i", "n", "size"):
        if type(raw[name]) is not int or raw[name] < 0:
            raise MessageError("Chunk", name, f"must be an int >= 0, got {raw[name]!r}")
    if not 1 <= raw["n"] <= MAX_CHUNKS or raw["i"] >= raw["n"]:
        raise MessageError("Chunk", "i", f"chunk {raw['i']} of {raw['n']} is out of range")
    if type(raw["data"]) is not bytes:
        raise MessageError("Chunk", "data", "must be bytes")
    return raw


class Reassembler:
    """Collects chunks (in any order, duplicates ignored) into whole payloads."""

    def __init__(self) -> None:
        self._parts: dict[str, dict[int, bytes]] = {}
        self._meta: dict[str, tuple[int, int]] = {}
        self.rejected = 0

    def add(self, raw_bytes: bytes) -> bytes | None:
        """Add one chunk; the whole payload once its last chunk arrived, else None.
        A malformed chunk raises MessageError (and counts in ``rejected``)."""
        try:
            c = decode_chunk(raw_bytes)
        except MessageError:
            self.rejected += 1
            raise
        key, meta = c["id"], (c["n"], c["size"])
        if self._meta.setdefault(key, meta) != meta:
            self.rejected += 1
            raise MessageError("Chunk", "n", "chunks of one payload disagree on its size")
        parts = self._parts.setdefault(key, {})
        parts[c["i"]] = c["data"]
        if len(parts) < c["n"]:
            return None
        whole = b"".join(parts[i] for i in range(c["n"]))
        del self._parts[key], self._meta[key]
        if len(whole) != c["size"] or hashlib.blake2b(whole, digest_size=8).hexdigest() != key:
            self.rejected += 1
            raise MessageError("Chunk", "data", "the reassembled payload does not match its digest")
        return whole
