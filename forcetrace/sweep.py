"""``forcetrace sweep``: many in-process lockstep runs of one scenario over a grid and/or random
draws of scenario keys, on a local process pool or a Ray cluster.

Each point is exactly ``forcetrace run SCENARIO --inprocess --set k=v ...`` (the same
``execute_run``), written to ``OUT/runs/<index>/``. The sweep writes ``sweep.csv`` (one row
per point: index, status, error, the varied values, every metric; wall-clock figures are left
to each run's ``metrics.json``, so the rows depend on the points alone and every executor
gives the same file), ``sweep.md`` (best and worst points by ``--rank``, the failures) and
``plots/<key>.png`` (the main metrics against each varied key). A failed point is a row with
its error; it never stops the sweep. Ctrl-C keeps what finished (exit 130).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import logging
import math
import os
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import load_scenario
from common.errors import ConfigError, ForcetraceError, PathError
from common.runfolder import write_refused_folder

log = logging.getLogger(__name__)

# wall-clock figures: they differ run to run and machine to machine, so not in sweep.csv
TIMING_KEYS = ("wall_time_s", "realtime_factor")
PLOTTED = (
    ("force_error_rms_n", "force error RMS [N]"),
    ("lateral_error_rms_mm", "lateral error RMS [mm]"),
    ("normal_error_rms_deg", "normal error RMS [deg]"),
    ("alignment_rms_deg", "alignment RMS [deg]"),
    ("no_contact_ticks", "ticks without contact"),
    ("coverage", "coverage"),
)


@dataclass(frozen=True)
class Point:
    index: int
    values: dict[str, Any]  # key -> value (TOML scalar) for this point

    def overrides(self) -> list[str]:
        return [f"{k}={_toml(v)}" for k, v in self.values.items()]


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    return str(v)


def _scalar(text: str) -> Any:
    """A grid value as TOML would read it: int, float, bool, else a string."""
    t = text.strip()
    if t in ("true", "false"):
        return t == "true"
    for cast in (int, float):
        try:
            return cast(t)
        except ValueError:
            pass
    return t.strip('"')


def parse_grid(items: Iterable[str]) -> dict[str, list[Any]]:
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, vals = item.partition("=")
        values = [v for v in vals.split(",") if v.strip()]
        if not sep or not key or not values:
            raise ConfigError("grid", f"expected key=v1,v2,... got {item!r}")
        if key in grid:
            raise ConfigError("grid", f"{key} given twice")
        grid[key.strip()] = [_scalar(v) for v in values]
    return grid


def parse_ranges(items: Iterable[str]) -> dict[str, tuple[float, float]]:
    ranges: dict[str, tuple[float, float]] = {}
    for item in items:
        key, sep, span = item.partition("=")
        lo, colon, hi = span.partition(":")
        try:
            lo_f, hi_f = float(lo), float(hi)
        except ValueError:
            lo_f = hi_f = math.nan
        if not sep or not colon or not key or not (lo_f <= hi_f):
            raise ConfigError("range", f"expected key=lo:hi with lo <= hi, got {item!r}")
        ranges[key.strip()] = (lo_f, hi_f)
    return ranges


def make_points(
    grid: dict[str, list[Any]], ranges: dict[str, tuple[float, float]], n_random: int, seed: int
) -> list[Point]:
    """The product of the grid's values, each combined with ``n_random`` seeded uniform draws
    over ``ranges`` (one draw per grid point when no ranges are given)."""
    if ranges and n_random < 1:
        raise ConfigError("random", "ranges need --random N with N >= 1")
    if n_random and not ranges:
        raise ConfigError("random", "--random N needs at least one --range key=lo:hi")
    both = set(grid) & set(ranges)
    if both:
        raise ConfigError("range", f"{sorted(both)} are both on the grid and in a range")
    rng = np.random.default_rng(seed)
    combos = list(itertools.product(*grid.values())) if grid else [()]
    points: list[Point] = []
    for combo in combos:
        for _ in range(max(n_random, 1)):
            values = dict(zip(grid, combo, strict=True))
            for key, (lo, hi) in ranges.items():
                values[key] = float(rng.uniform(lo, hi))
            points.append(Point(len(points), values))
    return points


# ---------------------------------------------------------------------------------------------
def run_point(scenario: str, base: list[str], point: Point, out: str | None) -> dict[str, Any]:
    """One point, in this process (a worker): its metrics, or its error. ``out`` None: a
    temporary folder whose files are returned as a tar archive (``folder``), for executors
    whose workers do not share the driver's file system (Ray)."""
    from forcetrace.run import execute_run

    row: dict[str, Any] = {"index": point.index, **{f"set:{k}": v for k, v in point.values.items()}}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(out) if out else Path(tmp) / "run"
        sc = None
        try:
            sc = load_scenario(scenario, [*base, *point.overrides()])
            outcome = execute_run(sc, folder, inprocess=True)
            row["metrics"] = outcome.metrics
            row["status"] = outcome.metrics.get("status", "failed")
            row["error"] = outcome.metrics.get("failure") or ""
        except (ConfigError, PathError) as exc:  # refused before it starts, as `run` does
            if sc is None:  # the scenario itself (execute_run writes the folder otherwise)
                write_refused_folder(folder, str(exc))
            row.update(status="refused", error=str(exc).split("\n", 1)[0], metrics={})
        except ForcetraceError as exc:
            row.update(status="failed", error=str(exc).split("\n", 1)[0], metrics={})
        except Exception as exc:  # a bug in a point must not end the sweep
            row.update(status="failed", error=f"{type(exc).__name__}: {exc}", metrics={})
        if out is None and folder.is_dir():
            buf = io.BytesIO()
            with tarfile.open(fileobj=buf, mode="w:gz") as tar:
                tar.add(folder, arcname=".")
            row["folder"] = buf.getvalue()
    return row


class Executor:
    """Runs points; yields finished rows in completion order."""

    def run(self, jobs: list[tuple[Point, Path]], scenario: str, base: list[str]) -> Iterable[dict]:
        raise NotImplementedError


class LocalPool(Executor):
    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or len(os.sched_getaffinity(0))

    def run(self, jobs: list[tuple[Point, Path]], scenario: str, base: list[str]) -> Iterable[dict]:
        import multiprocessing as mp

        with ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn")) as pool:
            pending: set[Future] = {
                pool.submit(run_point, scenario, base, p, str(folder)) for p, folder in jobs
            }
            try:
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        yield f.result()
            finally:
                for f in pending:
                    f.cancel()


class RayCluster(Executor):
    """``address``: a Ray cluster (``ray://host:10001``, ``auto``) or ``local`` to start one
    on the local host. Workers send each run folder back as an archive."""

    def __init__(self, address: str, workers: int | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError(
                "ray", "Ray is not installed: pip install 'forcetrace[cluster]'"
            ) from None
        self.ray = ray
        root = str(Path(__file__).resolve().parent.parent)
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"runtime_env": {"env_vars": {"PYTHONPATH": root}}}
            if address != "local":
                kwargs["address"] = address
            else:
                kwargs.update(num_cpus=workers or len(os.sched_getaffinity(0)),
                              include_dashboard=False)  # fmt: skip
            ray.init(logging_level=logging.WARNING, log_to_driver=False, **kwargs)
        self.remote = ray.remote(num_cpus=1)(run_point)

    def run(self, jobs: list[tuple[Point, Path]], scenario: str, base: list[str]) -> Iterable[dict]:
        ray = self.ray
        refs = {self.remote.remote(scenario, base, p, None): folder for p, folder in jobs}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    row = ray.get(ref)
                    data = row.pop("folder", None)
                    if data:
                        folder = refs[ref]
                        folder.mkdir(parents=True, exist_ok=True)
                        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
                            tar.extractall(folder, filter="data")
                    yield row
        finally:
            for ref in pending:
                ray.cancel(ref)


# ---------------------------------------------------------------------------------------------
class Progress:
    """``[done/total] failed F, elapsed, ~left`` on stderr: in place on a terminal, else a
    line every 5 % of the points."""

    def __init__(self, total: int, stream: Any = None) -> None:
        self.total = total
        self.done = 0
        self.failed = 0
        self.t0 = time.monotonic()
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._next_line = 0.0

    def update(self, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        el = time.monotonic() - self.t0
        left = el / self.done * (self.total - self.done)
        text = (
            f"[{self.done}/{self.total}] failed {self.failed}, {_hms(el)} elapsed, "
            f"~{_hms(left)} left"
        )
        if self.tty:
            self.stream.write("\r" + text + ("\n" if self.done == self.total else ""))
        elif self.done / self.total >= self._next_line or self.done == self.total:
            self.stream.write(text + "\n")
            self._next_line = self.done / self.total + 0.05
        self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    return (
        f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
    )


# ---------------------------------------------------------------------------------------------
def flatten(row: dict[str, Any]) -> dict[str, Any]:
    m = {k: v for k, v in row.get("metrics", {}).items() if k not in TIMING_KEYS}
    flat = {k: v for k, v in row.items() if k not in ("metrics", "folder")}
    for k, v in sorted(m.items()):
        if isinstance(v, (int, float, str, bool)) or v is None:
            flat[k] = v
    return flat


def write_csv(rows: list[dict[str, Any]], path: Path, varied: list[str]) -> None:
    flat = [flatten(r) for r in sorted(rows, key=lambda r: r["index"])]
    head = ["index", "status", "error", *[f"set:{k}" for k in varied]]
    rest = sorted({k for r in flat for k in r} - set(head))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=head + rest, extrasaction="ignore")
        w.writeheader()
        for r in flat:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in head + rest})


def write_md(rows: list[dict[str, Any]], path: Path, scenario: str, varied: list[str],
             rank: str, wall_s: float, interrupted: bool) -> None:  # fmt: skip
    ok = [
        r for r in rows if r["status"] == "ok" and isinstance(r["metrics"].get(rank), (int, float))
    ]
    ok.sort(key=lambda r: r["metrics"][rank])
    failed = [r for r in rows if r["status"] != "ok"]
    cols = [k for k, _ in PLOTTED]
    lines = [
        f"# Sweep of {scenario}: {len(rows)} points{' (interrupted)' if interrupted else ''}, "
        f"{len(failed)} failed, {wall_s:.0f} s",
        "",
        f"Varied: {', '.join(varied) or '(nothing)'}. Ranked by `{rank}` (lower is better).",
    ]

    def table(title: str, sel: list[dict[str, Any]]) -> None:
        lines.extend(["", f"## {title}", "", "| point | " + " | ".join([*varied, *cols]) + " |",
                      "|---|" + "---|" * (len(varied) + len(cols))])  # fmt: skip
        for r in sel:
            vals = [_fmt(r.get(f"set:{k}")) for k in varied] + [
                _fmt(r["metrics"].get(c)) for c in cols
            ]
            lines.append(f"| {r['index']} | " + " | ".join(vals) + " |")

    table("Best", ok[:5])
    table("Worst", ok[::-1][:5])
    if failed:
        lines.extend(["", "## Failed", ""])
        for r in failed:
            where = ", ".join(f"{k}={r.get('set:' + k)}" for k in varied)
            lines.append(f"- point {r['index']} ({where}): {r['error']}")
    path.write_text("\n".join(lines) + "\n")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "n/a" if v is None else str(v)


def write_plots(rows: list[dict[str, Any]], out: Path, varied: list[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    ok = [r for r in rows if r["status"] == "ok"]
    for key in varied:
        xs = [r.get(f"set:{key}") for r in ok]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs):
            continue  # a categorical key: the table says it
        fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), constrained_layout=True)
        for ax, (metric, label) in zip(axes.flat, PLOTTED, strict=True):
            ys = [r["metrics"].get(metric) for r in ok]
            pts = [(x, y) for x, y in zip(xs, ys, strict=True) if isinstance(y, (int, float))]
            if pts:
                ax.plot(*zip(*pts, strict=True), "o", ms=4, alpha=0.7)
            ax.set_xlabel(key)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        fig.suptitle(f"{len(ok)} points: metrics against {key}")
        p = out / f"{key.replace('.', '_')}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    interrupted: bool
    wall_s: float


def sweep(
    scenario: str, points: list[Point], out: Path, executor: Executor, base: list[str] = (),  # type: ignore[assignment]
    rank: str = "force_error_rms_n", progress: Callable[[bool], None] | None = None,
) -> SweepResult:  # fmt: skip
    """Run every point (checked first: a bad key or value raises before anything runs) and
    write the sweep's files; Ctrl-C (KeyboardInterrupt) keeps what finished."""
    for p in points:
        load_scenario(scenario, [*base, *p.overrides()])
    out.mkdir(parents=True, exist_ok=True)
    varied = list(points[0].values) if points else []
    jobs = [(p, out / "runs" / f"{p.index:04d}") for p in points]
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    interrupted = False
    try:
        for row in executor.run(jobs, scenario, list(base)):
            rows.append(row)
            if progress:
                progress(row["status"] != "ok")
    except KeyboardInterrupt:
        interrupted = True
    wall = time.monotonic() - t0
    write_csv(rows, out / "sweep.csv", varied)
    write_md(rows, out / "sweep.md", scenario, varied, rank, wall, interrupted)
    try:
        write_plots(rows, out / "plots", varied)
    except Exception as exc:  # the table stands without the plots
        log.warning("sweep plots not written: %s", exc)
    (out / "sweep.json").write_text(
        json.dumps({"scenario": scenario, "base": list(base), "points": len(points),
                    "finished": len(rows), "interrupted": interrupted, "wall_s": wall}, indent=2)
    )  # fmt: skip
    return SweepResult(rows=rows, interrupted=interrupted, wall_s=wall)
