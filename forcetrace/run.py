"""One run of a scenario, distributed or in-process, and its outcome: the run folder with
samples, metrics, path and records, however it ran.

Exit codes of a run (the command line's): 0 the trace completed, 1 it failed (named),
2 refused before it started, 130 interrupted.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import logging
import signal
from pathlib import Path
from typing import Any

from common.config import Scenario
from common.errors import ConfigError, PathError
from common.keys import default_namespace
from common.records import write_record
from common.runfolder import (
    Samples,
    compute_metrics,
    format_metric,
    samples_columns,
    write_refused_folder,
    write_run_folder,
)

log = logging.getLogger(__name__)
REALTIME_BEHIND = 0.98  # a real-time run below this real-time factor is said to lag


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


def transport_metrics(records: Path, mode: str, sim: dict[str, Any], dt: float) -> dict[str, Any]:
    """What the distributed loop measured of itself: State -> Command latency (robot_sim's
    stamps) and, in real time, the commands that missed their period, the servo ticks that
    started late, and the real-time factor as the robot's own clock measured it (``sim``:
    robot_sim's summary; ``dt`` [s] its servo tick)."""
    from common.latency import latency_metrics

    m: dict[str, Any] = latency_metrics(records)
    if mode == "realtime":
        for key in ("late_commands", "ahead_commands", "stale_events", "overwritten_commands",
                    "overrun_ticks"):  # fmt: skip
            if key in sim:
                m[key] = int(sim[key])
        if "ticks" in sim:
            m["servo_ticks"] = int(sim["ticks"])
        if sim.get("ticks") and sim.get("loop_wall_s"):  # the robot's clock against the wall
            m["realtime_factor"] = float(sim["ticks"]) * dt / float(sim["loop_wall_s"])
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
    robot: str = "sim",
    truth: str = "",
) -> RunOutcome:
    """Run one scenario (distributed unless ``inprocess``) and write its run folder.
    ``robot``: "sim" (robot_sim) or "franka" (the driver of a real arm, or franky-sim;
    ``truth``: a bench's ground-truth address for the metrics)."""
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
        from forcetrace.inprocess import run_inprocess

        res = run_inprocess(scenario)
        samples, path, wall, late, interrupted = res.samples, res.path, res.wall_s, None, False
        failure = res.failure
        link: dict[str, Any] = {}
        for service, payloads in res.records.items():  # the records a distributed run has
            summary = {"transport": "inprocess", "messages": len(payloads)}
            if service == "robot_sim":
                summary.update(ticks=len(payloads) // 2, failure=failure or "")
            write_record(out / "records", service, payloads, summary)
    else:
        from forcetrace.launcher import Launcher

        ns = namespace or default_namespace(scenario.robot.name)
        services: tuple[str, ...] = ("planner", "estimator", "controller", "robot_sim")
        extra: dict[str, list[str]] = {}
        if robot == "franka":
            services = ("planner", "estimator", "controller", "franka")
            extra["franka"] = ["--truth", truth] if truth else []
        launcher = Launcher(
            scenario, out, ns, zargs, services=services, log_level=log_level,
            dashboard=dashboard, remote=remote, extra_args=extra,
        )  # fmt: skip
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
        link = transport_metrics(out / "records", scenario.mode, res.sim_summary, scenario.run.dt)
        if res.killed:  # their records end at their last flush: what they measured is lost
            link["killed_services"] = res.killed
    metrics = compute_metrics(samples_columns(samples), path, scenario.run.dt, wall, late)
    metrics.update(link)
    metrics["mode"] = scenario.mode
    metrics["transport"] = "inprocess" if inprocess else "zenoh"
    metrics["interrupted"] = interrupted
    metrics["status"] = "interrupted" if interrupted else ("failed" if failure else "ok")
    metrics["failure"] = failure.split("\n", 1)[0] if failure else None
    rtf = metrics.get("realtime_factor")
    if scenario.mode == "realtime" and isinstance(rtf, float) and rtf < REALTIME_BEHIND:
        # the trace ran on a slower clock than the wall's: the physics saw other speeds
        counts = [
            f"{metrics[key]} {what}"
            for key, what in (("late_commands", "late commands"),
                              ("overrun_ticks", "servo ticks started late"))
            if metrics.get(key) is not None
        ]  # fmt: skip
        log.warning(
            "real time fell behind the wall clock: real-time factor %.2f%s; the run's speeds "
            "are not the planned ones",
            rtf, f" ({', '.join(counts)})" if counts else "",
        )  # fmt: skip
    write_run_folder(out, scenario, samples, path, metrics)
    return RunOutcome(
        out=out, metrics=metrics, samples=samples, interrupted=interrupted, failure=failure
    )


def exit_code(outcome: RunOutcome) -> int:
    """0 only when the trace completed; 1 a failed run (named), 130 interrupted."""
    if outcome.interrupted:
        return 130
    if outcome.failure:
        log.error("run failed: %s (run folder: %s)", outcome.failure, outcome.out)
        return 1
    return 0


def _trace_time(m: dict[str, Any]) -> str:
    """The trace's simulated duration against the plan's: a trace held back (a held robot,
    a late estimate, a slowed path) shows here, not only in the errors."""
    f = functools.partial(format_metric, m)
    text = f"trace {f('trace_time_s', '.2f')} s of {f('planned_trace_time_s', '.2f')} s planned"
    done, planned = m.get("trace_time_s"), m.get("planned_trace_time_s")
    if "n/a" not in text and planned > 0:  # both finite numbers (format_metric's test)
        text += f" ({100.0 * (done / planned - 1.0):+.1f} %)"
    return text


def summary_line(m: dict[str, Any]) -> str:
    f = functools.partial(format_metric, m)
    return (
        f"lateral error RMS {f('lateral_error_rms_mm', '.4f')} mm "
        f"(max {f('lateral_error_max_mm', '.3f')}), "
        f"force error RMS {f('force_error_rms_n', '.4f')} N, "
        f"normal error RMS {f('normal_error_rms_deg', '.3f')} deg "
        f"(max {f('normal_error_max_deg', '.2f')}; the controller's "
        f"{f('used_normal_error_rms_deg', '.3f')}), "
        f"no-contact ticks {f('no_contact_ticks', 'd')}, coverage {f('coverage', '.3f')}, "
        f"{_trace_time(m)}, real-time factor {f('realtime_factor', '.2f')}"
        + (
            f", State->Command latency p50 {f('latency_p50_us', '.0f')} us / p99 "
            f"{f('latency_p99_us', '.0f')} us"
            if m.get("latency_p50_us") is not None
            else ""
        )
        + (f", late commands {f('late_commands', 'd')}" if "late_commands" in m else "")
    )
