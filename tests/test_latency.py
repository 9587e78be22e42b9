"""Latency metrics and the per-node budget from the nodes' saved stamps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.latency import latency_metrics, longest_run, node_budget


def _save(d: Path, service: str, **cols: np.ndarray) -> None:
    np.savez(d / f"{service}.timing.npz", **cols)


def test_latency_from_robot_sims_stamps_skips_the_hand_shake(tmp_path: Path) -> None:
    ticks = np.arange(1000)
    out = ticks * 1_000_000  # a state every 1 ms [ns]
    lat = np.full(1000, 300_000)  # 300 us
    lat[0] = 400_000_000  # tick 0: the controller planned the approach
    lat[500] = 2_000_000
    cmd_in = out + lat
    cmd_in[700] = 0  # never came
    late = np.zeros(1000, dtype=np.int64)
    late[[700, 701, 702, 900]] = 1
    _save(tmp_path, "robot_sim", tick=ticks, state_out=out, command_in=cmd_in, late=late)
    m = latency_metrics(tmp_path)
    assert m["latency_p50_us"] == pytest.approx(300.0)
    assert m["latency_max_us"] == pytest.approx(2000.0)  # not the 0.4 s of tick 0
    assert m["latency_ticks"] == 998
    assert m["late_burst_max"] == 3
    assert latency_metrics(tmp_path / "nothing") == {}


def test_node_budget_joins_the_stamps_by_tick(tmp_path: Path) -> None:
    ticks = np.arange(400)
    t0 = ticks * 1_000_000
    _save(tmp_path, "robot_sim", tick=ticks, state_out=t0, command_in=t0 + 500_000,
          late=np.zeros(400, dtype=np.int64))  # fmt: skip
    _save(tmp_path, "controller", tick=ticks, state_in=t0 + 100_000, estimate_in=t0 + 110_000,
          done=t0 + 350_000, out=t0 + 400_000)  # fmt: skip
    rows = dict(node_budget(tmp_path, skip=0))
    assert rows["state hop (robot_sim -> controller)"]["p50"] == pytest.approx(100.0)
    assert rows["controller: compute"]["p50"] == pytest.approx(240.0)
    assert rows["command hop (controller -> robot_sim)"]["p50"] == pytest.approx(100.0)
    assert rows["robot_sim: step + state(k+1)"]["p50"] == pytest.approx(500.0)
    assert rows["tick (State(k) -> State(k+1))"]["p50"] == pytest.approx(1000.0)


def test_longest_run() -> None:
    assert longest_run(np.array([], dtype=bool)) == 0
    assert longest_run(np.array([1, 1, 0, 1, 1, 1, 0], dtype=bool)) == 3
