"""The ``forcetrace`` command line: argument parsing; each command is a function of
:mod:`forcetrace.commands`.

Exit codes: 0 success, 1 a run failed (a service died, a metric could not be computed),
2 a bad scenario or argument (before any process starts), 130 interrupted (Ctrl-C; the run
folder is still written).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from common.errors import ConfigError, ForcetraceError, Interrupted, PathError
from common.node import setup_logging
from common.security import SERVICE_ROLES
from common.transport import add_zenoh_args
from forcetrace import commands

log = logging.getLogger("forcetrace")


def _run_args(sp: argparse.ArgumentParser, scenario_default: str | None) -> None:
    """The arguments of every command that runs a scenario."""
    if scenario_default is None:
        sp.add_argument("scenario", help="scenario file or built-in name")
    else:
        sp.add_argument("scenario", nargs="?", default=scenario_default)
    sp.add_argument("--out", default=None, help="run folder (default runs/<name>-<time>)")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sp.add_argument("--namespace", default=None, help="zenoh key prefix")
    sp.add_argument("--log-level", default="INFO")
    sp.add_argument("--service-log-level", default="INFO")
    sp.add_argument("--no-report", action="store_true", help="skip the plots and report.md")
    sp.add_argument("--no-dashboard", action="store_true", help="no recording.rrd")
    add_zenoh_args(sp)


def _add_run(sub: Any) -> None:
    r = sub.add_parser("run", help="run a scenario with every service as its own process")
    _run_args(r, None)
    r.add_argument("--inprocess", action="store_true", help="same cores, one process, no Zenoh")
    r.add_argument(
        "--remote", action="append", default=[], choices=list(SERVICE_ROLES), metavar="SERVICE",
        help="a service started elsewhere (another host, joining through --connect): "
        "not spawned, waited for and supervised (repeatable)",
    )  # fmt: skip
    r.add_argument("--robot", choices=("sim", "franka"), default="sim",
                   help="the robot side: robot_sim, or a real Franka (or franky-sim) through "
                   "the franka driver (real time)")  # fmt: skip
    r.add_argument("--robot-address", default="", help="the arm's FCI address (robot.address)")
    r.add_argument("--ft", default="", metavar="netft://HOST[:PORT]|robot",
                   help="the wrist sensor: a Net F/T box, or the arm's own estimate")  # fmt: skip
    r.add_argument("--truth", default="", metavar="HOST:PORT",
                   help="a test bench's ground truth (forcetrace bench-robot)")  # fmt: skip
    r.set_defaults(func=commands.cmd_run)
    b = sub.add_parser("bench-robot", help="franky-sim with the scenario's part and probe, "
                       "its wrist sensor as a Net F/T stream: a Franka to run against")  # fmt: skip
    b.add_argument("scenario")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--host", default="127.0.0.1", help="the loopback address it serves on")
    b.add_argument("--log", default="", metavar="FILE.npz",
                   help="at exit: every step's robot time, wall clock, fastest joint speed "
                   "(share of its limit) and contact force")  # fmt: skip
    b.set_defaults(func=commands.cmd_bench_robot)


def _add_sweep(sub: Any) -> None:
    sw = sub.add_parser("sweep", help="many in-process runs over a grid / random draws of keys")
    sw.add_argument("scenario")
    sw.add_argument("--out", default=None, help="sweep folder (default runs/<name>-sweep-<time>)")
    sw.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a fixed override for every point")  # fmt: skip
    sw.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="values of one key (repeatable: the product of all)")  # fmt: skip
    sw.add_argument("--range", action="append", default=[], metavar="KEY=LO:HI",
                    help="a uniform range of one key for --random draws (repeatable)")  # fmt: skip
    sw.add_argument("--random", type=int, default=0, metavar="N", help="N draws per grid point")
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--workers", type=int, default=None, help="default: one per CPU")
    sw.add_argument("--ray", default=None, metavar="ADDRESS",
                    help="run on a Ray cluster (ray://host:10001, auto, or local)")  # fmt: skip
    sw.add_argument("--rank", default="force_error_rms_n", help="metric of sweep.md's ranking")
    sw.add_argument("--log-level", default="WARNING")
    sw.set_defaults(func=commands.cmd_sweep)


def _add_replay(sub: Any) -> None:
    rpl = sub.add_parser("replay", help="the estimator on a recorded run (through Zenoh)")
    rpl.add_argument("run_dir", help="a distributed run folder, or an MCAP from forcetrace export")
    rpl.add_argument("--out", default=None, help="folder (default runs/<name>-replay-<time>)")
    rpl.add_argument(
        "--realtime", action="store_true",
        help="the recording's 1 kHz pace (default: as fast as the estimator answers)",
    )  # fmt: skip
    rpl.add_argument(
        "--scenario", default=None,
        help="the probe and nominal part (required for another tool's MCAP of JointState + "
        "WrenchStamped; default: the recording's own scenario)",
    )  # fmt: skip
    rpl.add_argument(
        "--controller", action="store_true",
        help="also the controller's core, open loop, on the recorded states and the replayed "
        "estimates (its statuses and commands against the recorded ones)",
    )  # fmt: skip
    rpl.add_argument("--joint-topic", default="", help="its JointState topic (default: the one)")
    rpl.add_argument("--wrench-topic", default="", help="its WrenchStamped topic")
    rpl.add_argument("--log-level", default="INFO")
    rpl.add_argument("--service-log-level", default="WARNING")
    add_zenoh_args(rpl)
    rpl.set_defaults(func=commands.cmd_replay)


def _add_export(sub: Any) -> None:
    ex = sub.add_parser("export", help="a run folder as MCAP with ROS 2 schemas")
    ex.add_argument("run_dir")
    ex.add_argument("--mcap", required=True, metavar="FILE")
    ex.add_argument("--every", type=int, default=20, help="normal markers every N samples")
    ex.set_defaults(func=commands.cmd_export)


def _add_secrets(sub: Any) -> None:
    sc = sub.add_parser("secrets", help="make a credentials directory (per-role passwords, TLS)")
    sc.add_argument("directory")
    sc.add_argument("--tls", action="store_true", help="also a CA, router and client certificate")
    sc.add_argument(
        "--host", action="append", default=[], metavar="NAME",
        help="the router's address or DNS name as others connect to it (repeatable; --tls)",
    )  # fmt: skip
    sc.set_defaults(func=commands.cmd_secrets)


def _add_router(sub: Any) -> None:
    ro = sub.add_parser("router", help="a standalone Zenoh router with the run's security")
    ro.add_argument("--namespace", default="forcetrace/panda", help="the runs' key prefix")
    ro.add_argument("--log-level", default="INFO")
    add_zenoh_args(ro)
    ro.set_defaults(func=commands.cmd_router)


def _add_compare(sub: Any) -> None:
    c = sub.add_parser("compare", help="with vs without the normal update, and the raw estimator")
    _run_args(c, None)
    c.add_argument("--inprocess", action="store_true")
    c.set_defaults(func=commands.cmd_compare)


def _add_demo(sub: Any) -> None:
    d = sub.add_parser("demo", help="dome_real (a realistic cell) in real-time mode")
    _run_args(d, "dome_real")
    from dashboards.viewer import add_web_viewer_args

    add_web_viewer_args(
        d, web_port=9090, grpc_port=9876,
        linger_default="until Enter or Ctrl-C at a terminal, none otherwise",
    )  # fmt: skip
    d.set_defaults(func=commands.cmd_demo)


def _add_view(sub: Any) -> None:
    v = sub.add_parser("view", help="open a finished run's recording.rrd in the Rerun viewer")
    v.add_argument("run_dir")
    v.set_defaults(func=commands.cmd_view)


def _add_report(sub: Any) -> None:
    rp = sub.add_parser("report", help="plots and report.md for a run or compare folder")
    rp.add_argument("run_dir")
    rp.set_defaults(func=commands.cmd_report)


def _add_generate(sub: Any) -> None:
    g = sub.add_parser("generate", help="write a seeded random scenario (a realistic cell)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", default=None, help="TOML file (default: standard output)")
    g.set_defaults(func=commands.cmd_generate)


def _add_keys(sub: Any) -> None:
    k = sub.add_parser("keys", help="list the Zenoh key expressions")
    k.add_argument("--namespace", default="forcetrace/panda")
    k.set_defaults(func=lambda a: commands.print_keys(a.namespace))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="forcetrace", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for add in (
        _add_run,
        _add_sweep,
        _add_replay,
        _add_export,
        _add_secrets,
        _add_router,
        _add_compare,
        _add_demo,
        _add_view,
        _add_report,
        _add_generate,
        _add_keys,
    ):
        add(sub)
    return p


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "log_level", "INFO"), "forcetrace")
    try:
        code = args.func(args)
    except (ConfigError, PathError) as exc:
        parser.exit(2, f"forcetrace: error: {exc}\n")
    except Interrupted as exc:
        log.warning("%s", exc)
        code = 130
    except ForcetraceError as exc:
        log.error("%s", exc)
        code = 1
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
