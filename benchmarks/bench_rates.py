"""The two clocks measured: the scenarios at 1000, 500, 250 and 200 Hz of control (lockstep,
in-process: the same samples as distributed), lockstep distributed against in-process at the
default rate, and a real-time run of dome_real with the dashboard on for a minute of trace
against the same scenario in lockstep (both sides of every ratio in this run).

    python benchmarks/bench_rates.py            # everything (~12 min on a 2-vCPU VM)
    python benchmarks/bench_rates.py --quick    # the real-time run with 20 s of trace

Writes ``benchmarks/results/rates.json`` and prints the tables of docs/results.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_builtins import commit, machine  # noqa: E402

RATES = (1000, 500, 250, 200)  # 200: the default
SCENARIOS = ("dome_real", "plate_real", "cylinder_cross", "sine_surface")
TARGETS = {"lateral_error_rms_mm": 0.1, "force_error_rms_n": 0.05, "normal_error_rms_deg": 1.0}
RESULTS = ROOT / "benchmarks" / "results" / "rates.json"


def run(tmp: Path, name: str, *sets: str, inprocess: bool = True) -> dict:
    out = tmp / f"{name}-{abs(hash(sets))}-{int(inprocess)}"
    cmd = [sys.executable, "-m", "forcetrace", "run", name, "--no-report", "--out", str(out),
           "--log-level", "WARNING"]  # fmt: skip
    cmd += ["--inprocess"] if inprocess else []
    for s in sets:
        cmd += ["--set", s]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    m = json.loads((out / "metrics.json").read_text())
    m["exit_code"] = res.returncode
    return m


def ok(m: dict) -> bool:
    return (
        m["exit_code"] == 0
        and m["no_contact_ticks"] == 0
        and all(m[k] is not None and m[k] <= v for k, v in TARGETS.items())
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--runs", type=int, default=3, help="repetitions of the speed and real-time runs"
    )
    args = p.parse_args()
    command = "python benchmarks/bench_rates.py" + (" --quick" * args.quick)
    command += f" --runs {args.runs}" if args.runs != 3 else ""
    data: dict = {"machine": machine(), "commit": commit(), "date": dt.date.today().isoformat(),
                  "command": command}  # fmt: skip
    say = sys.stdout.write
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        data["rates"] = {}
        for rate in RATES:
            rows = {}
            for name in SCENARIOS:
                m = run(tmp, name, f"run.control_rate={rate}")
                rows[name] = {k: m[k] for k in (*TARGETS, "no_contact_ticks", "trace_time_s")}
                rows[name]["within_targets"] = ok(m)
            data["rates"][rate] = rows
            say(f"\n{rate} Hz (lockstep):\n\n| scenario | lateral RMS [mm] | force RMS [N] | "
                "normal RMS [deg] | no-contact ticks | trace [s] | within targets |\n"
                "|---|---|---|---|---|---|---|\n")  # fmt: skip
            for name, r in rows.items():
                verdict = "yes" if r["within_targets"] else "NO"
                say(f"| {name} | {r['lateral_error_rms_mm']:.4f} | {r['force_error_rms_n']:.4f} | "
                    f"{r['normal_error_rms_deg']:.3f} | {r['no_contact_ticks']} | "
                    f"{r['trace_time_s']:.3f} | {verdict} |\n")  # fmt: skip
        # the machine's minutes differ (a shared VM): each pair and each real-time run is
        # repeated, every run printed, the worst of each figure against its target
        data["lockstep"] = []
        for _ in range(args.runs):
            inp = run(tmp, "dome_real")
            dist = run(tmp, "dome_real", inprocess=False)
            data["lockstep"].append({
                "inprocess_rtf": inp["realtime_factor"], "distributed_rtf": dist["realtime_factor"],
            })  # fmt: skip
        say("\nLockstep, dome_real at the default rate (distributed and in-process in turn):\n\n"
            "| run | distributed RTF | in-process RTF | share |\n|---|---|---|---|\n")  # fmt: skip
        for i, r in enumerate(data["lockstep"], 1):
            say(f"| {i} | {r['distributed_rtf']:.2f} | {r['inprocess_rtf']:.2f} | "
                f"{r['distributed_rtf'] / r['inprocess_rtf']:.0%} |\n")  # fmt: skip
        speed = 0.006 if args.quick else 0.0021  # dome_real's path: ~20 s / ~60 s of trace
        lock = run(tmp, "dome_real", f"path.speed={speed}")
        data["realtime"] = []
        for _ in range(args.runs):
            rt = run(tmp, "dome_real", "mode=realtime", f"path.speed={speed}", inprocess=False)
            r = {k: rt.get(k) for k in (
                "exit_code", "realtime_factor", "late_commands", "overrun_ticks", "servo_ticks",
                "latency_p50_us", "latency_p99_us", "trace_time_s", "control_period_s", *TARGETS,
                "no_contact_ticks",
            )}  # fmt: skip
            r["lockstep_trace_time_s"] = lock["trace_time_s"]
            periods = max((r["servo_ticks"] or 0) * 0.001 / r["control_period_s"], 1)
            r["late_per_1e5_periods"] = (r["late_commands"] or 0) / periods * 1e5
            r["overruns_per_1e5_ticks"] = (
                (r["overrun_ticks"] or 0) / max(r["servo_ticks"] or 0, 1) * 1e5
            )
            r["p99_share_of_period"] = r["latency_p99_us"] / (r["control_period_s"] * 1e6)
            r["trace_vs_lockstep"] = r["trace_time_s"] / lock["trace_time_s"] - 1
            data["realtime"].append(r)
        say(
            f"\nReal time, dome_real at {speed * 1e3:g} mm/s with the dashboard (targets: late "
            "<= 10 per 10^5 periods, overruns <= 100 per 10^5 ticks, RTF >= 0.99, p99 <= 40 % "
            "of the period, trace within 1 % of lockstep's):\n\n"
            "| run | exit | RTF | late per 10^5 | overruns per 10^5 | p50 / p99 [us] | p99 share "
            "| trace vs lockstep | lateral [mm] | force [N] | normal [deg] |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n"
        )
        for i, r in enumerate(data["realtime"], 1):
            say(
                f"| {i} | {r['exit_code']} | {r['realtime_factor']:.3f} | "
                f"{r['late_per_1e5_periods']:.0f} ({r['late_commands']}) | "
                f"{r['overruns_per_1e5_ticks']:.0f} ({r['overrun_ticks']} of {r['servo_ticks']}) | "
                f"{r['latency_p50_us']:.0f} / {r['latency_p99_us']:.0f} | "
                f"{r['p99_share_of_period']:.0%} | {r['trace_vs_lockstep']:+.2%} | "
                f"{r['lateral_error_rms_mm']:.4f} | {r['force_error_rms_n']:.4f} | "
                f"{r['normal_error_rms_deg']:.3f} |\n"
            )
        rts = data["realtime"]
        worst = {
            "exit_code": max(r["exit_code"] for r in rts),
            "realtime_factor": min(r["realtime_factor"] for r in rts),
            "late_per_1e5_periods": max(r["late_per_1e5_periods"] for r in rts),
            "overruns_per_1e5_ticks": max(r["overruns_per_1e5_ticks"] for r in rts),
            "p99_share_of_period": max(r["p99_share_of_period"] for r in rts),
            "trace_vs_lockstep": max((r["trace_vs_lockstep"] for r in rts), key=abs),
            **{k: max(r[k] for r in rts) for k in TARGETS},
        }
        data["realtime_worst"] = worst
        say(
            f"| worst | {worst['exit_code']} | {worst['realtime_factor']:.3f} | "
            f"{worst['late_per_1e5_periods']:.0f} | {worst['overruns_per_1e5_ticks']:.0f} | | "
            f"{worst['p99_share_of_period']:.0%} | {worst['trace_vs_lockstep']:+.2%} | "
            f"{worst['lateral_error_rms_mm']:.4f} | {worst['force_error_rms_n']:.4f} | "
            f"{worst['normal_error_rms_deg']:.3f} |\n"
        )
        say(f"\n(lockstep trace {lock['trace_time_s']:.3f} s)\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    say(f"\n{data['machine']}; commit {data['commit']}, {data['date']}; `{data['command']}`\n")


if __name__ == "__main__":
    main()
