"""Benchmark: tracing speed and probe alignment, scenario x speed x alignment law (in-process,
lockstep: the distributed run gives the same samples to the bit).

Targets (trace phase): alignment RMS <= 2 deg and max <= 5 deg; no tick without
contact; force error RMS <= 0.05 N at 15 mm/s and <= 0.1 N at 100 mm/s; lateral error RMS
<= 0.1 mm; normal error RMS <= 1 deg. Every row states its misses.

    .venv/bin/python benchmarks/bench_speed.py                 # 5 built-ins x 3 speeds x 2 laws
    .venv/bin/python benchmarks/bench_speed.py --mu 0.1 0.5    # other friction
    .venv/bin/python benchmarks/bench_speed.py --quick         # the default law only
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from multiprocessing import Pool
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.config import load_scenario  # noqa: E402
from forcetrace.run import execute_run  # noqa: E402

SCENARIOS = ["plate_line", "plate_sine_path", "sine_surface", "dome_arc", "cylinder_cross"]
SPEEDS = [0.015, 0.05, 0.1]  # m/s
LAWS = ["task", "nullspace"]


def targets(m: dict, speed: float) -> list[str]:
    """The targets this run misses (empty: all met)."""
    f_max = 0.05 if speed <= 0.015 else 0.1
    miss = []
    checks = [
        ("alignment RMS", m.get("alignment_rms_deg"), 2.0),
        ("alignment max", m.get("alignment_max_deg"), 5.0),
        ("force RMS", m.get("force_error_rms_n"), f_max),
        ("lateral RMS", m.get("lateral_error_rms_mm"), 0.1),
        ("normal RMS", m.get("normal_error_rms_deg"), 1.0),
    ]
    for label, v, bound in checks:
        if v is None or v > bound:
            miss.append(label)
    if m.get("no_contact_ticks") != 0:
        miss.append("contact")
    if m.get("status") != "ok":
        miss.append(f"run {m.get('status')}: {m.get('failure')}")
    return miss


def one(job: tuple[str, float, str, float]) -> tuple[tuple[str, float, str, float], dict]:
    name, speed, law, mu = job
    sc = load_scenario(
        name, [f"path.speed={speed}", f"controller.alignment={law}", f"workpiece.friction={mu}"]
    )
    with tempfile.TemporaryDirectory() as tmp:
        m = execute_run(sc, Path(tmp) / "run", inprocess=True).metrics
    return job, m


def fmt(v: object, spec: str) -> str:
    return format(v, spec) if isinstance(v, int | float) else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mu", type=float, nargs="+", default=[0.3])
    ap.add_argument("--quick", action="store_true", help="the default alignment law only")
    args = ap.parse_args()
    laws = LAWS[:1] if args.quick else LAWS
    jobs = [(n, v, law, mu) for mu in args.mu for n in SCENARIOS for v in SPEEDS for law in laws]
    with Pool(2) as pool:
        rows = pool.map(one, jobs)
    out = [
        "| scenario | mu | speed [mm/s] | alignment law | alignment RMS / max [deg] | "
        "no-contact ticks | force RMS [N] | lateral RMS [mm] | normal RMS [deg] | "
        "trace time [s] | misses |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    met = 0
    for (name, speed, law, mu), m in rows:
        miss = targets(m, speed)
        met += not miss
        out.append(
            f"| {name} | {mu} | {speed * 1e3:.0f} | {law} | "
            f"{fmt(m.get('alignment_rms_deg'), '.2f')} / {fmt(m.get('alignment_max_deg'), '.2f')}"
            f" | {fmt(m.get('no_contact_ticks'), 'd')} | {fmt(m.get('force_error_rms_n'), '.4f')}"
            f" | {fmt(m.get('lateral_error_rms_mm'), '.4f')} | "
            f"{fmt(m.get('normal_error_rms_deg'), '.3f')} | {fmt(m.get('trace_time_s'), '.2f')}"
            f" | {', '.join(miss) or '-'} |"
        )
    out.append("")
    out.append(f"{met} of {len(rows)} runs meet every target")
    sys.stdout.write("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
