"""What every service node shares: CLI, session, keys, liveliness, run control, shutdown."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from common.config import Scenario, load_scenario
from common.errors import ConfigError, ForcetraceError
from common.keys import Keys, default_namespace
from common.messages import RunControl
from common.transport import ZenohArgs, add_zenoh_args, open_session, zenoh_args_from

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeConfig:
    """Everything a service's ``main(cfg)`` needs."""

    scenario: Scenario
    zenoh: ZenohArgs
    namespace: str

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace)


def build_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--scenario", default="dome_arc", help="scenario file or built-in name")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override one scenario key, e.g. task.normal_update=false (repeatable)",
    )  # fmt: skip
    p.add_argument("--namespace", default=None, help="key prefix (default forcetrace/<robot>)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_zenoh_args(p)
    return p


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def parse_node_config(argv: list[str] | None, prog: str, description: str) -> NodeConfig:
    """Parse a service's CLI; a bad scenario exits 2 with the key named."""
    parser = build_parser(prog, description)
    args = parser.parse_args(argv)
    setup_logging(args.log_level, prog)
    try:
        scenario = load_scenario(args.scenario, args.set)
        keys = Keys(args.namespace or default_namespace(scenario.robot.name))
    except ConfigError as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")
    return NodeConfig(scenario=scenario, zenoh=zenoh_args_from(args), namespace=keys.namespace)


def run_main(main: Callable[[NodeConfig], int], argv: list[str] | None, prog: str, doc: str) -> None:
    cfg = parse_node_config(argv, prog, doc)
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


class NodeBase:
    """Session, liveliness token, stop flag (SIGINT/SIGTERM or RunControl stop), cleanup."""

    service = "node"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self.keys = cfg.keys
        self._own_session = session is None
        self.session = session if session is not None else open_session(cfg.zenoh)
        self.stop_event = threading.Event()
        self._undeclare: list[Callable[[], None]] = []
        token = self.session.liveliness().declare_token(self.keys.alive(self.service))
        self._undeclare.append(token.undeclare)
        sub = self.session.declare_subscriber(self.keys.run_control, self._on_run_control)
        self._undeclare.append(sub.undeclare)

    def _on_run_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = RunControl.decode(sample.payload.to_bytes())
        except ForcetraceError as exc:
            log.warning("%s: dropped bad run-control message: %s", self.service, exc)
            return
        if msg.command == "stop":
            self.stop_event.set()

    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self.session.declare_publisher(key, express=True)
        self._undeclare.append(pub.undeclare)
        return pub

    def track(self, undeclare: Callable[[], None]) -> None:
        self._undeclare.append(undeclare)

    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: object) -> None:
            log.info("%s: signal %d, stopping", self.service, signum)
            self.stop_event.set()

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, handler)
            signal.signal(signal.SIGTERM, handler)

    def close(self) -> None:
        """Undeclare everything (newest first), then close the session if we opened it."""
        while self._undeclare:
            fn = self._undeclare.pop()
            try:
                fn()
            except Exception as exc:  # undeclaring twice or after close
                log.debug("undeclare failed: %s", exc)
        if self._own_session:
            self.session.close()
