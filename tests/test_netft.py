"""The Net F/T RDT protocol: records and requests to the bit, a stream over loopback UDP
with its sequence checked, and a sensor that sends nothing or is not there named in time."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from common.netft import (
    RECORD,
    START,
    NetFTReader,
    NetFTStreamer,
    SensorError,
    pack_record,
    pack_request,
    parse_address,
    unpack_record,
    unpack_request,
)


def test_record_round_trip_in_counts() -> None:
    w = np.array([1.234567, -2.5, 10.0, 0.012345, -0.5, 0.25])
    data = pack_record(7, 9, w, 1e6, 1e6)
    assert len(data) == RECORD.size == 36
    seq, ft_seq, status, back = unpack_record(data, 1e6, 1e6)
    assert (seq, ft_seq, status) == (7, 9, 0)
    np.testing.assert_allclose(back, w, atol=1e-6)
    # big-endian, the header first: what the box puts on the wire
    assert pack_request(START) == bytes([0x12, 0x34, 0x00, 0x02, 0, 0, 0, 0])
    assert unpack_request(pack_request(START, 5)) == (START, 5)
    with pytest.raises(SensorError, match="header"):
        unpack_request(b"\x00\x00\x00\x02\x00\x00\x00\x00")
    with pytest.raises(SensorError, match="36"):
        unpack_record(data[:20])
    assert parse_address("netft://10.0.0.5") == ("10.0.0.5", 49152)
    assert parse_address("127.0.0.1:5000") == ("127.0.0.1", 5000)


def test_stream_over_udp_counts_lost_records() -> None:
    bench = NetFTStreamer("127.0.0.1", 0, 1e6, 1e6)
    reader = NetFTReader(f"netft://127.0.0.1:{bench.port}", 1e6, 1e6, timeout=2.0)
    import threading

    stop = threading.Event()

    def serve() -> None:
        k = 0
        while not stop.is_set():
            bench.poll()
            k += 1
            if k == 50:
                bench.seq += 3  # three records lost on the way
            bench.send(np.array([0.001 * k, 0, 5.0, 0, 0, 0]))
            time.sleep(0.001)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        reader.start()
        time.sleep(0.3)
        got = reader.take()
    finally:
        stop.set()
        reader.stop()
        th.join()
        bench.close()
    assert len(got) > 50
    assert reader.lost == 3
    assert all(abs(w[2] - 5.0) < 1e-6 for _, w in got)
    seqs = [s for s, _ in got]
    assert seqs == sorted(seqs)


def test_a_silent_sensor_is_named_within_its_timeout() -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # takes the request, never answers
    try:
        t0 = time.monotonic()
        reader = NetFTReader(f"netft://127.0.0.1:{silent.getsockname()[1]}", timeout=0.5)
        with pytest.raises(SensorError, match=r"no RDT record within 0.5 s"):
            reader.start()
        assert time.monotonic() - t0 < 2.0
    finally:
        silent.close()


def test_nothing_listening_is_named() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now: the kernel answers "port unreachable"
    reader = NetFTReader(f"netft://127.0.0.1:{port}", timeout=1.0)
    with pytest.raises(SensorError, match=f"127.0.0.1:{port}"):
        reader.start()
