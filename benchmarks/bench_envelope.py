"""The operating envelope under a realistic cell: every built-in, one-factor sweeps, and
random scenarios nobody tuned for; each against the nominal (CAD) and fixed normals.

Realistic default (``common.generate.realistic_cell``, seeded): F/T noise 0.05-0.15 N, an
unknown bias up to 1 N / 0.05 N m, drift 0.01 N/sqrt(s), 250-1000 Hz with sample hold,
0-3 ms command delay, 0-1 % lost commands, the real part moved by up to 3 mm and turned by
up to 2 deg from the nominal one, mu 0.1-0.6. In-process lockstep runs (the same samples as
distributed ones, to the bit), on a process pool.

    python benchmarks/bench_envelope.py [--random 50] [--workers 2] [--quick]

Prints one markdown table per part; targets (trace phase): lateral error RMS <= 0.1 mm,
normal force error RMS <= 0.05 N, normal error RMS <= 1 deg, no tick without contact,
coverage >= 0.98. A miss is marked with *.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import apply_overrides, resolve_scenario_path, scenario_from_dict  # noqa: E402
from common.errors import PathError  # noqa: E402
from common.generate import random_scenario_dict, realistic_cell  # noqa: E402

BUILTINS = ("plate_line", "plate_sine_path", "sine_surface", "dome_arc", "cylinder_cross")
REAL = ("dome_real", "plate_real")
VARIANTS = {
    "estimate": ["task.normal_source=estimate"],  # estimator.method = "fit" (the default)
    "model": ["task.normal_source=estimate", "estimator.method=model"],
    "algorithm1": ["task.normal_source=estimate", "estimator.method=friction"],
    "tangent": ["task.normal_source=estimate", "estimator.method=tangent"],
    "raw": ["task.normal_source=estimate", "estimator.method=raw"],
    "nominal": ["task.normal_source=nominal"],
    "fixed": ["task.normal_source=fixed"],
}
TARGETS = {
    "lateral_error_rms_mm": 0.1,
    "force_error_rms_n": 0.05,
    "normal_error_rms_deg": 1.0,
}


def _load(name: str) -> dict[str, Any]:
    import tomllib

    return tomllib.loads(resolve_scenario_path(name).read_text())


def realistic(name: str, seed: int) -> dict[str, Any]:
    """A built-in with a realistic cell drawn for it (dome_real/plate_real: their own)."""
    data = _load(name)
    if name in REAL:
        return data
    rng = np.random.default_rng([seed, 0xE7])
    cell = realistic_cell(rng, data["workpiece"])
    data.update(cell)
    data["seed"] = seed
    return data


def run_one(job: tuple[str, dict[str, Any], list[str]]) -> dict[str, Any]:
    """One in-process run: its metrics, or why it was refused or failed."""
    from common.runfolder import compute_metrics, samples_columns
    from forcetrace.inprocess import run_inprocess
    from services.planner.core import PlannerCore

    label, data, overrides = job
    data = apply_overrides(dict(data), list(overrides))
    row: dict[str, Any] = {"label": label}
    try:
        sc = scenario_from_dict(data)
        PlannerCore(sc)
    except PathError as exc:
        row["refused"] = str(exc)
        return row
    t0 = time.perf_counter()
    res = run_inprocess(sc)
    m = compute_metrics(samples_columns(res.samples), res.path, sc.run.dt, res.wall_s)
    row.update(m)
    row["failure"] = res.failure
    row["wall_s"] = time.perf_counter() - t0
    return row


def _cell(row: dict[str, Any], key: str, fmt: str) -> str:
    v = row.get(key)
    if not isinstance(v, int | float) or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    miss = key in TARGETS and v > TARGETS[key]
    return format(v, fmt) + ("*" if miss else "")


def within_targets(row: dict[str, Any]) -> bool:
    if row.get("refused") or row.get("failure"):
        return False
    ok = all(isinstance(row.get(k), float) and row[k] <= t for k, t in TARGETS.items())
    return ok and row.get("no_contact_ticks") == 0 and row.get("coverage", 0) >= 0.98


def table(rows: list[dict[str, Any]], title: str) -> str:
    head = (
        f"### {title}\n\n| case | lateral RMS [mm] | force RMS [N] | normal RMS [deg] | "
        "no-contact ticks | coverage | result |\n|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        if r.get("refused"):
            lines.append(f"| {r['label']} | | | | | | refused: {r['refused'][:70]} |")
            continue
        nc = r.get("no_contact_ticks", "n/a")
        result = "failed: " + r["failure"][:60] if r.get("failure") else (
            "ok" if within_targets(r) else "miss"
        )  # fmt: skip
        lines.append(
            f"| {r['label']} | {_cell(r, 'lateral_error_rms_mm', '.4f')} | "
            f"{_cell(r, 'force_error_rms_n', '.4f')} | {_cell(r, 'normal_error_rms_deg', '.3f')} "
            f"| {nc}{'*' if nc not in (0, 'n/a') else ''} | {_cell(r, 'coverage', '.3f')} | "
            f"{result} |"
        )
    return "\n".join(lines) + "\n"


def sweeps(base: dict[str, Any], quick: bool) -> list[tuple[str, list[str]]]:
    """One factor at a time on dome_real."""
    bias = np.array(base["sensor"]["bias"], dtype=float)
    bias_dir = bias[:3] / np.linalg.norm(bias[:3])
    pos = np.array(base["workpiece"]["position"], dtype=float)

    def part(mm: float, deg: float) -> list[str]:
        offset = np.array([0.6, -0.48, 0.64]) * mm * 1e-3  # a unit direction
        rpy = np.array([0.8, 0.6, 0.0]) * math.radians(deg)
        return [
            f"world.position=[{', '.join(f'{v:.6f}' for v in pos + offset)}]",
            f"world.rpy=[{', '.join(f'{v:.6f}' for v in rpy)}]",
        ]

    cases: list[tuple[str, list[str]]] = []
    for noise in (0.02, 0.1, 0.3):
        cases.append((f"noise {noise} N", [f"sensor.noise={noise}"]))
    for b in (0.0, 1.0, 2.0):
        vec = [*(bias_dir * b), *bias[3:]]
        cases.append((f"bias {b} N", [f"sensor.bias=[{', '.join(f'{v:.4f}' for v in vec)}]"]))
    for speed in (0.005, 0.015, 0.05, 0.1):
        cases.append((f"speed {speed * 1e3:.0f} mm/s", [f"path.speed={speed}"]))
    for force in (1.0, 5.0, 20.0):
        cases.append((f"force {force} N", [f"task.force={force}"]))
    for mu in (0.05, 0.3, 0.8):
        cases.append((f"mu {mu}", [f"world.friction={mu}"]))
    for mm, deg in ((0.0, 0.0), (2.5, 2.5), (5.0, 5.0)):
        cases.append((f"part {mm} mm / {deg} deg", part(mm, deg)))
    return cases[::3] if quick else cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--random", type=int, default=50, help="random scenarios (seeds 0..N-1)")
    ap.add_argument(
        "--first-seed", type=int, default=0,
        help="random seeds from this one on (50 and up were never looked at while tuning)",
    )  # fmt: skip
    ap.add_argument(
        "--random-only", action="store_true", help="only the random scenarios (no built-ins)"
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a third of the sweeps, 6 random")
    args = ap.parse_args()
    n_random = 6 if args.quick else args.random
    jobs: list[tuple[str, dict[str, Any], list[str]]] = []
    builtins = [] if args.random_only else BUILTINS + REAL
    for i, name in enumerate(builtins):
        data = realistic(name, 100 + i)
        for variant, ov in VARIANTS.items():
            jobs.append((f"{name} / {variant}", data, ov))
    base = _load("dome_real")
    for label, ov in [] if args.random_only else sweeps(base, args.quick):
        for variant in ("estimate", "nominal", "fixed"):
            jobs.append((f"dome_real {label} / {variant}", base, [*ov, *VARIANTS[variant]]))
    for seed in range(args.first_seed, args.first_seed + n_random):
        data = random_scenario_dict(seed)
        jobs.append((f"random {seed} ({data['workpiece']['kind']}, {data['path']['kind']})",
                     data, VARIANTS["estimate"]))  # fmt: skip
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(run_one, jobs, chunksize=1))
    wall = time.perf_counter() - t0
    n_b = len(builtins) * len(VARIANTS)
    n_s = len(rows) - n_b - n_random
    sys.stdout.write(table(rows[:n_b], "Built-in scenarios under a realistic cell") + "\n")
    sys.stdout.write(table(rows[n_b : n_b + n_s], "One factor at a time (dome_real)") + "\n")
    rnd = rows[n_b + n_s :]
    # the random ones that miss, one line each (the table above has them all)
    for r in rnd:
        if not within_targets(r):
            why = r.get("refused") or r.get("failure") or ", ".join(
                f"{k} {r[k]:.4g}" for k, t in TARGETS.items()
                if isinstance(r.get(k), float) and r[k] > t
            )  # fmt: skip
            sys.stdout.write(f"miss: {r['label']}: {why}\n")
    sys.stdout.write(table(rnd, f"{n_random} random scenarios (estimate)") + "\n")
    refused = sum(1 for r in rnd if r.get("refused"))
    failed = sum(1 for r in rnd if r.get("failure"))
    ok = sum(1 for r in rnd if within_targets(r))
    traced = [r for r in rnd if not r.get("refused") and not r.get("failure")]
    misses = {k: sum(1 for r in traced if (r.get(k) or 0) > t) for k, t in TARGETS.items()}
    lost = sum(1 for r in traced if r.get("no_contact_ticks", 0) > 0)
    sys.stdout.write(
        f"random: {len(rnd)} drawn, {refused} refused before start (exit 2), {failed} failed "
        f"(exit 1), {ok} within every target; misses among the {len(traced)} traced: "
        + ", ".join(f"{k} {v}" for k, v in misses.items())
        + f", contact lost {lost}\n"
    )
    # the nominal baseline where the part is turned >= 2 deg: dome_real and plate_real
    for name in [n for n in REAL if n in builtins]:
        est = next(r for r in rows if r["label"] == f"{name} / estimate")
        nom = next(r for r in rows if r["label"] == f"{name} / nominal")
        ratios = [
            f"{k.split('_error')[0]} {nom[k] / est[k]:.1f}x"
            for k in ("lateral_error_rms_mm", "normal_error_rms_deg")
            if isinstance(est.get(k), float) and est[k] > 0
        ]
        sys.stdout.write(f"{name}: nominal / estimate: {', '.join(ratios)}\n")
    sys.stdout.write(f"{len(rows)} runs in {wall:.0f} s on {args.workers} workers\n")


if __name__ == "__main__":
    main()
