"""The franka driver against the test bench (franky-sim's FR3, the part, the probe, a Net
F/T stream): ``plate_real`` and ``dome_real`` traced N times each with the Net F/T and N
times with the arm's own estimated wrench as the sensor (``--ft robot``), every run's
accuracy, libfranka errors, force reflexes and the driver's link figures; then the
controller killed mid-trace, how fast franky-sim's joints come to rest and the contact
force meanwhile.

    python benchmarks/bench_franka.py [--runs 5] [--sensors netft,robot] [--out FILE]
    python benchmarks/bench_franka.py --killed-only      # the killed controller alone

Writes ``benchmarks/results/franka.json`` (machine, commit, date, command, every row), or with
``--killed-only`` ``benchmarks/results/franka_killed.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_builtins import commit, machine  # noqa: E402
from forcetrace.benchrobot import stop_after  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "franka.json"
KILLED_RESULTS = ROOT / "benchmarks" / "results" / "franka_killed.json"
FRANKA = ["--robot", "franka", "--robot-address", "127.0.0.1", "--set", "robot.model=fr3",
          "--truth", "127.0.0.1:49153", "--no-report"]  # fmt: skip
FT = {"netft": ["--ft", "netft://127.0.0.1"], "robot": ["--ft", "robot"]}
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
KEYS = ("lateral_error_rms_mm", "force_error_rms_n", "normal_error_rms_deg", "coverage",
        "no_contact_ticks", "realtime_factor", "late_commands")  # fmt: skip


def start_bench(scenario: str, *extra: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-m", "forcetrace", "bench-robot", scenario, *extra],
                            cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    time.sleep(5.0)
    return proc


def stop(proc: subprocess.Popen[Any]) -> None:
    proc.terminate()
    proc.wait(timeout=20)


def one_run(scenario: str, out: Path, sensor: str = "netft") -> dict[str, Any]:
    bench = start_bench(scenario)
    try:
        res = subprocess.run(
            [sys.executable, "-m", "forcetrace", "run", scenario, *FRANKA, *FT[sensor],
             "--out", str(out), "--namespace", f"ft-bench/{uuid.uuid4().hex}"],
            cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    finally:
        stop(bench)
    m = json.loads((out / "metrics.json").read_text())
    summary = json.loads((out / "records" / "franka.json").read_text())
    row = {"scenario": scenario, "sensor": sensor, "exit": res.returncode, "status": m["status"],
           "failure": m.get("failure"), **{k: m.get(k) for k in KEYS},
           "motions": summary.get("motions"), "held_samples": summary.get("held_samples"),
           "dropped_samples": summary.get("dropped_samples"),
           "sensor_lost": summary.get("sensor_lost"),
           "reflexes": summary.get("reflexes")}  # fmt: skip
    text = res.stdout + res.stderr
    row["libfranka_errors"] = text.count("libfranka error")
    row["communication_constraints_violation"] = text.count("communication_constraints")
    return row


def killed_controller(tmp: Path, during: str) -> dict[str, Any]:
    """The controller killed 0.5 s into the approach (the arm moving fastest) or 3 s into
    the trace (in contact)."""
    log_file = tmp / f"motion-{during}.npz"
    bench = start_bench("plate_real", "--log", str(log_file))
    out = tmp / f"killed-{during}"
    ns = f"ft-bench/{uuid.uuid4().hex}"
    run = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "run", "plate_real", *FRANKA, *FT["netft"],
         "--out", str(out), "--namespace", ns],
        cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        log = out / "logs" / "controller.log"
        marker = "phase trace" if during == "trace" else "approaching"
        while not (log.is_file() and marker in log.read_text(errors="replace")):
            time.sleep(0.05)
        time.sleep(3.0 if during == "trace" else 0.5)
        pid = next(int(p) for p in os.listdir("/proc") if _is_controller(p, ns))
        t_kill = time.monotonic()
        os.kill(pid, 9)
        _, stderr = run.communicate(timeout=60)
    finally:
        stop(bench)
    z = np.load(log_file)
    rest = stop_after(z, t_kill)
    before = (z["wall_s"] < t_kill) & (z["wall_s"] > t_kill - 0.5)
    return {
        "during": during,
        "exit": run.returncode,
        "named": "service 'controller' failed" in stderr,
        "speed_share_before_kill": float(z["speed_share"][before].max()),
        "rest_within_s": rest.wall_s,
        "rest_within_robot_ms": rest.robot_ms,  # the robot's own servo ticks
        "peak_force_after_kill_n": rest.peak_force_n,
        "force_set_n": 2.0,
    }


def _is_controller(pid: str, ns: str) -> bool:
    return (
        pid.isdigit() and b"services.controller" in _cmdline(pid) and ns.encode() in _cmdline(pid)
    )


def _cmdline(pid: str) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument(
        "--out", type=Path, default=None,
        help="the JSON written (default: results/franka.json; with --killed-only "
        "results/franka_killed.json, so the full runs' file is not overwritten)",
    )  # fmt: skip
    ap.add_argument("--sensors", default="netft,robot", help="netft, robot or both")
    ap.add_argument("--killed-only", action="store_true", help="only the killed controller")
    args = ap.parse_args()
    if args.out is None:
        args.out = KILLED_RESULTS if args.killed_only else RESULTS
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        sensors = [x for x in args.sensors.split(",") if x]
        jobs = [] if args.killed_only else [
            (sc, sensor, i) for sensor in sensors for sc in ("plate_real", "dome_real")
            for i in range(args.runs)
        ]  # fmt: skip
        for scenario, sensor, i in jobs:
            row = one_run(scenario, Path(tmp) / f"{scenario}-{sensor}-{i}", sensor)
            rows.append(row)
            sys.stdout.write(json.dumps(row) + "\n")
            sys.stdout.flush()
        killed = [killed_controller(Path(tmp), during) for during in ("approach", "trace")]
    sys.stdout.write(json.dumps(killed) + "\n")
    args.out.write_text(json.dumps({
        "machine": machine(), "commit": commit(), "date": dt.date.today().isoformat(),
        "command": " ".join(["python benchmarks/bench_franka.py", *sys.argv[1:]]),
        "rows": rows, "killed_controller": killed,
    }, indent=1) + "\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
