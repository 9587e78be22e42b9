"""Integration: every service as its own OS process, real traces, measured results."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from common.runfolder import CONTRACT_COLUMNS, read_samples_csv

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parent.parent
RUNS = (
    Path(os.environ.get("FORCETRACE_TEST_RUNS", "/tmp/forcetrace-test-runs")) / uuid.uuid4().hex[:8]
)
BUILTINS = [
    "plate_line", "plate_sine_path", "sine_surface", "dome_arc", "cylinder_cross",
    "fillet_cross",  # a CAD mesh: every service loads the part itself
]  # fmt: skip


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.run(
        [sys.executable, "-m", "forcetrace", *args], cwd=ROOT, env=env, capture_output=True,
        text=True, timeout=timeout,
    )  # fmt: skip


@cache
def run_scenario(name: str, *overrides: str, inprocess: bool = False) -> Path:
    tag = "-".join([name, *[o.replace("=", "_").replace(".", "_") for o in overrides]])
    out = RUNS / (tag + ("-inprocess" if inprocess else ""))
    args = [
        "run",
        name,
        "--out",
        str(out),
        "--no-report",
        "--namespace",
        f"ft-it/{uuid.uuid4().hex}",
    ]
    for o in overrides:
        args += ["--set", o]
    if inprocess:
        args.append("--inprocess")
    res = cli(*args)
    assert res.returncode == 0, res.stdout + res.stderr
    return out


def metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


# Measured by benchmarks/bench_builtins.py (in-process = distributed to the bit): the one
# file the README's table is rendered from; the tests allow 3x.
MEASURED = json.loads((ROOT / "benchmarks" / "results" / "builtins.json").read_text())["scenarios"]


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_scenarios_meet_the_accuracy_bar(name: str) -> None:
    """In-process (the distributed run gives the same samples to the bit: the test below)."""
    out = run_scenario(name, inprocess=True)
    m = metrics(out)
    ref = MEASURED[name]
    for key in ("lateral_error_rms_mm", "alignment_rms_deg", "force_error_rms_n",
                "normal_error_rms_deg"):  # fmt: skip
        assert m[key] <= 3 * ref[key], (key, m)
    assert m["no_contact_ticks"] == 0, m
    assert m["coverage"] >= 0.98, m
    assert m["status"] == "ok" and m["failure"] is None
    cols = read_samples_csv(out / "samples.csv")
    assert list(cols)[: len(CONTRACT_COLUMNS)] == CONTRACT_COLUMNS
    assert set(cols["phase"]) >= {"approach", "tare", "seek", "press", "trace", "retract", "done"}
    assert (out / "scenario.toml").is_file() and "[workpiece]" in (
        out / "scenario.toml"
    ).read_text()


# an analytic part, and a CAD mesh (every service loads the part itself)
@pytest.mark.parametrize("name", ["dome_arc", "fillet_cross"])
def test_distributed_runs_give_the_in_process_samples(name: str) -> None:
    """Every service its own process over Zenoh, in lockstep: the in-process run's samples
    (to the CSV's precision), the accuracy bar met, the loop's latency measured."""
    out = run_scenario(name)
    m = metrics(out)
    assert m["status"] == "ok" and m["failure"] is None, m
    assert m["transport"] == "zenoh"
    assert "killed_services" not in m, m  # every service wrote its record and its stamps
    for key in ("lateral_error_rms_mm", "force_error_rms_n", "normal_error_rms_deg"):
        assert m[key] <= 3 * MEASURED[name][key], (key, m)
    # State(k) -> Command(k) from robot_sim's stamps, every tick but the hand-shake
    assert 0 < m["latency_p50_us"] <= m["latency_p99_us"] <= m["latency_max_us"], m
    # every control period but tick 0's (and the last)
    step = round(m["control_period_s"] / 0.001)
    assert m["latency_ticks"] >= m["total_ticks"] // step - 2, m
    a = read_samples_csv(out / "samples.csv")
    b = read_samples_csv(run_scenario(name, inprocess=True) / "samples.csv")
    assert len(a["t"]) == len(b["t"]) > 1250  # a row per control period
    assert (a["phase"] == b["phase"]).all()
    for key in a:
        if key == "phase":
            continue
        assert np.array_equal(np.isnan(a[key]), np.isnan(b[key])), key
        diff = np.nanmax(np.abs(a[key] - b[key])) if len(a[key]) else 0.0
        assert diff <= 1e-9, (key, diff)


def test_the_survey_runs_distributed_as_in_process_and_measures_the_tilted_plate() -> None:
    """plate_real (its CAD 2 deg off) with the survey circle before the trace
    (``controller.survey_radius``, on by default, named here): every service its own
    process, the in-process samples to the bit, the circle and the re-tare's lift between
    the first press and the trace. Measured: normal 0.239 deg RMS with it (the built-ins'
    table), 0.475 without, lateral 0.009 mm, force 0.029 N."""
    survey = "controller.survey_radius=0.0015"
    out = run_scenario("plate_real", survey)
    m = metrics(out)
    assert m["status"] == "ok" and m["failure"] is None and m["transport"] == "zenoh", m
    assert m["normal_error_rms_deg"] <= 1.5 * MEASURED["plate_real"]["normal_error_rms_deg"], m
    assert m["normal_error_rms_deg"] <= 0.36, m  # without the circle: 0.475 deg
    assert m["lateral_error_rms_mm"] <= 0.03 and m["force_error_rms_n"] <= 0.09, m
    a = read_samples_csv(out / "samples.csv")
    b = read_samples_csv(run_scenario("plate_real", survey, inprocess=True) / "samples.csv")
    assert (a["phase"] == b["phase"]).all()
    phases = [p for i, p in enumerate(a["phase"]) if i == 0 or p != a["phase"][i - 1]]
    # the circle, then off the part for a re-tare and down again before the trace
    assert phases[phases.index("survey") - 1 : phases.index("survey") + 6] == [
        "press", "survey", "lift", "tare", "seek", "press", "trace",
    ]  # fmt: skip
    for key in a:
        if key != "phase":
            assert np.array_equal(a[key], b[key], equal_nan=True), key


def test_a_raster_covers_the_dome_crown_in_process() -> None:
    """dome_raster (5 lines 8 mm apart, turned 0.3 rad, semicircle turns): the built-in's
    measured figures (benchmarks/results/builtins.json), bounds 3x."""
    m = metrics(run_scenario("dome_raster", inprocess=True))
    ref = MEASURED["dome_raster"]
    assert m["status"] == "ok" and m["no_contact_ticks"] == 0, m
    assert m["coverage"] >= 0.98, m
    for key in ("lateral_error_rms_mm", "force_error_rms_n", "normal_error_rms_deg",
                "alignment_rms_deg"):  # fmt: skip
        assert m[key] <= 3 * ref[key], (key, m)
    assert m["trace_time_s"] > 14.0  # the whole raster (~0.23 m at 15 mm/s, slower in turns)


def test_a_sine_surface_asked_for_100_mm_s_keeps_contact_in_process() -> None:
    """sine_surface at path.speed 0.1: the timing law bounds the probe's turn acceleration
    (path.turn_accel 2 rad/s^2), so the trace takes 3.5 s instead of 2.4 s. Measured: no tick
    without contact, force error RMS 0.1000 N (seeds 1-3: 0.0998-0.1010, at the speed
    target of 0.1 N at 100 mm/s, not within it; 0.34 N and 3 ticks without contact
    unbounded; 0.76 N and 78 ticks with the chord facets), lateral 0.0062 mm (bound from
    0.0087), normal 0.198 deg (from 0.396), alignment max 0.48 deg; bounds 3x, the force's
    1.5x."""
    m = metrics(run_scenario("sine_surface", "path.speed=0.1", inprocess=True))
    assert m["status"] == "ok" and m["no_contact_ticks"] == 0, m
    assert m["force_error_rms_n"] <= 0.15, m
    assert m["lateral_error_rms_mm"] <= 3 * 0.0087, m
    assert m["normal_error_rms_deg"] <= 3 * 0.396, m
    assert m["alignment_max_deg"] <= 3 * 0.48, m
    assert 3.0 < m["trace_time_s"] < 4.5, m  # slowed by the turn bound, not to a crawl
    assert 45.0 < m["planned_speed_peak_mm_s"] < 70.0, m


# The example CAD parts (common/parts.py), in-process: measured lateral [mm], force [N] and
# normal [deg] error RMS, normal error max [deg] (`forcetrace run NAME --inprocess`,
# 2026-12-18); bounds 3x, never past the targets (0.1 mm, 0.05 N, 1 deg, no tick without
# contact, coverage >= 0.98)
PARTS_MEASURED = {
    "blade_line": (0.0226, 0.0100, 0.310, 1.48),
    "fillet_cross": (0.0082, 0.0275, 0.663, 4.71),
    "panel_raster": (0.0113, 0.0086, 0.155, 1.17),
}


@pytest.mark.parametrize("name", sorted(PARTS_MEASURED))
def test_example_cad_parts_meet_the_targets(name: str) -> None:
    m = metrics(run_scenario(name, inprocess=True))
    lateral, force, normal, normal_max = PARTS_MEASURED[name]
    assert m["status"] == "ok" and m["no_contact_ticks"] == 0, m
    assert m["coverage"] >= 0.98, m
    assert m["lateral_error_rms_mm"] <= min(3 * lateral, 0.1), m
    assert m["force_error_rms_n"] <= min(3 * force, 0.05), m
    assert m["normal_error_rms_deg"] <= min(3 * normal, 1.0), m
    assert m["normal_error_max_deg"] <= 3 * normal_max, m


def test_the_servo_lead_takes_most_of_the_fillet_s_force_error() -> None:
    """fillet_cross turns the probe 30 deg through a 25 mm fillet: the shoulder and the
    elbow accelerate, the joint servo trails them and the ball is pressed in and lifted.
    Measured in-process, without the survey circle (whose second touch would set the
    max): force error RMS 0.0232 N without the servo lead, 0.0144 N with it (max 0.143 ->
    0.110 N), the other errors alike. Bounds: the lead's RMS at most 0.8x and its max at
    most 0.9x of the same run without."""
    plain = "controller.survey_radius=0"
    led = metrics(run_scenario("fillet_cross", plain, inprocess=True))
    lag = metrics(
        run_scenario("fillet_cross", plain, "controller.servo_lead=false", inprocess=True)
    )
    assert led["status"] == "ok" and lag["status"] == "ok", (led, lag)
    assert led["force_error_rms_n"] <= 0.8 * lag["force_error_rms_n"], (led, lag)
    assert led["force_error_max_n"] <= 0.9 * lag["force_error_max_n"], (led, lag)
    assert led["lateral_error_rms_mm"] <= 1.2 * lag["lateral_error_rms_mm"] + 0.001, (led, lag)


def test_a_tessellated_dome_traces_like_the_analytic_one(tessellated_dome) -> None:
    """dome_arc on the dome tessellated at 0.5 mm (313,640 triangles) against the analytic
    dome, same seed: every RMS metric within 10 % (and a little: 2 um, 0.03 deg), the mesh
    pipeline adds no error of its own (measured: lateral 0.0103 vs 0.0112 mm, force 0.0096
    vs 0.0101 N, normal 0.222 vs 0.271 deg, alignment 0.130 vs 0.121 deg). The worst
    sample's normal error is the trace's start (analytic 1.75 deg, mesh 0.91), bound 3x."""
    part = f"workpiece.file={tessellated_dome(0.0005)}"
    mesh = metrics(run_scenario("dome_arc", "workpiece.kind=mesh", part, inprocess=True))
    ana = metrics(run_scenario("dome_arc", inprocess=True))
    for key, floor in (("lateral_error_rms_mm", 0.002), ("force_error_rms_n", 0.002),
                       ("normal_error_rms_deg", 0.03), ("alignment_rms_deg", 0.03)):  # fmt: skip
        assert mesh[key] <= 1.1 * ana[key] + floor, (key, mesh, ana)
    assert mesh["normal_error_max_deg"] <= 3 * 1.75, mesh
    assert mesh["no_contact_ticks"] == 0 and mesh["status"] == "ok"


@pytest.mark.parametrize("name", ["dome_arc", "cylinder_cross"])
def test_fixed_normal_baseline_is_at_least_3x_worse(name: str) -> None:
    """The fixed normal puts the contact point r * |n - N| away from where the controller
    believes it is. Over the apex that offset lies along the path, so the distance to the
    path *curve* cannot see it (docs/cli.md); the distance to the desired point of the same tick
    (tracking error) does, and so do the normal and force errors."""
    est = metrics(run_scenario(name, inprocess=True))
    # Held 45 deg off the true normal at the end of the arc, the fixed normal presses up to
    # 8.9 N where 2 N is wanted, and the controller's force limit (7 N) rightly ends that run
    # (exit 1); to measure the baseline over the whole path the limit is lifted here.
    fixed = metrics(
        run_scenario(name, "task.normal_update=false", "controller.max_force=30", inprocess=True)
    )
    assert fixed["tracking_error_rms_mm"] >= 3 * est["tracking_error_rms_mm"], (fixed, est)
    # the normal the controller pressed along (the estimator still estimates beside it)
    assert fixed["used_normal_error_rms_deg"] >= 3 * est["used_normal_error_rms_deg"]
    assert fixed["force_error_rms_n"] >= 3 * est["force_error_rms_n"]


def test_bad_scenario_exits_2_naming_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[workpiece]\nkind = "plane"\nfriction = 7.0\n')
    res = cli("run", str(bad), "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    assert "workpiece.friction" in res.stderr and "must be in [0.0, 2.0]" in res.stderr
    # nothing started, but the run folder says so and why (valid JSON), and nothing else
    m = metrics(tmp_path / "out")
    assert m["status"] == "refused" and m["exit_code"] == 2, m
    assert "workpiece.friction" in m["failure"], m
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["metrics.json"]
    res = cli("run", "plate_line", "--set", "path.spede=0.01", "--out", str(tmp_path / "o2"))
    assert res.returncode == 2 and "path.spede" in res.stderr
    assert "path.spede" in metrics(tmp_path / "o2")["failure"]
    res = cli("run", "plate_line", "--set", "path.end=[0.5, 0.0]", "--out", str(tmp_path / "o3"))
    assert res.returncode == 2 and "off the plane surface" in res.stderr
    assert "off the plane surface" in metrics(tmp_path / "o3")["failure"]
    # a path the arm cannot reach is refused by the planner: the scenario is kept with it
    res = cli(
        "run", "plate_line", "--set", "workpiece.position=[0.95, 0.0, 0.10]",
        "--out", str(tmp_path / "o4"),
    )  # fmt: skip
    assert res.returncode == 2 and "out of the arm's reach" in res.stderr, res.stderr
    m = metrics(tmp_path / "o4")
    assert m["status"] == "refused" and "out of the arm's reach" in m["failure"], m
    assert (tmp_path / "o4" / "scenario.toml").exists()
    assert not (tmp_path / "o4" / "samples.csv").exists()
    res = cli("report", str(tmp_path / "o4"))  # a report names the refusal instead
    assert res.returncode == 1 and "refused before it started" in res.stderr, res.stderr


def command_lines() -> list[tuple[int, str]]:
    """(pid, command line with its arguments joined by spaces) of every process."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        out.append((int(entry.name), cmd))
    return out


def _procs_with(marker: str) -> list[int]:
    return [
        pid for pid, cmd in command_lines()
        if marker in cmd and "-m services." in cmd and "forcetrace" not in cmd
    ]  # fmt: skip


def _start(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[str], str, Path]:
    ns = f"ft-sup/{uuid.uuid4().hex}"
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "dome_arc", "--out", str(out), "--no-report",
         "--namespace", ns, *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, RERUN_ANALYTICS="0"),
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(_procs_with(ns)) < 4:
        time.sleep(0.1)
    assert len(_procs_with(ns)) == 4, "the four services did not start"
    return proc, ns, out


def _wait_under_way(out: Path, seconds: float = 60.0) -> None:
    """Until the loop runs (the controller got the trajectory and planned the approach),
    however slow the start-up."""
    log = out / "logs" / "controller.log"
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if log.is_file() and "approach planned" in log.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise AssertionError(f"the loop did not start within {seconds} s")


def _service_pid(ns: str, service: str) -> int:
    """The pid of ``service``'s process in the run of namespace ``ns``."""
    marker = f"services.{service}".encode()
    return next(p for p in _procs_with(ns) if marker in Path(f"/proc/{p}/cmdline").read_bytes())


def _wait_gone(ns: str, seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and _procs_with(ns):
        time.sleep(0.05)
    return _procs_with(ns)


def test_a_dying_service_stops_the_run_and_is_named(tmp_path: Path) -> None:
    proc, ns, out = _start(tmp_path)
    _wait_under_way(out)
    time.sleep(1.0)  # into the run (dome_arc runs ~3 s of wall time past this in a fast hour)
    victim = _service_pid(ns, "estimator")
    os.kill(victim, signal.SIGKILL)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert "service 'estimator' failed" in stderr
    assert "last lines of its log" in stderr
    assert _wait_gone(ns, 5) == []  # no orphans
    # its record, flushed while it ran, keeps the samples up to the kill (~1.5 s of loop)
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "failed" and "estimator" in m["failure"]
    rows = (out / "samples.csv").read_text().count("\n") - 1
    assert rows > 100, rows  # ~1 s of loop or more: a few hundred control periods


@pytest.mark.realtime
def test_a_killed_controller_is_named_from_the_robot_s_structured_cause(tmp_path: Path) -> None:
    """Real time: the robot stops the arm when the controller's session closes and writes
    why as data (who, kind, phase, reason); the launcher names the controller from it."""
    proc, ns, out = _start(tmp_path, "--set", "mode=realtime")
    _wait_under_way(out)
    time.sleep(1.0)
    victim = _service_pid(ns, "controller")
    os.kill(victim, signal.SIGKILL)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert "service 'controller' failed" in stderr, stderr[-2000:]
    cause = json.loads((out / "records" / "robot_sim.json").read_text())["cause"]
    assert cause["who"] == "controller" and cause["kind"] in ("peer_lost", "starved"), cause
    assert "arm stopped" in cause["reason"] and "phase" in cause
    assert _wait_gone(ns, 5) == []


def test_a_frozen_service_stops_the_run_and_is_named(tmp_path: Path) -> None:
    """A service that stops answering (SIGSTOP: alive, silent) ends the run, named."""
    proc, ns, out = _start(tmp_path, "--set", "run.lockstep_timeout=3.0")
    _wait_under_way(out)
    time.sleep(1.0)
    victim = _service_pid(ns, "controller")
    os.kill(victim, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        _, stderr = proc.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(victim, signal.SIGCONT)  # were it left stopped, nothing could end it
    assert proc.returncode == 1
    assert "service 'controller' failed: stopped answering" in stderr, stderr
    assert time.monotonic() - t0 < 2.4 + 10.0  # 0.8 * 3 s of silence, then the shutdown
    assert _wait_gone(ns, 5) == []


def test_ctrl_c_stops_everything_quickly_with_a_complete_run_folder(tmp_path: Path) -> None:
    proc, ns, out = _start(tmp_path)
    _wait_under_way(out)
    time.sleep(1.0)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, stderr
    assert _wait_gone(ns, 2.0) == []
    assert time.monotonic() - t0 < 2.0 + 3.0  # services down in 2 s; folder written after
    m = metrics(out)
    assert m["interrupted"] is True
    cols = read_samples_csv(out / "samples.csv")
    assert len(cols["t"]) > 100  # whatever was reached before the signal, all of it


def test_a_killed_launcher_leaves_no_orphans(tmp_path: Path) -> None:
    proc, ns, _ = _start(tmp_path)
    proc.kill()
    proc.communicate(timeout=10)
    assert _wait_gone(ns, 5.0) == []


def test_a_real_time_run_keeps_the_controller_s_cpu_warm_at_idle_priority() -> None:
    """The idle spinner: on the CPU the affinity gives the controller alone, at SCHED_IDLE
    (it takes no time any service wants), ended with its parent's kill."""
    from forcetrace.launcher import default_affinity, start_warmer, warm_cpu

    assert warm_cpu("controller:1,robot_sim:0,estimator:0") == 1
    assert warm_cpu("controller:0+1,robot_sim:0") is None  # not a CPU of its own
    assert warm_cpu("") is None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) >= 2:
        assert warm_cpu(default_affinity()) == cpus[-1]
    proc = start_warmer(cpus[-1])
    assert proc is not None
    try:
        assert os.sched_getscheduler(proc.pid) == os.SCHED_IDLE
        assert os.sched_getaffinity(proc.pid) == {cpus[-1]}
    finally:
        proc.kill()
        proc.wait()
    assert start_warmer(max(cpus) + 64) is None  # a CPU not there: it exits, nothing spins


@pytest.mark.realtime
def test_realtime_run_keeps_the_clock() -> None:
    out = run_scenario("plate_line", "mode=realtime", "path.end=[-0.03, 0.0]")
    m = metrics(out)
    assert m["mode"] == "realtime"
    # never faster than the wall clock; slower only with late ticks counted (a loaded 2-core
    # machine cannot always hold 1 kHz for five processes)
    assert m["realtime_factor"] <= 1.05, m
    assert m["late_ticks"] >= 0
    if m["realtime_factor"] < 0.95:
        assert m["late_ticks"] > 0, m
    assert m["path_error_rms_mm"] <= 0.5
    assert m["no_contact_ticks"] == 0
    # the robot's view of its link: every tick's command in time or counted late (of the
    # robot's own ticks: the samples keep only the ticks the controller answered)
    sim_ticks = json.loads((out / "records" / "robot_sim.json").read_text())["ticks"]
    assert 0 <= m["late_commands"] < sim_ticks, (m, sim_ticks)
    # a burst of late commands (each one tick late) is a delay the robot rides out; only a
    # run of robot.max_late ticks with no new command at all stops it (not a timing bound:
    # bursts of 36-1,005 ticks were seen on a 2-vCPU VM on a slow day, the run still ok)
    assert 0 <= m["late_burst_max"] <= m["late_commands"], m
    assert m["status"] == "ok", m
    assert 0 < m["latency_p50_us"] <= m["latency_p99_us"] <= m["latency_max_us"], m
    assert m["ahead_commands"] == 0 and m["dropped_commands"] == 0, m


def test_compare_writes_the_side_by_side_table(tmp_path: Path) -> None:
    """Every variant traces to the end. At mu 0.3 the uncompensated (raw) normal, ~13 deg
    behind the true one, puts the controller's own contact point 2.0-2.4 mm behind the
    path's end when its clock ends, against the 2 mm that ends a trace as failed: the raw
    run passes or fails by a hair there; at mu 0.2 it ends within it."""
    out = tmp_path / "cmp"
    res = cli(
        "compare", "dome_arc", "--inprocess", "--out", str(out), "--set", "path.end=[-0.02, 0.0]",
        "--set", "workpiece.friction=0.2",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    data = json.loads((out / "compare.json").read_text())
    assert set(data) == {
        "estimated",
        "algorithm1",
        "nominal_normal",
        "fixed_normal",
        "raw_estimator",
    }
    table = (out / "compare.md").read_text()
    for variant in data:
        assert f"| {variant} |" in table
    # the estimated normal beats the fixed one and the uncompensated (raw) estimate
    est, fixed, raw = (data[k] for k in ("estimated", "fixed_normal", "raw_estimator"))
    assert fixed["tracking_error_rms_mm"] > 3 * est["tracking_error_rms_mm"]
    assert raw["normal_error_rms_deg"] > 3 * est["normal_error_rms_deg"]
    assert (out / "report.md").is_file() and (out / "plots" / "errors.png").stat().st_size > 10_000


def test_a_failed_run_exits_1_naming_the_phase_and_keeps_its_folder(tmp_path: Path) -> None:
    """The real part sits 50 mm below its model: seek gives up, the probe retracts, the run
    exits 1 naming the phase and the reason, and the folder is complete (valid JSON)."""
    out = tmp_path / "failed"
    res = cli(
        "run", "plate_line", "--out", str(out), "--no-report", "--namespace",
        f"ft-it/{uuid.uuid4().hex}", "--set", "world.position=[0.55, 0.0, 0.05]",
    )  # fmt: skip
    assert res.returncode == 1, res.stdout + res.stderr
    assert "service 'controller' failed: seek: no contact within 30 mm" in res.stderr
    m = json.loads((out / "metrics.json").read_text())  # strict JSON: no NaN literals
    assert m["status"] == "failed" and "seek" in m["failure"]
    assert m["trace_ticks"] == 0 and m["lateral_error_rms_mm"] is None
    cols = read_samples_csv(out / "samples.csv")
    assert {"approach", "tare", "seek", "retract", "failed"} <= set(cols["phase"])


def test_a_noisy_biased_sensor_still_traces(tmp_path: Path) -> None:
    """0.15 N noise and a 1 N bias (the cases that hung in press and cost 20 % force)."""
    out = run_scenario(
        "dome_arc", "sensor.noise=0.15", "sensor.bias=[0.3, -0.2, 0.5, 0.0, 0.0, 0.0]",
        "path.end=[-0.02, 0.0]", inprocess=True,
    )  # fmt: skip
    m = metrics(out)
    assert m["status"] == "ok" and m["no_contact_ticks"] == 0
    assert m["force_error_rms_n"] < 0.08  # measured 0.024 N (the noise alone)


def test_a_stalled_loop_names_the_service_furthest_behind() -> None:
    """In lockstep a frozen controller stops the estimator too (it waits for the
    controller's status): the one furthest behind is named, whichever went quiet first."""
    import time as _time

    from forcetrace.launcher import Recorder

    services = ("planner", "estimator", "controller", "robot_sim")
    rec = Recorder(known=services, clock="robot_sim")
    now = _time.monotonic()
    for s, tick, moved, beat in (("planner", -1, now, now), ("estimator", 2016, now - 2.5, now),
                                 ("controller", 2008, now - 2.2, now - 2.2),
                                 ("robot_sim", 2016, now - 0.1, now)):  # fmt: skip
        rec.heartbeats[s], rec.tick_time[s], rec.beat_time[s] = tick, moved, beat
        rec.stages[s] = "running"
    said = rec.silent_service(services, 2.4)
    assert said is not None and said.startswith("controller: stuck at tick 2008"), said
