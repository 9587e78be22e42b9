"""forcetrace sweep: points, the CLI's refusals, failures kept, Ctrl-C, local pool = Ray."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.errors import ConfigError
from forcetrace.sweep import make_points, parse_grid, parse_ranges

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["--set", "path.end=[-0.035, 0.0]"]


def _sweep(*args: str, **kw) -> subprocess.CompletedProcess[str]:  # type: ignore[no-untyped-def]
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.run(
        [sys.executable, "-m", "forcetrace", "sweep", *args], cwd=ROOT, env=env,
        capture_output=True, text=True, timeout=600, **kw,
    )  # fmt: skip


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "sweep.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_points_are_the_grid_product_times_seeded_draws() -> None:
    grid = parse_grid(["task.force=1.5,2.5", "controller.alignment=task,nullspace"])
    assert grid == {"task.force": [1.5, 2.5], "controller.alignment": ["task", "nullspace"]}
    ranges = parse_ranges(["workpiece.friction=0.1:0.5"])
    pts = make_points(grid, ranges, 3, seed=7)
    assert len(pts) == 2 * 2 * 3 and [p.index for p in pts] == list(range(12))
    mus = [p.values["workpiece.friction"] for p in pts]
    assert all(0.1 <= m <= 0.5 for m in mus) and len(set(mus)) == 12
    again = make_points(grid, ranges, 3, seed=7)
    assert [p.values for p in again] == [p.values for p in pts]
    assert make_points(grid, ranges, 3, seed=8)[0].values != pts[0].values
    assert pts[0].overrides()[:2] == ["task.force=1.5", 'controller.alignment="task"']
    for bad, match in (
        (lambda: parse_grid(["task.force"]), "key=v1,v2"),
        (lambda: parse_ranges(["x=2:1"]), "lo <= hi"),
        (lambda: make_points({}, ranges, 0, 0), "--random N"),
        (lambda: make_points({}, {}, 4, 0), "--range"),
    ):
        with pytest.raises(ConfigError, match=match):
            bad()


def test_a_bad_key_exits_2_before_anything_runs(tmp_path: Path) -> None:
    res = _sweep("plate_line", "--grid", "task.forse=1,2", "--out", str(tmp_path / "s"))
    assert res.returncode == 2, res.stderr
    assert "task.forse" in res.stderr
    assert not (tmp_path / "s" / "runs").exists()


@pytest.mark.integration
def test_failed_points_are_rows_and_do_not_stop_the_sweep(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = _sweep("plate_line", *SHORT, "--grid", "run.max_time=0.5,60", "--out", str(out))
    assert res.returncode == 1, res.stderr
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["failed", "ok"]
    assert "max_time" in rows[0]["error"]
    assert float(rows[1]["force_error_rms_n"]) < 0.05
    assert (out / "runs" / "0000" / "metrics.json").is_file()  # the failed run's folder too
    md = (out / "sweep.md").read_text()
    assert "## Failed" in md and "run.max_time=0.5" in md
    assert (out / "plots" / "run_max_time.png").is_file()


@pytest.mark.integration
@pytest.mark.parametrize("inherited", ["default", "ignored"])
def test_ctrl_c_keeps_what_finished(tmp_path: Path, inherited: str) -> None:
    """SIGINT ends the sweep keeping what finished, also when the sweep starts with SIGINT
    ignored (a background job of a shell without job control: Python then leaves it
    ignored, and the sweep had run every point to the end and exited 0)."""
    out = tmp_path / "s"
    env = dict(os.environ, RERUN_ANALYTICS="0")
    forces = ",".join(f"{1.0 + 0.25 * i:g}" for i in range(16))  # 16 points: minutes of work
    sigint = signal.SIG_IGN if inherited == "ignored" else signal.SIG_DFL
    proc = subprocess.Popen(
        [sys.executable, "-m", "forcetrace", "sweep", "plate_line", *SHORT, "--workers", "1",
         "--grid", f"task.force={forces}", "--out", str(out)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, sigint),
    )  # fmt: skip
    assert proc.stderr is not None
    seen = [proc.stderr.readline()]  # up to the first "[1/16] ..." line: one point finished
    deadline = time.monotonic() + 120
    while "[1/16]" not in seen[-1] and seen[-1] and time.monotonic() < deadline:
        seen.append(proc.stderr.readline())
    assert proc.poll() is None, f"the sweep ended before Ctrl-C: {''.join(seen)}"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, "".join(seen) + stderr + stdout
    rows = _rows(out)
    assert 1 <= len(rows) < 16
    assert "(interrupted)" in (out / "sweep.md").read_text()


@pytest.mark.integration
def test_a_local_pool_and_a_local_ray_instance_give_identical_rows(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    grid = ["--grid", "task.force=1.5,2.5", "--range", "workpiece.friction=0.1:0.5",
            "--random", "1", "--seed", "3"]  # fmt: skip
    a = _sweep("plate_line", *SHORT, *grid, "--out", str(tmp_path / "pool"))
    b = _sweep("plate_line", *SHORT, *grid, "--out", str(tmp_path / "ray"), "--ray", "local")
    assert a.returncode == 0, a.stderr
    assert b.returncode == 0, b.stderr
    assert (tmp_path / "pool" / "sweep.csv").read_bytes() == (
        tmp_path / "ray" / "sweep.csv"
    ).read_bytes()
    assert len(_rows(tmp_path / "pool")) == 2
    assert (tmp_path / "ray" / "runs" / "0001" / "samples.csv").is_file()  # sent back by Ray


def test_a_refused_point_is_a_row_with_its_reason_and_its_folder(tmp_path: Path) -> None:
    import json

    from forcetrace.sweep import Point, run_point

    # a value the scenario refuses (below the force range), and a part out of the arm's
    # reach (the planner refuses it): neither runs, each says why, as `forcetrace run` does
    bad = run_point("plate_line", [], Point(0, {"task.force": 0.01}), str(tmp_path / "a"))
    assert bad["status"] == "refused" and "task.force" in bad["error"], bad
    far = ["workpiece.position=[0.95, 0.0, 0.10]"]
    out = run_point("plate_line", far, Point(1, {"task.force": 2.0}), str(tmp_path / "b"))
    assert out["status"] == "refused" and "out of the arm's reach" in out["error"], out
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert m["status"] == "refused" and m["exit_code"] == 2
    assert (tmp_path / "b" / "scenario.toml").is_file()
