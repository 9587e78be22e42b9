"""Benchmark: accuracy of the whole loop on every built-in scenario at friction 0.1, 0.3, 0.5
(in-process, lockstep: identical samples to the distributed run), and the distributed loop's
speed: the lockstep real-time factor against the in-process one (same benchmark run), the
State(k) -> Command(k) latency in real time (dome_arc five times, ~60 s, dashboard on), the
per-node time budget from the services' own stamps, and the transport/process settings tried
(each variant and the baseline alternate, ``--reps`` times, medians printed side by side).

    .venv/bin/python benchmarks/bench_loop.py              # everything (~15-25 min on 2 cores)
    .venv/bin/python benchmarks/bench_loop.py --quick      # friction 0.3, fewer repetitions
    .venv/bin/python benchmarks/bench_loop.py --transport  # only the loop-speed part
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import uuid
from multiprocessing import Pool
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


from common.config import load_scenario  # noqa: E402
from common.latency import format_budget, node_budget  # noqa: E402
from common.runfolder import SUMMARY_METRICS, format_metric  # noqa: E402
from forcetrace.run import execute_run  # noqa: E402

BUILTINS = ["plate_line", "plate_sine_path", "sine_surface", "dome_arc", "cylinder_cross"]


def one(job: tuple[str, float, str]) -> tuple[str, float, str, dict]:
    name, mu, variant = job
    overrides = [f"workpiece.friction={mu}"]
    if variant == "fixed":
        overrides.append("task.normal_update=false")
    sc = load_scenario(name, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        m = execute_run(sc, Path(tmp) / "run", inprocess=True).metrics
    return name, mu, variant, m


def table(rows: list[tuple[str, float, str, dict]]) -> str:
    head = "| scenario | mu | normal | " + " | ".join(k[1] for k in SUMMARY_METRICS) + " |"
    out = [head, "|" + "---|" * (3 + len(SUMMARY_METRICS))]
    for name, mu, variant, m in rows:
        cells = [format_metric(m, k, f) for k, _, f in SUMMARY_METRICS]
        out.append(f"| {name} | {mu} | {variant} | " + " | ".join(cells) + " |")
    return "\n".join(out)


# variant name -> (environment of every service, scenario overrides); "baseline" = defaults
VARIANTS: dict[str, tuple[dict[str, str], list[str]]] = {
    "defaults (spin 2 ms, controller pinned, gc.freeze)": ({}, []),
    "no CPU pinning": ({"FORCETRACE_AFFINITY": ""}, []),
    "no spin (block at once)": ({}, ["run.spin_wait=0"]),
    "spin 1 ms": ({}, ["run.spin_wait=0.001"]),
    "ZENOH_RUNTIME rx: 1 thread": ({"ZENOH_RUNTIME": "(rx: (worker_threads: 1))"}, []),
    "no gc.freeze()": ({"FORCETRACE_GC": "default"}, []),
    "gc off in the loop": ({"FORCETRACE_GC": "off"}, []),
    "Unix sockets between services": ({"FORCETRACE_LOCAL_LINK": "unix"}, []),
    "nice -10 for robot_sim + controller": ({"FORCETRACE_PRIORITY": "nice"}, []),
    "SCHED_FIFO for robot_sim + controller": ({"FORCETRACE_PRIORITY": "fifo"}, []),
    "robot_sim sleeps to the tick (no 0.2 ms poll)": ({"FORCETRACE_SLEEP_MARGIN": "0"}, []),
}  # fmt: skip


def distributed(
    name: str, overrides: list[str], env: dict[str, str], records: Path | None = None,
    dashboard: bool = False,
) -> dict:  # fmt: skip
    """One distributed run; its metrics (and its records kept in ``records`` if given)."""
    old = dict(os.environ)
    os.environ.update(env)
    try:
        sc = load_scenario(name, overrides)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            dash = ["--save", str(out / "recording.rrd")] if dashboard else None
            m = execute_run(
                sc, out, namespace=f"bench/{uuid.uuid4().hex[:8]}", log_level="ERROR",
                dashboard=dash,
            ).metrics  # fmt: skip
            if records is not None:
                shutil.copytree(out / "records", records, dirs_exist_ok=True)
    finally:
        os.environ.clear()
        os.environ.update(old)
    return m


def med(ms: list[dict], key: str) -> float:
    vals = [m[key] for m in ms if m.get(key) is not None]
    if not vals:  # name the cause, never print nan
        why = "; ".join(str(m.get("failure") or m.get("status")) for m in ms)
        raise SystemExit(f"bench_loop: no run measured {key!r} ({why})")
    return float(statistics.median(vals))


def transport(name: str, reps: int, variants: list[str]) -> str:
    out = []
    sc = load_scenario(name)
    with tempfile.TemporaryDirectory() as tmp:
        ip = [execute_run(sc, Path(tmp) / f"ip{i}", inprocess=True).metrics for i in range(reps)]
        budget_dir = Path(tmp) / "budget"
        runs: dict[str, list[dict]] = {v: [] for v in variants}
        for r in range(reps):  # alternate, so the machine's drift hits every variant alike
            for v in variants:
                env, sets = VARIANTS[v]
                keep = budget_dir if (r == 0 and v == variants[0]) else None
                runs[v].append(distributed(name, sets, env, keep))
        base = runs[variants[0]]
        rtf_ip, rtf_d = med(ip, "realtime_factor"), med(base, "realtime_factor")
        out.append(
            f"{name} lockstep real-time factor (median of {reps}): distributed {rtf_d:.2f}, "
            f"in-process {rtf_ip:.2f} (distributed = {100 * rtf_d / rtf_ip:.0f} % of "
            "in-process); targets >= 2 and >= 50 %"
        )
        out.append("")
        out.append("| variant (lockstep, dome_arc) | real-time factor | vs baseline | "
                   "State->Command p50 [us] | p99 [us] |")  # fmt: skip
        out.append("|---|---|---|---|---|")
        for v in variants:
            rtf = med(runs[v], "realtime_factor")
            out.append(
                f"| {v} | {rtf:.2f} | {rtf / rtf_d:.2f}x | {med(runs[v], 'latency_p50_us'):.0f}"
                f" | {med(runs[v], 'latency_p99_us'):.0f} |"
            )
        out.append("")
        out.append("Per-node budget, one baseline lockstep run (the services' own stamps):")
        out.append(format_budget(node_budget(budget_dir)))
    return "\n".join(out)


def realtime(name: str, runs: int) -> str:
    """Real time with the dashboard on: ``runs`` x dome_arc (~12 s each), pooled."""
    ms, out = [], []
    with tempfile.TemporaryDirectory() as tmp:
        budget_dir = Path(tmp) / "budget"
        for i in range(runs):
            ms.append(
                distributed(name, ["mode=realtime"], {}, budget_dir if i == 0 else None, True)
            )
        ticks = sum(m.get("total_ticks", 0) for m in ms)
        late = sum(m.get("late_ticks", 0) or 0 for m in ms)
        late_cmd = sum(m.get("late_commands", 0) or 0 for m in ms)
        lat_max = max(m.get("latency_max_us", 0) for m in ms)
        burst = max(m.get("late_burst_max", 0) for m in ms)
        p50, p99 = med(ms, "latency_p50_us"), med(ms, "latency_p99_us")
        f_err, lat_err = med(ms, "force_error_rms_n"), med(ms, "lateral_error_rms_mm")
        out.append(
            f"real time, {name} x {runs} with the dashboard ({ticks / 1000:.0f} s, {ticks} "
            f"ticks): State->Command p50 {p50:.0f} us, p99 {p99:.0f} us, max {lat_max:.0f} us "
            f"(target p99 <= 500); late ticks {late} ({1e5 * late / max(ticks, 1):.0f} per "
            f"10^5, target <= 10); late commands {late_cmd} "
            f"({100 * late_cmd / max(ticks, 1):.1f} %), longest burst {burst} ticks; force "
            f"error RMS {f_err:.4f} N, lateral {lat_err:.4f} mm, status "
            f"{[m['status'] for m in ms]}"
        )
        out.append("")
        out.append("Per-node budget, the first real-time run:")
        out.append(format_budget(node_budget(budget_dir)))
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--transport", action="store_true", help="only the loop-speed part")
    ap.add_argument("--reps", type=int, default=None, help="repetitions per variant")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    reps = args.reps or (2 if args.quick else 3)
    variants = list(VARIANTS)[:4] if args.quick else list(VARIANTS)
    if args.transport:
        sys.stdout.write(transport("dome_arc", reps, variants) + "\n\n")
        sys.stdout.write(realtime("dome_arc", 2 if args.quick else 5) + "\n")
        return
    mus = [0.3] if args.quick else [0.1, 0.3, 0.5]
    jobs = [(n, mu, "estimated") for mu in mus for n in BUILTINS]
    jobs += [(n, 0.3, "fixed") for n in ("dome_arc", "cylinder_cross")]
    with Pool(2) as pool:
        rows = pool.map(one, jobs)
    sys.stdout.write(table(rows) + "\n\n")
    sys.stdout.write(transport("dome_arc", reps, variants) + "\n\n")
    sys.stdout.write(realtime("dome_arc", 2 if args.quick else 5) + "\n")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                [r[3] | {"scenario": r[0], "mu": r[1], "variant": r[2]} for r in rows], indent=1
            )
        )


if __name__ == "__main__":
    main()
