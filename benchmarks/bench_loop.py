"""Benchmark: accuracy of the whole loop on every built-in scenario at friction 0.1, 0.3, 0.5
(in-process, lockstep: identical samples to the distributed run), and the real-time factor
of the distributed lockstep loop against the in-process one, measured in the same run.

    .venv/bin/python benchmarks/bench_loop.py            # everything (~5-15 min on 2 cores)
    .venv/bin/python benchmarks/bench_loop.py --quick    # friction 0.3 only
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import uuid
from multiprocessing import Pool
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


from common.config import load_scenario  # noqa: E402
from common.runfolder import SUMMARY_METRICS, format_metric  # noqa: E402
from services.cli import execute_run  # noqa: E402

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


def transport(name: str = "dome_arc") -> str:
    sc = load_scenario(name)
    with tempfile.TemporaryDirectory() as tmp:
        ip = execute_run(sc, Path(tmp) / "ip", inprocess=True).metrics
        dist = execute_run(
            sc, Path(tmp) / "zenoh", namespace=f"bench/{uuid.uuid4().hex[:8]}", log_level="WARNING"
        ).metrics
    ratio = dist["realtime_factor"] / ip["realtime_factor"]
    return (
        f"{name} lockstep real-time factor: distributed {dist['realtime_factor']:.2f}, "
        f"in-process {ip['realtime_factor']:.2f} (distributed = {100 * ratio:.0f} % of in-process)"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    mus = [0.3] if args.quick else [0.1, 0.3, 0.5]
    jobs = [(n, mu, "estimated") for mu in mus for n in BUILTINS]
    jobs += [(n, 0.3, "fixed") for n in ("dome_arc", "cylinder_cross")]
    with Pool(2) as pool:
        rows = pool.map(one, jobs)
    sys.stdout.write(table(rows) + "\n\n")
    sys.stdout.write(transport() + "\n")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                [r[3] | {"scenario": r[0], "mu": r[1], "variant": r[2]} for r in rows], indent=1
            )
        )


if __name__ == "__main__":
    main()
