"""The ``forcetrace`` commands, one function each (``cmd_<name>(args) -> exit code``);
:mod:`forcetrace.cli` parses the arguments."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from common.config import load_scenario
from common.errors import ConfigError, ForcetraceError, PathError
from common.keys import Keys, default_namespace
from common.runfolder import SUMMARY_METRICS, format_metric, write_refused_folder
from common.transport import zenoh_args_from
from forcetrace.run import default_out, execute_run, exit_code, summary_line

log = logging.getLogger("forcetrace")


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def robot_overrides(args: argparse.Namespace) -> list[str]:
    """``--robot franka``'s flags as scenario keys (real time; the arm and its sensor)."""
    if getattr(args, "robot", "sim") != "franka":
        return []
    sets = ["mode=realtime"]
    if args.robot_address:
        sets.append(f"robot.address={args.robot_address!s}")
    if args.ft == "robot":
        sets.append("sensor.source=robot")
    elif args.ft:
        sets += ["sensor.source=netft", f"sensor.address={args.ft}"]
    return sets


def cmd_run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario, [*args.set, *robot_overrides(args)])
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
            robot=args.robot, truth=args.truth,
        )  # fmt: skip
    except (ConfigError, PathError):  # refused (execute_run wrote the folder): say where
        _out(f"run folder: {out}")
        raise
    _finish_report(out, args)
    _out(f"{scenario.name}: {summary_line(outcome.metrics)}")
    _out(f"run folder: {out}")
    return exit_code(outcome)


def cmd_bench_robot(args: argparse.Namespace) -> int:
    from forcetrace import benchrobot

    scenario = load_scenario(args.scenario, ["robot.model=fr3", *args.set])
    return benchrobot.main(scenario, args.host, args.log)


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
        _out(f"{variant}: {summary_line(outcome.metrics)}")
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
    from dashboards.viewer import WebViewer

    scenario = load_scenario(args.scenario, ["mode=realtime", *args.set])
    out = Path(args.out) if args.out else default_out(scenario.name, "-demo")
    _out(f"demo: {scenario.name} in real-time mode, every service as its own process")
    # without a display, the web viewer is the demo's own (not the dashboard's): it keeps
    # the whole run for the open page after the dashboard exits with the run
    viewer = None
    live = ["--spawn"]
    if not args.no_dashboard and not os.environ.get("DISPLAY"):
        viewer = WebViewer(args.bind, args.grpc_port, args.web_port).start()
        live = ["--viewer-url", viewer.grpc_url]
    if not args.no_dashboard:
        where = "a native viewer" if viewer is None else f"{viewer.page_url} (web viewer)"
        _out(f"live dashboard: {where}")
    try:
        outcome = execute_run(
            scenario, out, namespace=args.namespace, zargs=zenoh_args_from(args),
            log_level=args.service_log_level, dashboard=_dashboard_flags(args, out, live),
        )  # fmt: skip
        _finish_report(out, args)
        _out(f"{scenario.name}: {summary_line(outcome.metrics)}")
        _out(f"late ticks: {outcome.metrics.get('late_ticks', 'n/a')}")
        _out(f"run folder: {out}")
        if viewer is not None and not viewer.alive:
            log.warning("the web viewer's server exited during the run: %s",
                        " | ".join(viewer.tail))  # fmt: skip
        elif viewer is not None and not outcome.interrupted:  # a Ctrl-C'd run closes it too
            _keep_viewer(viewer, args.linger)
    finally:
        if viewer is not None:
            viewer.stop()
    return exit_code(outcome)


def _keep_viewer(viewer: Any, linger_s: float | None, stdin: Any = None) -> None:
    """After the run: the web viewer stays up for the open page, at a terminal until Enter
    or Ctrl-C (Enter leaves ``make demo`` without an "Interrupt"), ``linger_s`` [s] if given,
    0 not at all. Not at a terminal and no ``--linger``: it closes with the demo."""
    stdin = sys.stdin if stdin is None else stdin
    interactive = stdin.isatty()
    if linger_s == 0 or (linger_s is None and not interactive):
        return
    keys = "Enter or Ctrl-C closes it" if interactive else "Ctrl-C closes it"
    until = keys if linger_s is None else f"for {linger_s:.0f} s; {keys}"
    _out(f"the web viewer keeps the run at {viewer.page_url} ({until})")
    viewer.hold(linger_s, stdin if interactive else None)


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


def cmd_sweep(args: argparse.Namespace) -> int:
    from forcetrace.sweep import (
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
    # Ctrl-C (SIGINT) ends the sweep keeping what finished, also where it was started with
    # SIGINT ignored (a background job of a shell without job control, as `run` does too)
    signal.signal(signal.SIGINT, signal.default_int_handler)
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
    from forcetrace.replay import replay_run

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
    from forcetrace.export import export_mcap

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


def print_keys(namespace: str) -> int:
    for key, msg, meaning in Keys(namespace).table():
        _out(f"{key:45s} {msg:22s} {meaning}")
    return 0
