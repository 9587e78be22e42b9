"""Benchmark: what the live dashboard costs the loop, measured inside one run.

Whole runs with and without the dashboard differ by +-25 % from run to run on a shared
2-core machine, far more than the effect sought (5 %). So this measures within one long
distributed lockstep run: the dashboard process is alternately frozen (SIGSTOP) and running
(SIGCONT) in windows of ``--window`` seconds, and the loop's real-time factor is computed per
window from the simulator's own per-tick wall-clock stamps. Each running window is compared
with the mean of the two frozen windows around it, so slow drifts of the machine cancel.

What differs between the windows is everything the dashboard process does: decoding the
telemetry, forward kinematics, Rerun logging, writing the recording, its Zenoh threads. What
does not differ: the services publish their 50 Hz telemetry and the launcher's router
forwards it in both (a frozen subscriber is still declared); that part is three extra small
messages every 20 ticks.

    .venv/bin/python benchmarks/bench_dashboard.py               # ~1 min on 2 cores
    .venv/bin/python benchmarks/bench_dashboard.py --speed 0.002 --window 2
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.config import load_scenario  # noqa: E402
from common.messages import GroundTruth  # noqa: E402
from common.records import read_record  # noqa: E402
from forcetrace.launcher import Launcher  # noqa: E402

SETTLE_S = 0.15  # s dropped at the start of each window (the switch itself)
WARMUP_S = 6.0  # s of loop dropped at the start (the dashboard's imports and first frames)


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process [s] (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Toggler(threading.Thread):
    """Freezes and thaws the launcher's dashboard process every ``window`` seconds."""

    def __init__(self, launcher: Launcher, window: float) -> None:
        super().__init__(daemon=True)
        self.launcher = launcher
        self.window = window
        self.stop = threading.Event()
        # (wall_ns at the switch, dashboard running after it, its cpu seconds at the switch)
        self.switches: list[tuple[int, bool, float]] = []

    def run(self) -> None:
        while not self.stop.is_set() and "dashboard" not in self.launcher.procs:
            time.sleep(0.01)
        proc = self.launcher.procs.get("dashboard")
        if proc is None:
            return
        running = True
        try:
            while not self.stop.wait(self.window) and proc.poll() is None:
                running = not running
                os.kill(proc.pid, signal.SIGCONT if running else signal.SIGSTOP)
                self.switches.append((time.time_ns(), running, cpu_seconds(proc.pid)))
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)


def window_rates(
    wall_ns: np.ndarray, switches: list[tuple[int, bool, float]], dt: float, t_from_ns: int
) -> list[tuple[bool, float, float]]:
    """(dashboard running, loop real-time factor, dashboard cpu share) per whole window."""
    out = []
    for (t0, running, c0), (t1, _, c1) in zip(switches, switches[1:], strict=False):
        a = t0 + int(SETTLE_S * 1e9)
        if a < t_from_ns or t1 <= a:
            continue
        n = int(np.count_nonzero((wall_ns >= a) & (wall_ns < t1)))
        span = (t1 - a) * 1e-9
        if n == 0:
            continue
        out.append((running, n * dt / span, (c1 - c0) / ((t1 - t0) * 1e-9)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="plate_line")
    ap.add_argument("--speed", type=float, default=0.003, help="m/s along the path (long run)")
    ap.add_argument("--window", type=float, default=1.0, help="s per frozen/running window")
    args = ap.parse_args()
    sc = load_scenario(args.scenario, [f"path.speed={args.speed}", "run.max_time=600"])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        launcher = Launcher(
            sc, out, f"bench-dash/{uuid.uuid4().hex[:8]}", log_level="WARNING",
            dashboard=["--save", str(Path(tmp) / "recording.rrd")],
        )  # fmt: skip
        toggler = Toggler(launcher, args.window)
        toggler.start()
        try:
            res = launcher.run()
        finally:
            toggler.stop.set()
            toggler.join(timeout=5)
        truths = [GroundTruth.decode(p) for p in read_record(out / "records" / "robot_sim.msgpack")]
    wall = np.array([t.wall_ns for t in truths], dtype=np.int64)
    t_from = int(wall[0] + WARMUP_S * 1e9)
    wins = window_rates(wall, toggler.switches, sc.run.dt, t_from)
    ratios, shares = [], []
    for i in range(1, len(wins) - 1):
        on, rtf, share = wins[i]
        before, after = wins[i - 1], wins[i + 1]
        if on and not before[0] and not after[0]:
            ratios.append(rtf / (0.5 * (before[1] + after[1])))
            shares.append(share)
    if len(ratios) < 3:
        sys.exit(f"too few window triples ({len(ratios)}): make the run longer (--speed)")
    r = np.array(ratios)
    mean, sd = float(r.mean()), float(r.std(ddof=1))
    half = 1.96 * sd / math.sqrt(len(r))
    rtf_on = np.mean([w[1] for w in wins if w[0]])
    rtf_off = np.mean([w[1] for w in wins if not w[0]])
    sys.stdout.write(
        f"{args.scenario} at {args.speed} m/s, one distributed lockstep run of "
        f"{res.wall_s:.1f} s wall, {len(truths)} ticks, windows of {args.window:.1f} s:\n"
        f"  loop real-time factor, dashboard running {rtf_on:.3f}, frozen {rtf_off:.3f}\n"
        f"  running / frozen (each running window against its two neighbours, n={len(r)}): "
        f"mean {mean:.3f} (95 % CI {mean - half:.3f} to {mean + half:.3f}), "
        f"median {float(np.median(r)):.3f}\n"
        f"  slow-down {100 * (1 - mean):+.1f} % (CI {100 * (1 - mean - half):+.1f} to "
        f"{100 * (1 - mean + half):+.1f} %); within 5 %: "
        f"{'yes' if mean - half > 0.95 else 'not shown'}\n"
        f"  the dashboard's own CPU while running: {100 * float(np.mean(shares)):.1f} %"
        " of one core\n"
    )


if __name__ == "__main__":
    main()
