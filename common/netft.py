"""ATI Net F/T's Raw Data Transfer (RDT) protocol over UDP: the wrist F/T box's stream.

The client sends an 8-byte request to the box's UDP port 49152: ``uint16 header = 0x1234``,
``uint16 command`` (``START``: real-time streaming, ``STOP``), ``uint32 sample_count`` (0:
without end); the box answers each sample with a 36-byte record, ``uint32 rdt_sequence``,
``uint32 ft_sequence``, ``uint32 status`` (0: healthy), then Fx Fy Fz Tx Ty Tz as ``int32``
counts; all big-endian. Counts over ``counts_per_force`` (per N) and ``counts_per_torque``
(per N m) give the wrench; the box's own values are on its configuration page (ATI's default
1,000,000 each). ``rdt_sequence`` counts the UDP records sent, so a gap is a lost packet.

:class:`NetFTReader` is the driver side (a thread receiving into a queue the control loop
takes from), :class:`NetFTStreamer` the sensor side (the test bench serves the simulated
sensor with it, as the box would).
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from collections import deque

import numpy as np

from common.errors import ForcetraceError

log = logging.getLogger(__name__)

PORT = 49152
HEADER = 0x1234
STOP = 0x0000
START = 0x0002  # start high-speed real-time streaming
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
DEFAULT_COUNTS = 1_000_000.0


class SensorError(ForcetraceError):
    """The F/T sensor's stream is missing, malformed or unhealthy (names which)."""


def pack_request(command: int, samples: int = 0) -> bytes:
    return REQUEST.pack(HEADER, command, samples)


def unpack_request(data: bytes) -> tuple[int, int]:
    """(command, sample_count) of a request; SensorError if it is not one."""
    if len(data) != REQUEST.size:
        raise SensorError(f"RDT request of {len(data)} bytes (expected {REQUEST.size})")
    header, command, samples = REQUEST.unpack(data)
    if header != HEADER:
        raise SensorError(f"RDT request header {header:#06x} (expected {HEADER:#06x})")
    return command, samples


def pack_record(
    rdt_seq: int,
    ft_seq: int,
    wrench: np.ndarray,
    counts_per_force: float = DEFAULT_COUNTS,
    counts_per_torque: float = DEFAULT_COUNTS,
    status: int = 0,
) -> bytes:
    """One RDT record of ``wrench`` [N, N m] in counts (rounded, saturated to int32)."""
    scale = np.array([counts_per_force] * 3 + [counts_per_torque] * 3)
    counts = np.clip(np.rint(np.asarray(wrench, dtype=float) * scale), -(2**31), 2**31 - 1)
    return RECORD.pack(rdt_seq & 0xFFFFFFFF, ft_seq & 0xFFFFFFFF, status, *counts.astype(int))


def unpack_record(
    data: bytes,
    counts_per_force: float = DEFAULT_COUNTS,
    counts_per_torque: float = DEFAULT_COUNTS,
) -> tuple[int, int, int, np.ndarray]:
    """(rdt_sequence, ft_sequence, status, wrench [N, N m]) of one record."""
    if len(data) != RECORD.size:
        raise SensorError(f"RDT record of {len(data)} bytes (expected {RECORD.size})")
    rdt_seq, ft_seq, status, *counts = RECORD.unpack(data)
    scale = np.array([counts_per_force] * 3 + [counts_per_torque] * 3)
    return rdt_seq, ft_seq, status, np.asarray(counts, dtype=float) / scale


def parse_address(text: str) -> tuple[str, int]:
    """``netft://HOST[:PORT]`` or ``HOST[:PORT]`` -> (host, port)."""
    rest = text.removeprefix("netft://")
    host, _, port = rest.partition(":")
    if not host:
        raise SensorError(f"no host in the Net F/T address {text!r} (netft://HOST[:PORT])")
    try:
        return host, int(port) if port else PORT
    except ValueError:
        raise SensorError(f"bad port in the Net F/T address {text!r}") from None


class NetFTReader:
    """Streams from a Net F/T box: :meth:`start` asks for the stream and waits for the first
    record (SensorError naming the address after ``timeout`` s); :meth:`take` returns every
    record received since the last call, oldest first, as (rdt_sequence, wrench [N, N m]).
    ``lost``: records missing from the sequence; ``unhealthy``: records with a status bit."""

    def __init__(
        self,
        address: str,
        counts_per_force: float = DEFAULT_COUNTS,
        counts_per_torque: float = DEFAULT_COUNTS,
        timeout: float = 2.0,
    ) -> None:
        self.host, self.port = parse_address(address)
        self.address = address
        self.cpf, self.cpt = counts_per_force, counts_per_torque
        self.timeout = timeout
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.1)
        self._queue: deque[tuple[int, np.ndarray]] = deque(maxlen=10_000)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="netft", daemon=True)
        self.lost = 0
        self.unhealthy = 0
        self.received = 0
        self.last_rx = 0.0  # monotonic time of the newest record
        self._last_seq: int | None = None
        self.error = ""

    def start(self) -> None:
        try:
            self.sock.sendto(pack_request(START), (self.host, self.port))
        except OSError as exc:
            raise SensorError(f"Net F/T at {self.address}: {exc}") from exc
        self._thread.start()
        t_end = time.monotonic() + self.timeout
        while not self.received and time.monotonic() < t_end and not self.error:
            time.sleep(0.005)
        if self.error or not self.received:
            self.stop()
            raise SensorError(
                f"Net F/T at {self.address}: "
                + (self.error or f"no RDT record within {self.timeout:g} s (sensor.timeout)")
            )

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(64)
            except TimeoutError:
                continue
            except OSError as exc:  # e.g. ICMP port unreachable: nothing listens there
                self.error = f"{exc.strerror or exc}"
                if self._stop.wait(0.05):
                    return
                continue
            try:
                seq, _, status, wrench = unpack_record(data, self.cpf, self.cpt)
            except SensorError as exc:
                self.error = str(exc)
                continue
            if self._last_seq is not None:
                gap = (seq - self._last_seq) & 0xFFFFFFFF
                if 1 < gap < 2**31:
                    self.lost += gap - 1
            self._last_seq = seq
            if status:
                self.unhealthy += 1
            self.received += 1
            self.last_rx = time.monotonic()
            self._queue.append((seq, wrench))

    def take(self) -> list[tuple[int, np.ndarray]]:
        out = []
        while self._queue:
            out.append(self._queue.popleft())
        return out

    def stop(self) -> None:
        self._stop.set()
        try:
            self.sock.sendto(pack_request(STOP), (self.host, self.port))
        except OSError:
            pass
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self.sock.close()


class NetFTStreamer:
    """The sensor side: binds ``host:port`` (UDP), answers a START request by streaming to
    its sender; :meth:`send` puts one record out (nothing while no client asked)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = PORT,
        counts_per_force: float = DEFAULT_COUNTS,
        counts_per_torque: float = DEFAULT_COUNTS,
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.cpf, self.cpt = counts_per_force, counts_per_torque
        self.client: tuple[str, int] | None = None
        self.seq = 0
        self.ft_seq = 0

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def poll(self) -> None:
        """Handle the requests that came (START from a client, STOP)."""
        while True:
            try:
                data, sender = self.sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                command, _ = unpack_request(data)
            except SensorError as exc:
                log.warning("Net F/T bench: dropped a request: %s", exc)
                continue
            if command == START:
                self.client = sender
            elif command == STOP and sender == self.client:
                self.client = None

    def send(self, wrench: np.ndarray) -> None:
        self.ft_seq += 1
        if self.client is None:
            return
        self.seq += 1
        try:
            self.sock.sendto(pack_record(self.seq, self.ft_seq, wrench, self.cpf, self.cpt),
                             self.client)  # fmt: skip
        except OSError:
            self.client = None

    def close(self) -> None:
        self.sock.close()
