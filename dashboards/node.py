"""The dashboard node: Zenoh telemetry in, Rerun out (spawn / connect / serve / save).

    python -m dashboards --namespace forcetrace/panda --scenario dome_arc [--spawn]
        [--viewer-url rerun+http://127.0.0.1:9876/proxy] [--serve] [--save recording.rrd]

Without a mode flag it spawns a native viewer where a display exists, else serves the web
viewer and logs its URL. Rerun's usage analytics are off (RERUN_ANALYTICS=0) unless the
environment says otherwise.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import subprocess
import sys
import threading
import time
import urllib.parse
from collections import deque
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from common.config import load_scenario
from common.errors import ForcetraceError, MessageError, ServiceError
from common.keys import Keys, default_namespace, unpack_telemetry
from common.messages import ControllerStatus, Estimate, GroundTruth, PathMsg, RobotState
from common.node import (
    NodeBase,
    NodeConfig,
    build_parser,
    die_with_parent,
    pin_process,
    query_bulk,
    serve,
    setup_logging,
)
from common.transport import free_port, require_auth, zenoh_args_from
from dashboards.live import DashboardCore

log = logging.getLogger(__name__)
os.environ.setdefault("RERUN_ANALYTICS", "0")

IDLE_FLUSH_S = 0.3  # s without telemetry after which the buffered rows are sent
# s of wall time between flushes while telemetry flows (a flush's cost is mostly per call: on
# a replay of dome_real, Rerun's columns and sends cost 240 us a telemetry tick flushed every
# 25 states, 41 us every 200), and the most robot states held between two
FLUSH_S = 0.5
FLUSH_MAX_STATES = 250
SERVER_START_S = 20.0  # s the web viewer's server may take to say it listens (a loaded machine)
# its line saying so: "Listening for gRPC connections on ... rerun+http://HOST:PORT/relay"
SERVER_LISTENING = re.compile(r"Listening for gRPC connections.*?rerun\+https?://[^/\s`]+/(\w+)")
TYPES = {
    "state": RobotState,
    "truth": GroundTruth,
    "estimate": Estimate,
    "status": ControllerStatus,
}


class DashboardNode(NodeBase):
    service = "dashboard"

    def __init__(self, cfg: NodeConfig, args: argparse.Namespace) -> None:
        super().__init__(cfg)
        self.rec = rr.RecordingStream("forcetrace", recording_id=cfg.namespace)
        sinks: list = []
        if args.save:
            sinks.append(rr.FileSink(args.save))
        url = None
        self.server: subprocess.Popen[str] | None = None
        if args.serve:
            url = self._serve_web(args)
        if args.spawn:
            rr.spawn(connect=False, port=args.grpc_port or 9876)
            url = f"rerun+http://127.0.0.1:{args.grpc_port or 9876}/proxy"
        if args.viewer_url:
            url = args.viewer_url
        if url:
            sinks.append(rr.GrpcSink(url))
        if sinks:
            self.rec.set_sinks(*sinks)
        self.core = DashboardCore(cfg.scenario, self.rec, flush_every=FLUSH_MAX_STATES)
        self._sub = self.session.declare_subscriber(
            self.keys.telemetry_all, zenoh.handlers.RingChannel(256)
        )
        self.track(self._sub.undeclare)
        self.prefix = self.keys.telemetry("")

    def _try_path(self) -> None:
        """The path from the planner's queryable (chunked: common.bulk)."""
        payload = query_bulk(self.session, self.keys.path, timeout_s=1.0)
        if payload is not None:
            try:
                self.core.on_path(PathMsg.decode(payload))
            except MessageError as exc:
                log.warning("bad path message: %s", exc)

    def run(self) -> int:
        last_path_try = 0.0
        last_sample = math.inf
        last_flush = time.monotonic()
        try:
            while not self.stop_event.is_set():
                if self.core.path is None and time.monotonic() - last_path_try > 0.5:
                    last_path_try = time.monotonic()
                    self._try_path()
                sample = self._sub.try_recv()
                if sample is None:
                    if time.monotonic() - last_sample > IDLE_FLUSH_S:
                        self.core.flush()  # the stream paused (run ended): show what is held
                        last_sample = math.inf
                    time.sleep(0.005)
                    continue
                last_sample = time.monotonic()
                if last_sample - last_flush >= FLUSH_S:
                    self.core.flush()
                    last_flush = last_sample
                topic = str(sample.key_expr)[len(self.prefix) :]
                cls = TYPES.get(topic)
                if cls is None:
                    continue
                try:
                    payloads = unpack_telemetry(sample.payload.to_bytes())
                except MessageError as exc:
                    log.warning("dropped bad %s telemetry: %s", topic, exc)
                    continue
                handle = getattr(self.core, f"on_{topic}")
                for payload in payloads:
                    try:
                        msg = cls.decode(payload)
                    except MessageError as exc:
                        log.warning("dropped bad %s telemetry: %s", topic, exc)
                        continue
                    handle(msg)
                    self.last_tick = msg.tick
        finally:
            self.core.flush()
            self.rec.flush()
            log.info("dashboard stops: logged %s", self.core.counts)
        return 0

    def _serve_web(self, args: argparse.Namespace) -> str:
        """Rerun's gRPC proxy and web viewer as a child process bound to ``--bind`` (default
        loopback: the SDK's own servers listen on every interface); returns the proxy's URL
        the recording streams to."""
        grpc_port = args.grpc_port or free_port()
        web_port = args.web_port or 9090
        exe = rerun_binary()
        cmd = [exe, "--serve-web", "--bind", args.bind, "--port", str(grpc_port),
               "--web-viewer-port", str(web_port), "--server-memory-limit", "512MiB"]  # fmt: skip
        env = dict(os.environ, RERUN_ANALYTICS="0")
        self.server = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            preexec_fn=die_with_parent, env=env, text=True, errors="replace",
        )  # fmt: skip
        self.track(self._stop_server)
        endpoint = self._server_endpoint()
        host = "127.0.0.1" if args.bind in ("127.0.0.1", "0.0.0.0", "::") else args.bind
        self.grpc_url = f"rerun+http://{host}:{grpc_port}/{endpoint}"
        log.info("web viewer: http://%s:%s/?url=%s", host, web_port,
                 urllib.parse.quote(self.grpc_url, safe=""))  # fmt: skip
        return self.grpc_url

    def _server_endpoint(self) -> str:
        """Wait until the viewer's server says it listens for gRPC (a viewer opened before
        fails to fetch and does not retry), and return the endpoint it names (``relay``
        in Rerun 0.47, ``proxy`` before). Its output is drained for good by a thread (the
        last lines kept for an error); a server that exits first is a ServiceError."""
        assert self.server is not None and self.server.stdout is not None
        found: list[str] = []
        ended: list[bool] = []
        ready = threading.Event()
        self._server_tail: deque[str] = deque(maxlen=20)

        def drain(stream: Any) -> None:
            for line in stream:
                self._server_tail.append(line.rstrip())
                m = SERVER_LISTENING.search(line)
                if m and not ready.is_set():
                    found.append(m.group(1))
                    ready.set()
            ended.append(True)
            ready.set()  # the server's output ended: it exited (or is exiting)

        threading.Thread(target=drain, args=(self.server.stdout,), daemon=True).start()
        ready.wait(SERVER_START_S)
        if found:
            return found[0]
        if ended:  # its output closed at its exit: the exit status follows within moments
            try:
                self.server.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        if self.server.poll() is not None:
            raise ServiceError(
                f"dashboard: the web viewer's server ({self.server.args[0]}) exited "
                f"{self.server.returncode}: {' | '.join(self._server_tail)}",
                kind="viewer",
            )
        log.warning("the web viewer's server did not say it listens within %.0f s; "
                    "assuming its gRPC endpoint is /proxy", SERVER_START_S)  # fmt: skip
        return "proxy"

    def _stop_server(self) -> None:
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.server.kill()


def rerun_binary() -> str:
    """The Rerun viewer's own binary (rerun-sdk's ``rerun_cli`` package), not the ``rerun``
    console script: that script runs the binary as a child of its own, which a stopped or
    killed dashboard would leave behind serving its ports."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return str(Path(sys.executable).parent / "rerun")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("dashboard", __doc__ or "", auto_mode=True)
    parser.add_argument("--spawn", action="store_true", help="spawn a native viewer")
    parser.add_argument("--viewer-url", default=None, help="gRPC URL of a running viewer")
    parser.add_argument("--serve", action="store_true", help="serve the web viewer")
    parser.add_argument("--save", default=None, metavar="FILE.rrd")
    parser.add_argument("--grpc-port", type=int, default=0)
    parser.add_argument("--web-port", type=int, default=0)
    parser.add_argument(
        "--bind", default="127.0.0.1",
        help="the address the web viewer and its gRPC proxy listen on (--serve; default "
        "loopback only: 0.0.0.0 to share the view on the network)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    setup_logging(args.log_level, "dashboard")
    pin_process("dashboard")  # off the controller's CPU in a local run (FORCETRACE_AFFINITY)
    if not (args.spawn or args.viewer_url or args.serve or args.save):
        args.spawn = bool(os.environ.get("DISPLAY"))
        args.serve = not args.spawn
    scenario = load_scenario(args.scenario, args.set)
    ns = args.namespace or default_namespace(scenario.robot.name)
    zargs = zenoh_args_from(args)
    try:
        require_auth(zargs, "the dashboard")
    except ForcetraceError as exc:
        parser.exit(2, f"dashboard: error: {exc}\n")
    cfg = NodeConfig(scenario=scenario, zenoh=zargs, namespace=Keys(ns).namespace)
    return serve(DashboardNode(cfg, args))
