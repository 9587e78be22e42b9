"""Messages of any size: chunking, validation, and a 20 m path (10^5 points) over Zenoh."""

from __future__ import annotations

import dataclasses
import random
import time

import msgpack
import numpy as np
import pytest

from common.bulk import CHUNK_BYTES, Reassembler, split
from common.config import load_scenario
from common.errors import MessageError
from common.messages import PathMsg
from common.node import NodeConfig, query_bulk
from common.transport import ZenohArgs
from services.controller.node import ControllerNode, fetch_path
from services.planner.node import PlannerNode
from tests.test_zenoh_nodes import sessions


def test_split_and_reassemble_in_any_order() -> None:
    payload = bytes(random.Random(0).randbytes(5 * CHUNK_BYTES + 17))
    chunks = split(payload)
    assert len(chunks) == 6 and all(len(c) < 33_000 for c in chunks)
    shuffled = chunks[::-1] + chunks[:2]  # reversed, with duplicates
    asm = Reassembler()
    out = [asm.add(c) for c in shuffled]
    assert out[:5] == [None] * 5 and out[5] == payload
    assert Reassembler().add(split(b"")[0]) == b""


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(i=9), "i"),
        (lambda d: d.update(n=0), "i"),
        (lambda d: d.update(data="text"), "data"),
        (lambda d: d.update(id=5), "id"),
        (lambda d: d.update(extra=1), "<fields>"),
        (lambda d: d.pop("size"), "<fields>"),
    ],
)
def test_malformed_chunks_are_refused(mutate, field) -> None:
    raw = msgpack.unpackb(split(b"x" * 100)[0])
    mutate(raw)
    with pytest.raises(MessageError, match=field.replace("<", "").replace(">", "")):
        Reassembler().add(msgpack.packb(raw, use_bin_type=True))
    with pytest.raises(MessageError, match="msgpack|chunk"):
        Reassembler().add(b"\xc1garbage")


def test_a_tampered_chunk_fails_the_digest() -> None:
    chunks = split(b"a" * 70_000)
    raw = msgpack.unpackb(chunks[1])
    raw["data"] = b"b" * len(raw["data"])
    asm = Reassembler()
    asm.add(chunks[0])
    with pytest.raises(MessageError, match="digest"):
        asm.add(msgpack.packb(raw, use_bin_type=True)) or asm.add(chunks[2])
    assert asm.rejected == 1


def raster_points(length_m: float, width: float = 0.18, pitch: float = 0.0015) -> list:
    """A zig-zag polyline on a 0.2 m plate, about ``length_m`` long."""
    pts, y, sign = [], -width / 2, 1.0
    while True:
        pts.append((-sign * width / 2, y))
        pts.append((sign * width / 2, y))
        y += pitch
        sign = -sign
        if len(pts) / 2 * width >= length_m or y > width / 2:
            return pts


def test_a_20_m_path_of_100k_points_arrives_intact(namespace: str) -> None:
    sc = load_scenario("plate_line")
    sc = dataclasses.replace(
        sc, path=dataclasses.replace(sc.path, kind="polyline", points=tuple(raster_points(20.0)))
    )
    server, client = sessions()
    node = PlannerNode(NodeConfig(scenario=sc, zenoh=ZenohArgs(), namespace=namespace), server)
    try:
        expected = node.core.path.to_msg()
        assert len(expected.s) >= 100_000 and expected.s[-1] >= 20.0
        assert len(expected.encode()) > 5_000_000  # ~90x what one message may carry
        payload = None
        deadline = time.monotonic() + 30.0
        while payload is None and time.monotonic() < deadline:
            # as the controller does: ask again if a query came back short or found no
            # queryable yet (its declaration may not have reached the client)
            payload = query_bulk(client, node.keys.path, timeout_s=10.0)
            if payload is None:
                time.sleep(0.05)
        assert payload is not None
        got = PathMsg.decode(payload)
        assert np.array_equal(got.points, expected.points)
        assert np.array_equal(got.normals, expected.normals) and got.duration == expected.duration
    finally:
        node.close()
        client.close()
        server.close()


def test_a_path_whose_queryable_is_not_found_comes_by_a_put_the_heartbeat_asks_for(
    namespace: str,
) -> None:
    """Zenoh's query routing can miss a live queryable for a whole start (each get answered
    at once, empty): the controller's heartbeat then asks, the planner puts the path again,
    and the controller takes it from its subscription."""
    import threading

    sc = load_scenario("plate_line")
    server, client = sessions()
    planner = PlannerNode(NodeConfig(scenario=sc, zenoh=ZenohArgs(), namespace=namespace), server)
    planner.queryable.undeclare()  # the routing's miss: no get finds it
    ctl = ControllerNode(NodeConfig(scenario=sc, zenoh=ZenohArgs(), namespace=namespace), client)
    serving = threading.Thread(target=planner.run, daemon=True)
    serving.start()
    try:
        time.sleep(0.5)  # the planner's first put has gone by: only a second one can help
        assert query_bulk(client, planner.keys.path, timeout_s=0.5) is None
        t0 = time.monotonic()
        got = fetch_path(ctl, 10.0)
        assert time.monotonic() - t0 < 3.0  # the next beat's ask, one put (measured ~0.3 s)
        expected = planner.core.path.to_msg()
        assert np.array_equal(got.points, expected.points) and got.duration == expected.duration
        assert not ctl.wants  # asked no more
    finally:
        planner.stop_event.set()
        serving.join(2.0)
        ctl.close()
        planner.close()
        client.close()
        server.close()
