"""Latency of the per-tick chain from the nodes' own stamps (``records/*.timing.npz``).

robot_sim stamps State(k) published and Command(k) received; the controller State(k) in,
its estimate in hand, compute done and Command(k) out; the estimator State(k) in, status in,
done and out. All stamps are ``time.time_ns`` on one host (one clock for every process), so
differences across processes are meaningful there; across hosts only the robot_sim figures
(one process) are.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from common.node import load_timing


def _stats(x_ns: np.ndarray) -> dict[str, float]:
    x = x_ns.astype(np.float64) / 1e3
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def latency_metrics(records: str | os.PathLike[str]) -> dict[str, Any]:
    """``latency_p50_us``/``p99``/``max``: State(k) published -> Command(k) received by
    robot_sim (wall clock), over every tick from 1 on that got its command (tick 0 is the
    start-up hand-shake: the controller plans the approach from the first state), and
    ``late_burst_max``: the longest run of consecutive ticks whose command missed its
    deadline (real time); {} without stamps."""
    sim = load_timing(records, "robot_sim")
    if sim is None:
        return {}
    ok = (sim["command_in"] > 0) & (sim["tick"] > 0)
    if not ok.any():
        return {}
    st = _stats(sim["command_in"][ok] - sim["state_out"][ok])
    out: dict[str, Any] = {
        "latency_p50_us": st["p50"],
        "latency_p99_us": st["p99"],
        "latency_max_us": st["max"],
        "latency_ticks": int(ok.sum()),
    }
    if "late" in sim:
        out["late_burst_max"] = longest_run(sim["late"] > 0)
    return out


def longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in ``flags``."""
    best = run = 0
    for f in flags.tolist():
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def node_budget(records: str | os.PathLike[str], skip: int = 200) -> list[tuple[str, dict]]:
    """The per-tick time budget, stage by stage (median, p99, max [us]), joined by tick:
    what the chain State(k) -> controller -> Command(k) spends where, and the estimator
    beside it. ``skip``: leading ticks left out (start-up)."""
    sim = load_timing(records, "robot_sim")
    ctl = load_timing(records, "controller")
    est = load_timing(records, "estimator")
    if sim is None or ctl is None:
        return []
    got = sim["tick"][sim["command_in"] > 0]  # ticks whose command came (real time: some not)
    ticks = np.intersect1d(got, ctl["tick"])
    ticks = ticks[ticks >= skip]
    if len(ticks) == 0:
        return []

    def col(t: dict[str, np.ndarray], name: str, at: np.ndarray = ticks) -> np.ndarray:
        idx = {int(k): i for i, k in enumerate(t["tick"])}
        return np.array([t[name][idx[int(k)]] for k in at], dtype=np.int64)

    s_out, s_in = col(sim, "state_out"), col(sim, "command_in")
    c_state, c_est = col(ctl, "state_in"), col(ctl, "estimate_in")
    c_done, c_out = col(ctl, "done"), col(ctl, "out")
    rows = [
        ("state hop (robot_sim -> controller)", _stats(c_state - s_out)),
        ("controller: wait for estimate(k-1)", _stats(c_est - c_state)),
        ("controller: compute", _stats(c_done - c_est)),
        ("controller: encode + put", _stats(c_out - c_done)),
        ("command hop (controller -> robot_sim)", _stats(s_in - c_out)),
        ("State(k) -> Command(k) (robot_sim)", _stats(s_in - s_out)),
    ]
    # servo ticks between states (the control period: 1 at 1 kHz, 4 at 250 Hz)
    step = max(int(np.median(np.diff(sim["tick"]))), 1) if len(sim["tick"]) > 1 else 1
    nxt = np.isin(ticks + step, sim["tick"])
    if nxt.any():
        s_next = col(sim, "state_out", ticks[nxt] + step)
        rows.append(("robot_sim: step + state(k+1)", _stats(s_next - s_in[nxt])))
        rows.append(("tick (State(k) -> State(k+1))", _stats(s_next - s_out[nxt])))
    if est is not None:
        et = np.intersect1d(ticks, est["tick"])
        if len(et):
            e_state, e_status = col(est, "state_in", et), col(est, "status_in", et)
            e_done, e_out = col(est, "done", et), col(est, "out", et)
            rows += [
                ("estimator: state hop", _stats(e_state - col(sim, "state_out", et))),
                ("estimator: wait for status(k-1)", _stats(e_status - e_state)),
                ("estimator: compute", _stats(e_done - e_status)),
                ("estimator: encode + put", _stats(e_out - e_done)),
            ]
            # slack: how long before the controller needed Estimate(k) it was out
            need = et + step
            has = np.isin(need, ctl["tick"])
            if has.any():
                slack = col(ctl, "state_in", need[has]) - e_out[has]
                rows.append(("estimate(k) ready before controller(k+1) (slack)", _stats(slack)))
    return rows


def format_budget(rows: list[tuple[str, dict]]) -> str:
    out = ["| stage | median [us] | p99 [us] | max [us] |", "|---|---|---|---|"]
    for name, st in rows:
        out.append(f"| {name} | {st['p50']:.0f} | {st['p99']:.0f} | {st['max']:.0f} |")
    return "\n".join(out)
