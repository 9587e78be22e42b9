"""The ``forcetrace`` command line: run, compare, demo, report, view.

Exit codes: 0 success, 1 a run failed (a service died, a metric could not be computed),
2 a bad scenario or argument (before any process starts), 130 interrupted (Ctrl-C; the run
folder is still written).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import functools
import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from common.config import Scenario, load_scenario
from common.errors import ConfigError, ForcetraceError, Interrupted, PathError
from common.keys import Keys, default_namespace
from common.node import setup_logging
from common.runfolder import (
    SUMMARY_METRICS,
    Samples,
    compute_metrics,
    format_metric,
    samples_columns,
    write_refused_folder,
    write_run_folder,
)
from common.security import SERVICE_ROLES
from common.transport import add_zenoh_args, zenoh_args_from

log = logging.getLogger("forcetrace")


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def default_out(name: str, suffix: str = "") -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path("runs") / f"{name}{suffix}-{stamp}"


@dataclasses.dataclass
class RunOutcome:
    out: Path
    metrics: dict[str, Any]
    samples: Samples
    interrupted: bool = False
    failure: str | None = None  # why the trace did not complete (the folder is written)


def transport_metrics(records: Path, mode: str, sim: dict[str, Any]) -> dict[str, Any]:
    """What the distributed loop measured of itself: State -> Command latency (robot_sim's
    stamps) and, in real time, the commands that missed their tick (``sim``: robot_sim's
    summary)."""
    from common.latency import latency_metrics

    m: dict[str, Any] = latency_metrics(records)
    if mode == "realtime":
        for key in ("late_commands", "ahead_commands", "stale_events", "overwritten_commands"):
            if key in sim:
                m[key] = int(sim[key])
    m["dropped_commands"] = int(sim.get("dropped", 0))
    return m


def execute_run(
    scenario: Scenario,
    out: Path,
    inprocess: bool = False,
    namespace: str | None = None,
    zargs: Any = None,
    log_level: str = "WARNING",
    dashboard: list[str] | None = None,
    remote: tuple[str, ...] = (),
) -> RunOutcome:
    """Run one scenario (distributed unless ``inprocess``) and write its run folder."""
    from services.planner.core import PlannerCore

    # a bad path is rejected here, before any process starts (exit 2: the folder says why)
    try:
        planned_core = PlannerCore(scenario)
    except PathError as exc:
        write_refused_folder(out, str(exc), scenario)
        raise
    scenario = scenario.resolved(planned_core.path.duration)  # run.max_time = 0: from the plan
    log.info("planner: %s", planned_core.path.speed_note)
    planned = planned_core.path.to_msg()
    failure: str | None = None
    if inprocess:
        from services.inprocess import run_inprocess

        res = run_inprocess(scenario)
        samples, path, wall, late, interrupted = res.samples, res.path, res.wall_s, None, False
        failure = res.failure
        link: dict[str, Any] = {}
    else:
        from services.launcher import Launcher

        ns = namespace or default_namespace(scenario.robot.name)
        launcher = Launcher(
            scenario, out, ns, zargs, log_level=log_level, dashboard=dashboard, remote=remote
        )
        previous = {}

        def on_signal(signum: int, _frame: object) -> None:
            launcher.request_stop()

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        try:
            res = launcher.run(planned)
        except ConfigError as exc:  # bad credentials: refused before any process starts
            write_refused_folder(out, str(exc), scenario)
            raise
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        samples, path, wall, interrupted = res.samples, res.path, res.wall_s, res.interrupted
        late = res.late_ticks if scenario.mode == "realtime" else None
        failure = str(res.failure) if res.failure is not None else None
        link = transport_metrics(out / "records", scenario.mode, res.sim_summary)
    metrics = compute_metrics(samples_columns(samples), path, scenario.run.dt, wall, late)
    metrics.update(link)
    metrics["mode"] = scenario.mode
    metrics["transport"] = "inprocess" if inprocess else "zenoh"
    metrics["interrupted"] = interrupted
    metrics["status"] = "interrupted" if interrupted else ("failed" if failure else "ok")
    metrics["failure"] = failure.split("\n", 1)[0] if failure else None
    write_run_folder(out, scenario, samples, path, metrics)
    return RunOutcome(
        out=out, metrics=metrics, samples=samples, interrupted=interrupted, failure=failure
    )


def _exit_code(outcome: RunOutcome) -> int:
    """0 only when the trace completed; 1 a failed run (named), 130 interrupted."""
    if outcome.interrupted:
        return 130
    if outcome.failure:
        log.error("run failed: %s (run folder: %s)", outcome.failure, outcome.out)
        return 1
    return 0


def _summary(m: dict[str, Any]) -> str:
    f = functools.partial(format_metric, m)
    return (
        f"lateral error RMS {f('lateral_error_rms_mm', '.4f')} mm "
        f"(max {f('lateral_error_max_mm', '.3f')}), "
        f"force error RMS {f('force_error_rms_n', '.4f')} N, "
        f"normal error RMS {f('normal_error_rms_deg', '.3f')} deg "
        f"(max {f('normal_error_max_deg', '.2f')}), "
        f"no-contact ticks {f('no_contact_ticks', 'd')}, coverage {f('coverage', '.3f')}, "
        f"real-time factor {f('realtime_factor', '.2f')}"
        + (
            f", State->Command latency p50 {f('latency_p50_us', '.0f')} us / p99 "
            f"{f('latency_p99_us', '.0f')} us"
            if m.get("latency_p50_us") is not None
            else ""
        )
        + (f", late commands {f('late_commands', 'd')}" if "late_commands" in m else "")
    )


# --------------------------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario, args.set)
    except ConfigError as exc:  # refused before anything starts: exit 2, the folder says why
        out = Path(args.out) if args.out else default_out(Path(args.scenario).stem)
        write_refused_folder(out, str(exc))
        _out(f"run folder: {out}")
        raise
    out = Path(args.out) if args.out else default_out(scenario.name)
    try:
        outcome = execute_run(
            scenario, out, inprocess=args.inprocess, namespace=args.namespace,
            zargs=zenoh_args_from(args), log_level=args.service_log_level,
            dashboard=_dashboard_flags(args, out), remote=tuple(args.remote),
        )  # fmt: skip
    except (ConfigError, PathError):  # refused (execute_run wrote the folder): say where
        _out(f"run folder: {out}")
        raise
    _finish_report(out, args)
    _out(f"{scenario.name}: {_summary(outcome.metrics)}")
    _out(f"run folder: {out}")
    return _exit_code(outcome)


# Every normal the controller can use, and the uncompensated estimate; the scenario's own
# estimator method stays in "estimated" (the default: "model").
COMPARE_VARIANTS = (
    ("estimated", ["task.normal_source=estimate"]),
    ("algorithm1", ["task.normal_source=estimate", "estimator.method=friction"]),
    ("nominal_normal", ["task.normal_source=nominal"]),
    ("fixed_normal", ["task.normal_source=fixed"]),
    ("raw_estimator", ["task.normal_source=estimate", "estimator.method=raw"]),
)


def compare_table(name: str, results: dict[str, dict[str, Any]]) -> str:
    lines = [
        f"# {name}: the estimated normal against the nominal (CAD) and the fixed normal",
        "",
        "| variant | " + " | ".join(label for _, label, _ in SUMMARY_METRICS) + " |",
        "|---|" + "---|" * len(SUMMARY_METRICS),
    ]
    for variant, m in results.items():
        cells = []
        for key, _label, fmt in SUMMARY_METRICS:
            if key == "mu_hat_final" and variant == "raw_estimator":
                cells.append("n/a")  # the raw estimator does not estimate mu
            else:
                cells.append(format_metric(m, key, fmt))
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    est = results.get("estimated", {})
    for other, label in (("nominal_normal", "Nominal"), ("fixed_normal", "Fixed")):
        ratios = []
        for key, what in (
            ("lateral_error_rms_mm", "lateral error"),
            ("tracking_error_rms_mm", "tracking error"),
            ("normal_error_rms_deg", "normal error"),
        ):
            e, o = est.get(key), results.get(other, {}).get(key)
            if isinstance(e, float) and isinstance(o, float) and e > 0:
                ratios.append(f"{what} **{o / e:.1f}x**")
        if ratios:
            lines += ["", f"{label} normal / estimated: " + ", ".join(ratios) + "."]
    return "\n".join(lines) + "\n"


def cmd_compare(args: argparse.Namespace) -> int:
    base = load_scenario(args.scenario, args.set)
    out = Path(args.out) if args.out else default_out(base.name, "-compare")
    results: dict[str, dict[str, Any]] = {}
    failed: list[str] = []
    for variant, overrides in COMPARE_VARIANTS:
        scenario = load_scenario(args.scenario, [*args.set, *overrides])
        ns = f"{args.namespace or default_namespace(scenario.robot.name)}/{variant}"
        outcome = execute_run(
            scenario, out / variant, inprocess=args.inprocess, namespace=ns,
            zargs=zenoh_args_from(args), log_level=args.service_log_level,
        )  # fmt: skip
        results[variant] = outcome.metrics
        _out(f"{variant}: {_summary(outcome.metrics)}")
        if outcome.interrupted:
            return 130
        if outcome.failure:
            failed.append(f"{variant}: {outcome.failure}")
    (out / "compare.json").write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    (out / "compare.md").write_text(compare_table(base.name, results))
    _finish_report(out, args, compare=True)
    _out((out / "compare.md").read_text())
    _out(f"compare folder: {out}")
    for line in failed:
        log.error("run failed: %s", line)
    return 1 if failed else 0


def cmd_demo(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, ["mode=realtime", *args.set])
    out = Path(args.out) if args.out else default_out(scenario.name, "-demo")
    _out(f"demo: {scenario.name} in real-time mode, every service as its own process")
    live = ["--spawn"] if os.environ.get("DISPLAY") else ["--serve", "--web-port", "9090"]
    if not args.no_dashboard:
        where = "a native viewer" if live == ["--spawn"] else "http://127.0.0.1:9090 (web viewer)"
        _out(f"live dashboard: {where}")
    outcome = execute_run(
        scenario, out, namespace=args.namespace, zargs=zenoh_args_from(args),
        log_level=args.service_log_level, dashboard=_dashboard_flags(args, out, live),
    )  # fmt: skip
    _finish_report(out, args)
    _out(f"{scenario.name}: {_summary(outcome.metrics)}")
    _out(f"late ticks: {outcome.metrics.get('late_ticks', 'n/a')}")
    _out(f"run folder: {out}")
    return _exit_code(outcome)


def _dashboard_flags(
    args: argparse.Namespace, out: Path, live: list[str] | None = None
) -> list[str] | None:
    """The dashboard process always saves recording.rrd (unless --no-dashboard)."""
    if getattr(args, "no_dashboard", False) or getattr(args, "inprocess", False):
        return None
    return ["--save", str(out / "recording.rrd"), *(live or [])]


def cmd_view(args: argparse.Namespace) -> int:
    rrd = Path(args.run_dir) / "recording.rrd"
    if not rrd.is_file():
        raise ForcetraceError(f"no recording.rrd in {args.run_dir}")
    return subprocess.call([str(Path(sys.executable).parent / "rerun"), str(rrd)])


def _finish_report(out: Path, args: argparse.Namespace, compare: bool = False) -> None:
    """Hook for the run report (plots); a missing report module is not an error."""
    try:
        from dashboards.report import write_report
    except ImportError:
        return
    if getattr(args, "no_report", False):
        return
    try:
        write_report(out, compare=compare)
    except (ForcetraceError, OSError, ValueError) as exc:  # the run folder stands without it
        log.warning("report not written: %s", exc)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="forcetrace", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser, scenario_default: str | None) -> None:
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

    r = sub.add_parser("run", help="run a scenario with every service as its own process")
    common(r, None)
    r.add_argument("--inprocess", action="store_true", help="same cores, one process, no Zenoh")
    r.add_argument(
        "--remote", action="append", default=[], choices=list(SERVICE_ROLES), metavar="SERVICE",
        help="a service started elsewhere (another host, joining through --connect): "
        "not spawned, waited for and supervised (repeatable)",
    )  # fmt: skip
    r.set_defaults(func=cmd_run)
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
    sw.set_defaults(func=cmd_sweep)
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
    rpl.set_defaults(func=cmd_replay)
    ex = sub.add_parser("export", help="a run folder as MCAP with ROS 2 schemas")
    ex.add_argument("run_dir")
    ex.add_argument("--mcap", required=True, metavar="FILE")
    ex.add_argument("--every", type=int, default=20, help="normal markers every N samples")
    ex.set_defaults(func=cmd_export)
    sc = sub.add_parser("secrets", help="make a credentials directory (per-role passwords, TLS)")
    sc.add_argument("directory")
    sc.add_argument("--tls", action="store_true", help="also a CA, router and client certificate")
    sc.add_argument(
        "--host", action="append", default=[], metavar="NAME",
        help="the router's address or DNS name as others connect to it (repeatable; --tls)",
    )  # fmt: skip
    sc.set_defaults(func=cmd_secrets)
    ro = sub.add_parser("router", help="a standalone Zenoh router with the run's security")
    ro.add_argument("--namespace", default="forcetrace/panda", help="the runs' key prefix")
    ro.add_argument("--log-level", default="INFO")
    add_zenoh_args(ro)
    ro.set_defaults(func=cmd_router)
    c = sub.add_parser("compare", help="with vs without the normal update, and the raw estimator")
    common(c, None)
    c.add_argument("--inprocess", action="store_true")
    c.set_defaults(func=cmd_compare)
    d = sub.add_parser("demo", help="dome_real (a realistic cell) in real-time mode")
    common(d, "dome_real")
    d.set_defaults(func=cmd_demo)
    v = sub.add_parser("view", help="open a finished run's recording.rrd in the Rerun viewer")
    v.add_argument("run_dir")
    v.set_defaults(func=cmd_view)
    rp = sub.add_parser("report", help="plots and report.md for a run or compare folder")
    rp.add_argument("run_dir")
    rp.set_defaults(func=cmd_report)
    g = sub.add_parser("generate", help="write a seeded random scenario (a realistic cell)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", default=None, help="TOML file (default: standard output)")
    g.set_defaults(func=cmd_generate)
    k = sub.add_parser("keys", help="list the Zenoh key expressions")
    k.add_argument("--namespace", default="forcetrace/panda")
    k.set_defaults(func=lambda a: _print_keys(a.namespace))
    return p


def cmd_sweep(args: argparse.Namespace) -> int:
    from services.sweep import (
        LocalPool,
        Progress,
        RayCluster,
        make_points,
        parse_grid,
        parse_ranges,
        sweep,
    )

    points = make_points(
        parse_grid(args.grid), parse_ranges(args.range), args.random, args.seed
    )  # fmt: skip
    base = load_scenario(args.scenario, args.set)
    out = Path(args.out) if args.out else default_out(base.name, "-sweep")
    executor = RayCluster(args.ray, args.workers) if args.ray else LocalPool(args.workers)
    _out(f"sweep of {base.name}: {len(points)} points -> {out}")
    bar = Progress(len(points))
    # sweep() checks every point before anything runs (a bad key: exit 2, named)
    res = sweep(args.scenario, points, out, executor, base=args.set, rank=args.rank,
                progress=bar.update)  # fmt: skip
    failed = sum(r["status"] != "ok" for r in res.rows)
    _out(f"{len(res.rows)} of {len(points)} points in {res.wall_s:.0f} s, {failed} failed")
    _out(f"sweep folder: {out} (sweep.csv, sweep.md, plots/)")
    if res.interrupted:
        return 130
    return 1 if failed else 0


def cmd_replay(args: argparse.Namespace) -> int:
    from services.replay.run import replay_run

    run = Path(args.run_dir)
    name = run.resolve().name
    out = Path(args.out) if args.out else default_out(name, "-replay")
    fig = replay_run(run, out, realtime=args.realtime, zargs=zenoh_args_from(args),
                     log_level=args.service_log_level, scenario=args.scenario,
                     joint_topic=args.joint_topic, wrench_topic=args.wrench_topic,
                     controller=args.controller)  # fmt: skip
    _out(
        f"replayed {fig['states_replayed']} states: {fig['estimates']} estimates, "
        f"{fig['identical_estimates']} of {fig['compared_estimates']} identical to the recorded"
    )
    if fig["estimator_normal_error_rms_deg"] is not None:
        _out(
            f"estimator against the recorded truth (trace): normal error RMS "
            f"{fig['estimator_normal_error_rms_deg']:.3f} deg (max "
            f"{fig['estimator_normal_error_max_deg']:.3f}), normal-force error RMS "
            f"{fig['estimator_force_error_rms_n']:.4f} N"
        )
    if "controller_compared_statuses" in fig:
        _out(
            f"controller open loop: {fig['controller_identical_statuses']} of "
            f"{fig['controller_compared_statuses']} statuses identical to the recorded, "
            f"{fig['controller_commands_as_applied']} of {fig['controller_commands']} commands "
            "as the robot applied them"
        )
    _out(f"replay folder: {out}")
    if fig["failure"]:
        log.error("replay failed: %s", fig["failure"])
        return 1
    if fig["interrupted"]:
        log.warning("replay interrupted: %s holds what was replayed", out)
        return 130
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from services.export import export_mcap

    if args.every < 1:
        raise ConfigError("every", f"must be >= 1, got {args.every}")
    counts = export_mcap(Path(args.run_dir), Path(args.mcap), every=args.every)
    for topic, n in sorted(counts.items()):
        _out(f"{topic:18s} {n}")
    _out(f"mcap: {args.mcap}")
    return 0


def cmd_secrets(args: argparse.Namespace) -> int:
    from common.security import Secrets

    if args.tls and not args.host:
        raise ConfigError("host", "--tls needs the router's address: --host 10.0.0.1 (repeatable)")
    if args.host and not args.tls:
        raise ConfigError("host", "--host names the TLS router certificate's hosts: add --tls")
    s = Secrets.create(args.directory, tuple(args.host))
    _out(f"credentials for roles {', '.join(sorted(s.passwords))} in {s.directory}")
    if s.tls:
        _out(f"TLS: CA, router certificate for {', '.join(args.host)}, client certificate")
    _out("copy the directory (mode 700) to each host of the run; pass it as --auth DIR")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    """Run a Zenoh router for multi-host runs until SIGINT/SIGTERM."""
    import threading

    from common.transport import open_session, require_auth

    zargs = zenoh_args_from(args)
    require_auth(zargs, "forcetrace router")
    if not args.listen:
        raise ConfigError("listen", "the router needs --listen, e.g. tls/0.0.0.0:7447")
    zargs = dataclasses.replace(zargs, mode="router").secured(
        "router", Keys(args.namespace).namespace
    )
    session = open_session(zargs)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    log.info(
        "router %s listening on %s (namespace %s, %s)", session.info.zid(), ", ".join(zargs.listen),
        zargs.namespace, "authenticated" if zargs.auth else "NO AUTHENTICATION",
    )  # fmt: skip
    seen: set[str] = set()
    while not stop.wait(1.0):
        now = {str(z) for z in [*session.info.peers_zid(), *session.info.routers_zid()]}
        if now != seen:
            log.info("connected: %d (%s)", len(now), ", ".join(sorted(now)) or "none")
            seen = now
    session.close()
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from common.config import scenario_to_toml
    from common.generate import random_scenario

    text = scenario_to_toml(random_scenario(args.seed))
    if args.out:
        Path(args.out).write_text(text)
        _out(f"scenario: {args.out}")
    else:
        _out(text.rstrip("\n"))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from dashboards.report import write_report

    path = write_report(Path(args.run_dir), compare=(Path(args.run_dir) / "compare.json").exists())
    _out(f"report: {path}")
    return 0


def _print_keys(namespace: str) -> int:
    for key, msg, meaning in Keys(namespace).table():
        _out(f"{key:45s} {msg:22s} {meaning}")
    return 0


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
