"""The generator's scenarios (``common.generate``) on seeds nobody tuned for: the share that
traces within every target, the refused (no reachable approach or path) and the failed,
with the start pose each drew. In-process lockstep runs on a process pool.

Seeds used while developing: 0-49 (the tests use 0-3), the bumps and dents among 100-399
(docs/results.md names them), and 9006, 9039, 9055 and 9068 of the held-out ranges, whose
failures became tests (an approach out of the workspace box, a trace into a joint limit, a
start inside a cylinder's simulated cap), and the few docs/results.md names as looked at;
held out: the rest from 9000 onward (9000-9039 the first set, 9040-9079 the second:
``--first 9040``; 9080, 20000 and 30000 more). Every run's first contact
(``touch_force_peak_ratio``) is summarised too.

    python benchmarks/bench_generator.py [--first 9000] [--count 40] [--workers 2]
                                         [--set KEY=VALUE ...] [--out FILE]

Writes ``benchmarks/results/generator.json`` (machine, commit, date, command, every row).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_builtins import commit, machine  # noqa: E402
from benchmarks.bench_envelope import run_one, table, within_targets  # noqa: E402
from common.generate import random_scenario_dict, shape_error, start_pose  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "generator.json"


def job(args: tuple[int, list[str]]) -> dict[str, Any]:
    seed, overrides = args
    data = random_scenario_dict(seed)
    how, _ = start_pose(data["workpiece"], seed)
    shape, _ = shape_error(data["workpiece"], seed, data["path"])
    wp = data["workpiece"]
    label = f"{seed} {wp['kind']} {data['path']['kind']} start {how}"
    label += f", {shape}" if shape else ""
    row = run_one((label, data, overrides))
    row.update(seed=seed, kind=wp["kind"], start=how, shape=shape, force=data["task"]["force"])
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--first", type=int, default=9000)
    ap.add_argument("--count", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE on every scenario")
    ap.add_argument("--out", type=Path, default=RESULTS, help="the JSON written")
    args = ap.parse_args()
    seeds = list(range(args.first, args.first + args.count))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(job, [(seed, args.set) for seed in seeds]))
    ok = [r for r in rows if within_targets(r)]
    refused = [r for r in rows if r.get("refused")]
    failed = [r for r in rows if r.get("failure")]
    traced = len(rows) - len(refused)
    shaped = [r for r in rows if r["shape"] and not r.get("refused")]
    shaped_ok = [r for r in shaped if within_targets(r)]
    summary = (
        f"{len(ok)} of {len(rows)} within every target ({len(ok) / len(rows):.0%}; "
        f"{len(ok) / max(traced, 1):.0%} of the {traced} not refused), {len(refused)} refused, "
        f"{len(failed)} failed; of them another shape than the CAD: {len(shaped_ok)} of "
        f"{len(shaped)} within every target; seeds {seeds[0]}-{seeds[-1]}, "
        f"{time.perf_counter() - t0:.0f} s"
    )
    peaks = [(r["touch_force_peak_ratio"], r["seed"]) for r in rows
             if r.get("touch_force_peak_ratio") is not None]  # fmt: skip
    if peaks:
        worst, worst_seed = max(peaks)
        over = sum(1 for p, _ in peaks if p > 1.2)
        summary += (
            f"\nfirst contact: the true force's peak in seek and press at most {worst:.2f} x "
            f"the set force (seed {worst_seed}), {over} of {len(peaks)} over 1.2"
        )
    sys.stdout.write(table(rows, "generator") + "\n" + summary + "\n")
    keep = ("label", "seed", "kind", "start", "shape", "force", "refused", "failure",
            "lateral_error_rms_mm", "force_error_rms_n", "normal_error_rms_deg",
            "used_normal_error_rms_deg", "no_contact_ticks", "coverage",
            "touch_force_peak_ratio")  # fmt: skip
    args.out.write_text(json.dumps({
        "machine": machine(), "commit": commit(), "date": dt.date.today().isoformat(),
        "command": " ".join(["python benchmarks/bench_generator.py", *sys.argv[1:]]),
        "summary": summary, "rows": [{k: r.get(k) for k in keep} for r in rows],
    }, indent=1) + "\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
