"""Rerun's web viewer and its gRPC relay as a child process, loopback only by default.

Whoever starts it owns it: ``forcetrace demo`` starts one before the run and keeps it up after
the run ends (a page open on it keeps the whole run, with no "Data source failed" when the
dashboard that fed it exits); ``python -m dashboards --serve`` starts its own and keeps it
up after its run's stop until Ctrl-C (``--linger``). The recording streams to ``grpc_url``;
a browser opens ``page_url``.

    with WebViewer(web_port=9090, grpc_port=9876) as viewer:
        print(viewer.page_url)
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from common.errors import ServiceError
from common.node import die_with_parent
from common.transport import free_port

log = logging.getLogger(__name__)

SERVER_START_S = 20.0  # s the web viewer's server may take to say it listens (a loaded machine)
# its line saying so: "Listening for gRPC connections on ... rerun+http://HOST:PORT/relay"
SERVER_LISTENING = re.compile(r"Listening for gRPC connections.*?rerun\+https?://[^/\s`]+/(\w+)")
# and its page's: "Hosting a web-viewer at http://HOST:PORT" (a busy port ends it after the
# gRPC line: "Error: Failed to create server: Address already in use")
PAGE_HOSTED = re.compile(r"Hosting a web-viewer at")
# Rerun's log lines carry ANSI colours; its level is the word after the timestamp
ANSI = re.compile(r"\x1b\[[0-9;]*m")
MEMORY_LIMIT = "512MiB"  # the relay's history for a page opened late (oldest dropped beyond)


def add_web_viewer_args(
    parser: argparse.ArgumentParser, web_port: int, grpc_port: int, linger_default: str
) -> None:
    """The web viewer's flags (``--web-port``, ``--grpc-port``, ``--bind``, ``--linger``) on
    a command that serves one; ``linger_default`` says what happens without ``--linger``."""
    parser.add_argument("--web-port", type=int, default=web_port, help="the web viewer's page")
    parser.add_argument(
        "--grpc-port", type=int, default=grpc_port,
        help="the web viewer's gRPC relay (0: a free port)",
    )  # fmt: skip
    parser.add_argument(
        "--bind", default="127.0.0.1",
        help="the address the web viewer and its relay listen on (default loopback only: "
        "0.0.0.0 shares them on the network)",
    )  # fmt: skip
    parser.add_argument(
        "--linger",
        type=float,
        default=None,
        metavar="S",
        help=f"seconds the web viewer keeps the run after it ends (default: {linger_default})",
    )


def rerun_binary() -> str:
    """The Rerun viewer's own binary (rerun-sdk's ``rerun_cli`` package), not the ``rerun``
    console script: that script runs the binary as a child of its own, which a stopped or
    killed owner would leave behind serving its ports."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return str(Path(sys.executable).parent / "rerun")


def server_endpoint(
    server: subprocess.Popen[str], tail: deque[str], on_line: Callable[[str], None] | None = None
) -> str:
    """Wait until the viewer's server says it listens for gRPC and hosts its page (a page
    opened before fails to fetch and does not retry) and return the gRPC endpoint it names
    (``relay`` in Rerun 0.47, ``proxy`` before). Its output is drained for good by a thread
    (the last lines kept in ``tail``, each passed to ``on_line``); a server that exits first
    (a port in use) is a ServiceError with its last lines."""
    assert server.stdout is not None
    found: list[str] = []
    hosted: list[bool] = []
    ended: list[bool] = []
    ready = threading.Event()

    def drain(stream: IO[str]) -> None:
        for raw in stream:
            line = ANSI.sub("", raw.rstrip())
            tail.append(line)
            if on_line is not None:
                on_line(line)
            m = SERVER_LISTENING.search(line)
            if m and not found:
                found.append(m.group(1))
            if PAGE_HOSTED.search(line):
                hosted.append(True)
            if found and hosted:
                ready.set()
        ended.append(True)
        ready.set()  # the server's output ended: it exited (or is exiting)

    threading.Thread(target=drain, args=(server.stdout,), daemon=True).start()
    ready.wait(SERVER_START_S)
    if ended:  # its output closed at its exit: the exit status follows within moments
        try:
            server.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass
    if server.poll() is not None:
        errors = [line for line in tail if line.startswith("Error")]
        said = " | ".join(errors) if errors else " | ".join(tail)
        raise ServiceError(
            f"the web viewer's server ({server.args[0]}) exited {server.returncode}: {said} "
            "(--web-port / --grpc-port choose other ports)",
            kind="viewer",
        )
    if not (found and hosted):
        log.warning("the web viewer's server did not say it listens and hosts its page within "
                    "%.0f s; assuming its gRPC endpoint is /%s", SERVER_START_S,
                    found[0] if found else "proxy")  # fmt: skip
    return found[0] if found else "proxy"


def _log_server_line(line: str) -> None:
    """The server's own warnings and errors in our log; the rest at DEBUG."""
    level = logging.DEBUG
    if " WARN " in line:
        level = logging.WARNING
    elif " ERROR " in line:
        level = logging.ERROR
    log.log(level, "web viewer's server: %s", line)


class WebViewer:
    """Rerun's ``--serve-web``: the page on ``web_port``, the gRPC relay on ``grpc_port``
    (0: a free one), both bound to ``bind`` (loopback unless told otherwise)."""

    def __init__(self, bind: str = "127.0.0.1", grpc_port: int = 0, web_port: int = 9090) -> None:
        self.bind = bind
        self.grpc_port = grpc_port or free_port()
        self.web_port = web_port or free_port(exclude={self.grpc_port})
        self.server: subprocess.Popen[str] | None = None
        self.tail: deque[str] = deque(maxlen=20)
        self.grpc_url = ""
        self.page_url = ""

    def start(self) -> WebViewer:
        """Spawn the server (it dies with this process) and wait until it listens."""
        cmd = [rerun_binary(), "--serve-web", "--bind", self.bind,
               "--port", str(self.grpc_port), "--web-viewer-port", str(self.web_port),
               "--server-memory-limit", MEMORY_LIMIT]  # fmt: skip
        env = dict(os.environ, RERUN_ANALYTICS=os.environ.get("RERUN_ANALYTICS", "0"))
        self.server = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            preexec_fn=die_with_parent, env=env, text=True, errors="replace",
        )  # fmt: skip
        try:
            endpoint = server_endpoint(self.server, self.tail, _log_server_line)
        except BaseException:
            self.stop()
            raise
        host = "127.0.0.1" if self.bind in ("127.0.0.1", "0.0.0.0", "::") else self.bind
        self.grpc_url = f"rerun+http://{host}:{self.grpc_port}/{endpoint}"
        quoted = urllib.parse.quote(self.grpc_url, safe="")
        self.page_url = f"http://{host}:{self.web_port}/?url={quoted}"
        return self

    @property
    def alive(self) -> bool:
        return self.server is not None and self.server.poll() is None

    def stop(self) -> None:
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait()

    def hold(self, linger_s: float | None, stdin: IO[str] | None = None) -> None:
        """Keep serving (in the main thread) until Ctrl-C or SIGTERM, a line on ``stdin``
        (a terminal's Enter; None: not read), ``linger_s`` [s] (None: no limit), or the
        server's own exit (named in the log); the signals' handlers are restored after."""
        deadline = time.monotonic() + linger_s if linger_s is not None else float("inf")
        stopped: list[int] = []
        old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        for sig in old:
            signal.signal(sig, lambda signum, _frame: stopped.append(signum))
        try:
            while not stopped and time.monotonic() < deadline:
                if not self.alive:
                    log.warning("the web viewer's server exited (%s): %s",
                                self.server.returncode if self.server else None,
                                " | ".join(self.tail))  # fmt: skip
                    return
                if stdin is not None and select.select([stdin], [], [], 0.1)[0]:
                    stdin.readline()
                    return
                if stdin is None:
                    time.sleep(0.1)
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def __enter__(self) -> WebViewer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
