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
import time

import zenoh

from common.config import load_scenario
from common.errors import ForcetraceError, MessageError
from common.keys import Keys, default_namespace, unpack_telemetry
from common.messages import ControllerStatus, Estimate, GroundTruth, PathMsg, RobotState
from common.node import (
    BulkFetch,
    NodeBase,
    NodeConfig,
    build_parser,
    pin_process,
    serve,
    setup_logging,
)
from common.transport import require_auth, zenoh_args_from
from dashboards.viewer import WebViewer, add_web_viewer_args

log = logging.getLogger(__name__)
os.environ.setdefault("RERUN_ANALYTICS", "0")

IDLE_FLUSH_S = 0.3  # s without telemetry after which the buffered rows are sent
# s of wall time between flushes while telemetry flows (a flush's cost is mostly per call: on
# a replay of dome_real, Rerun's columns and sends cost 240 us a telemetry tick flushed every
# 25 states, 41 us every 200), and the most robot states held between two
FLUSH_S = 0.5
FLUSH_MAX_STATES = 250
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
        # subscribed before Rerun is loaded (1.3 s of imports here): the ring holds what comes
        # meanwhile, and a launcher waiting for a dashboard to run starts the robot at once
        self._sub = self.session.declare_subscriber(
            self.keys.telemetry_all, zenoh.handlers.RingChannel(256)
        )
        self.track(self._sub.undeclare)
        self.prefix = self.keys.telemetry("")
        self.announce("running")
        import rerun as rr

        from dashboards.live import DashboardCore

        self.rec = rr.RecordingStream("forcetrace", recording_id=cfg.namespace)
        sinks: list = []
        if args.save:
            sinks.append(rr.FileSink(args.save))
        url = None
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

    def _try_path(self, fetch: BulkFetch) -> bool:
        """The path from the planner (its queryable or its puts: common.node.BulkFetch);
        whether it came."""
        payload = fetch.poll(query_timeout_s=1.0)
        if payload is None:
            return False
        try:
            self.core.on_path(PathMsg.decode(payload))
        except MessageError as exc:
            log.warning("bad path message: %s", exc)
        return True

    def run(self) -> int:
        last_path_try = 0.0
        last_sample = math.inf
        last_flush = time.monotonic()
        fetch: BulkFetch | None = BulkFetch(self, self.keys.path, "path")
        try:
            while not self.stop_event.is_set():
                if fetch is not None and time.monotonic() - last_path_try > 0.5:
                    last_path_try = time.monotonic()
                    if self._try_path(fetch):
                        fetch.close()
                        fetch = None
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
            if fetch is not None:
                fetch.close()
            self.core.flush()
            self.rec.flush()
            log.info("dashboard stops: logged %s", self.core.counts)
        return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("dashboard", __doc__ or "", auto_mode=True)
    parser.add_argument("--spawn", action="store_true", help="spawn a native viewer")
    parser.add_argument("--viewer-url", default=None, help="gRPC URL of a running viewer")
    parser.add_argument("--serve", action="store_true", help="serve the web viewer")
    parser.add_argument("--save", default=None, metavar="FILE.rrd")
    add_web_viewer_args(
        parser, web_port=9090, grpc_port=0,
        linger_default="with --serve, until Ctrl-C; 0: it closes with the run",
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
    if not args.serve:
        return serve(DashboardNode(cfg, args))
    viewer = WebViewer(args.bind, args.grpc_port, args.web_port)
    try:
        viewer.start()
        log.info("web viewer: %s", viewer.page_url)
        args.viewer_url = viewer.grpc_url
        node = DashboardNode(cfg, args)
        code = serve(node)
        if node.run_ended and args.linger != 0 and viewer.alive:
            # the page keeps the whole run while its server lives: a server gone with the
            # run would leave it on "Data source failed"
            until = "until Ctrl-C" if args.linger is None else f"for {args.linger:.0f} s"
            log.info("the run ended: the web viewer keeps it at %s %s", viewer.page_url, until)
            viewer.hold(args.linger)
        return code
    finally:
        viewer.stop()
