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
import os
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


def run(tmp: Path, name: str, *sets: str, inprocess: bool = True, env: dict | None = None) -> dict:
    out = tmp / f"{name}-{abs(hash(sets))}-{int(inprocess)}-{abs(hash(str(env)))}"
    cmd = [sys.executable, "-m", "forcetrace", "run", name, "--no-report", "--out", str(out),
           "--log-level", "WARNING"]  # fmt: skip
    cmd += ["--inprocess"] if inprocess else []
    for s in sets:
        cmd += ["--set", s]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, **(env or {})))  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    m["exit_code"] = res.returncode
    return m


def ok(m: dict) -> bool:
    return (
        m["exit_code"] == 0
        and m["no_contact_ticks"] == 0
        and all(m[k] is not None and m[k] <= v for k, v in TARGETS.items())
    )


def fmt(v: float | int | None, spec: str = "") -> str:
    """``v`` formatted, or "-" where the run did not measure it (never a made-up 0 or nan)."""
    return "-" if v is None else format(v, spec)


def accuracy(r: dict) -> str:
    """The lateral, force and normal RMS cells of a table row."""
    return (f"{fmt(r['lateral_error_rms_mm'], '.4f')} | {fmt(r['force_error_rms_n'], '.4f')} | "
            f"{fmt(r['normal_error_rms_deg'], '.3f')}")  # fmt: skip


def pick(how, rows: list[dict], key: str) -> float | None:  # type: ignore[no-untyped-def]
    """The worst of ``key`` over the rows that measured it (None: none did)."""
    vals = [r[key] for r in rows if r.get(key) is not None]
    return how(vals) if vals else None


def derived(r: dict, lockstep_trace_s: float) -> dict:
    """The ratios of a real-time run, each None where a figure it needs is missing."""
    ticks, period = r["servo_ticks"], r["control_period_s"]
    out: dict = dict.fromkeys(("late_per_1e5_periods", "overruns_per_1e5_ticks",
                               "p99_share_of_period", "trace_vs_lockstep"))  # fmt: skip
    if ticks and period and r["late_commands"] is not None:
        out["late_per_1e5_periods"] = r["late_commands"] / (ticks * 0.001 / period) * 1e5
    if ticks and r["overrun_ticks"] is not None:
        out["overruns_per_1e5_ticks"] = r["overrun_ticks"] / ticks * 1e5
    if period and r["latency_p99_us"] is not None:
        out["p99_share_of_period"] = r["latency_p99_us"] / (period * 1e6)
    if r["trace_time_s"] is not None and lockstep_trace_s:
        out["trace_vs_lockstep"] = r["trace_time_s"] / lockstep_trace_s - 1
    return out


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
            fifo = run(tmp, "dome_real", inprocess=False, env={"FORCETRACE_PRIORITY": "auto"})
            data["lockstep"].append({
                "inprocess_rtf": inp["realtime_factor"], "distributed_rtf": dist["realtime_factor"],
                "distributed_fifo_rtf": fifo["realtime_factor"],
                "failures": {
                    what: f"exit {m['exit_code']}: {m.get('failure')}"
                    for what, m in (("in-process", inp), ("distributed", dist), ("auto", fifo))
                    if m["exit_code"] != 0
                },
            })  # fmt: skip
        say("\nLockstep, dome_real at the default rate (distributed, in-process and distributed "
            "at FORCETRACE_PRIORITY=auto in turn):\n\n| run | distributed RTF | in-process RTF "
            "| share | distributed, auto | its share |\n|---|---|---|---|---|---|\n")  # fmt: skip
        for i, r in enumerate(data["lockstep"], 1):
            d, p, f = r["distributed_rtf"], r["inprocess_rtf"], r["distributed_fifo_rtf"]
            share = d / p if d is not None and p else None
            share_f = f / p if f is not None and p else None
            say(f"| {i} | {fmt(d, '.2f')} | {fmt(p, '.2f')} | {fmt(share, '.0%')} | "
                f"{fmt(f, '.2f')} | {fmt(share_f, '.0%')} |\n")  # fmt: skip
        for i, r in enumerate(data["lockstep"], 1):
            for what, why in r["failures"].items():
                say(f"\nlockstep run {i} ({what}) failed ({why}): its RTF is not a result\n")
        speed = 0.006 if args.quick else 0.0021  # dome_real's path: ~20 s / ~60 s of trace
        lock = run(tmp, "dome_real", f"path.speed={speed}")
        data["realtime"] = []
        for _ in range(args.runs):
            rt = run(tmp, "dome_real", "mode=realtime", f"path.speed={speed}", inprocess=False)
            r = {k: rt.get(k) for k in (
                "exit_code", "failure", "realtime_factor", "late_commands", "overrun_ticks",
                "servo_ticks", "latency_p50_us", "latency_p99_us", "trace_time_s",
                "control_period_s", *TARGETS, "no_contact_ticks",
            )}  # fmt: skip
            r["lockstep_trace_time_s"] = lock["trace_time_s"]
            r.update(derived(r, lock["trace_time_s"]))
            data["realtime"].append(r)
        say(
            f"\nReal time, dome_real at {speed * 1e3:g} mm/s with the dashboard (targets: late "
            "<= 10 per 10^5 periods, overruns <= 100 per 10^5 ticks, RTF >= 0.99, p99 <= 40 % "
            "of the period, trace within 1 % of lockstep's; - : not measured, the run failed):"
            "\n\n| run | exit | RTF | late per 10^5 | overruns per 10^5 | p50 / p99 [us] | p99 "
            "share | trace vs lockstep | lateral [mm] | force [N] | normal [deg] |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n"
        )
        rts = data["realtime"]
        for i, r in enumerate(rts, 1):
            say(
                f"| {i} | {r['exit_code']} | {fmt(r['realtime_factor'], '.3f')} | "
                f"{fmt(r['late_per_1e5_periods'], '.0f')} ({fmt(r['late_commands'])}) | "
                f"{fmt(r['overruns_per_1e5_ticks'], '.0f')} ({fmt(r['overrun_ticks'])} of "
                f"{fmt(r['servo_ticks'])}) | {fmt(r['latency_p50_us'], '.0f')} / "
                f"{fmt(r['latency_p99_us'], '.0f')} | {fmt(r['p99_share_of_period'], '.0%')} | "
                f"{fmt(r['trace_vs_lockstep'], '+.2%')} | {accuracy(r)} |\n"
            )
        for i, r in enumerate(rts, 1):
            if r["exit_code"] != 0:
                say(f"\nrun {i} failed (exit {r['exit_code']}): {r['failure']}\n")
        worst = {
            "exit_code": max(r["exit_code"] for r in rts),
            "realtime_factor": pick(min, rts, "realtime_factor"),
            "late_per_1e5_periods": pick(max, rts, "late_per_1e5_periods"),
            "overruns_per_1e5_ticks": pick(max, rts, "overruns_per_1e5_ticks"),
            "p99_share_of_period": pick(max, rts, "p99_share_of_period"),
            "trace_vs_lockstep": pick(lambda xs: max(xs, key=abs), rts, "trace_vs_lockstep"),
            **{k: pick(max, rts, k) for k in TARGETS},
        }
        data["realtime_worst"] = worst
        say(
            f"| worst | {worst['exit_code']} | {fmt(worst['realtime_factor'], '.3f')} | "
            f"{fmt(worst['late_per_1e5_periods'], '.0f')} | "
            f"{fmt(worst['overruns_per_1e5_ticks'], '.0f')} | | "
            f"{fmt(worst['p99_share_of_period'], '.0%')} | "
            f"{fmt(worst['trace_vs_lockstep'], '+.2%')} | {accuracy(worst)} |\n"
        )
        say(f"\n(lockstep trace {lock['trace_time_s']:.3f} s)\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    say(f"\n{data['machine']}; commit {data['commit']}, {data['date']}; `{data['command']}`\n")


if __name__ == "__main__":
    main()
