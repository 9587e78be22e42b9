"""Benchmark: a sweep's wall time against points x single-run time / cores (the target:
<= 1.2x). Both sides in the same call: the single run (in-process dome_arc, the median of
``--single`` runs) and the sweep of ``--points`` random points (friction, force, speed) on the
local pool, or on Ray with ``--ray local``.

    .venv/bin/python benchmarks/bench_sweep.py                  # 200 points (~25 min here)
    .venv/bin/python benchmarks/bench_sweep.py --points 20      # a quicker look
    .venv/bin/python benchmarks/bench_sweep.py --points 20 --ray local
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RANGES = ["workpiece.friction=0.1:0.5", "task.force=1.0:4.0", "path.speed=0.01:0.03"]


def say(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def timed(cmd: list[str]) -> float:
    t0 = time.monotonic()
    env = dict(os.environ, RERUN_ANALYTICS="0")
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"failed ({res.returncode}): {' '.join(cmd)}\n{res.stderr[-2000:]}")
    return time.monotonic() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="dome_arc")
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--single", type=int, default=3, help="single runs timed (median)")
    ap.add_argument("--ray", default=None, metavar="ADDRESS")
    args = ap.parse_args()
    cores = len(os.sched_getaffinity(0))
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        # a single point as the sweep runs it: one in-process run in a fresh process
        singles = [
            timed(
                [
                    py,
                    "-m",
                    "forcetrace",
                    "run",
                    args.scenario,
                    "--inprocess",
                    "--no-report",
                    "--out",
                    f"{tmp}/single{i}",
                ]
            )  # fmt: skip
            for i in range(args.single)
        ]
        t1 = statistics.median(singles)
        cmd = [py, "-m", "forcetrace", "sweep", args.scenario, "--out", f"{tmp}/sweep",
               "--random", str(args.points), "--seed", "1"]  # fmt: skip
        for r in RANGES:
            cmd += ["--range", r]
        if args.ray:
            cmd += ["--ray", args.ray]
        t0 = time.monotonic()
        env = dict(os.environ, RERUN_ANALYTICS="0")
        res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        tn = time.monotonic() - t0
        if res.returncode not in (0, 1):  # 1: some points failed, still a finished sweep
            raise SystemExit(f"sweep failed ({res.returncode}):\n{res.stderr[-2000:]}")
        failed = res.stdout.strip().splitlines()[-2] if res.stdout.strip() else ""
    ideal = args.points * t1 / cores
    say(f"{args.scenario}: single in-process run {t1:.1f} s (median of {args.single}: "
        f"{', '.join(f'{s:.1f}' for s in singles)}), {cores} cores")  # fmt: skip
    say(f"sweep of {args.points} points ({'Ray ' + args.ray if args.ray else 'local pool'}): "
        f"{tn:.0f} s; points x single / cores = {ideal:.0f} s; ratio {tn / ideal:.2f} "
        f"(target <= 1.2)")  # fmt: skip
    say(f"sweep said: {failed}")


if __name__ == "__main__":
    main()
