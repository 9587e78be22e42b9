"""The re-tare in the air on a long trace: dome_real traced for a minute in lockstep
(``path.speed`` 2.1 mm/s, the realistic sensor drifting 0.01 N/sqrt(s)) with
``controller.retare_interval`` 0 (never), 10 and 20 s, over the sensor seeds 1-6; the
trace's errors, the lifts and the time they cost. Written to
``benchmarks/results/retare.json`` with the machine, commit, date and command.

    python benchmarks/bench_retare.py [--seeds 1-6] [--intervals 0,10,20] [--jobs 2]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_builtins import commit, machine  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "retare.json"
SPEED = 0.0021  # m/s: dome_real's path in 59 s
TARGETS = {"lateral_error_rms_mm": 0.1, "force_error_rms_n": 0.05, "normal_error_rms_deg": 1.0}
KEYS = (
    "lateral_error_rms_mm", "force_error_rms_n", "normal_error_rms_deg", "retares",
    "trace_time_s", "sim_time_s", "no_contact_ticks",
)  # fmt: skip


def one(job: tuple[int, float, tuple[str, ...]]) -> dict:
    from common.config import load_scenario
    from common.runfolder import compute_metrics, samples_columns
    from forcetrace.inprocess import run_inprocess

    seed, interval, extra = job
    sc = load_scenario(
        "dome_real",
        [f"seed={seed}", f"path.speed={SPEED}", f"controller.retare_interval={interval:g}",
         *extra],
    )  # fmt: skip
    res = run_inprocess(sc)
    m = compute_metrics(samples_columns(res.samples), res.path, sc.run.dt)
    row = {"seed": seed, "interval_s": interval, "failure": res.failure}
    row.update({k: m.get(k) for k in KEYS})
    row["within"] = res.failure is None and all(
        (m.get(k) is not None and m[k] <= v) for k, v in TARGETS.items()
    )
    return row


def seeds_arg(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("1-6"))
    ap.add_argument("--intervals", default="0,10,20")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE on every run")
    ap.add_argument("--out", type=Path, default=RESULTS, help="the JSON written")
    args = ap.parse_args(argv)
    intervals = [float(x) for x in args.intervals.split(",")]
    jobs = [(s, r, tuple(args.set)) for s in args.seeds for r in intervals]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one, jobs))
    summary = {}
    for r in intervals:
        sel = [x for x in rows if x["interval_s"] == r]
        summary[f"{r:g}"] = {
            "within": sum(x["within"] for x in sel), "runs": len(sel),
            **{f"mean_{k}": sum(x[k] for x in sel) / len(sel) for k in TARGETS},
            "mean_sim_time_s": sum(x["sim_time_s"] for x in sel) / len(sel),
        }  # fmt: skip
    for x in rows:
        sys.stdout.write(
            f"seed {x['seed']}  every {x['interval_s']:4g} s  lifts {x['retares']}  lateral "
            f"{x['lateral_error_rms_mm']:.4f} mm  force {x['force_error_rms_n']:.4f} N  normal "
            f"{x['normal_error_rms_deg']:.3f} deg  run {x['sim_time_s']:.1f} s"
            f"{'  within' if x['within'] else ''}\n"
        )
    for r, s in summary.items():
        sys.stdout.write(
            f"every {r:>3} s: {s['within']} of {s['runs']} within every target; means lateral "
            f"{s['mean_lateral_error_rms_mm']:.4f} mm, force {s['mean_force_error_rms_n']:.4f} N,"
            f" normal {s['mean_normal_error_rms_deg']:.3f} deg; run {s['mean_sim_time_s']:.1f} s"
            " simulated\n"
        )
    out = {
        "machine": machine(), "commit": commit(), "date": dt.date.today().isoformat(),
        "command": "python benchmarks/bench_retare.py " + " ".join(argv or sys.argv[1:]),
        "seconds": time.perf_counter() - t0, "summary": summary, "rows": rows,
    }  # fmt: skip
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
