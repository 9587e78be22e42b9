"""Each service's pure core timed alone over the same inputs, and whether its outputs kept
every bit: the simulator's, the controller's and the estimator's update per control period.

One in-process lockstep run of each scenario records what each core was given (robot_sim:
the commands; the controller: the states and estimates; the estimator: the states and the
controller's statuses). Each core is then run alone over those inputs in a fresh process,
``--reps`` times (the best is reported), and its outputs are hashed (every field but the
wall-clock stamps). With ``--against REV`` the same replay runs on that commit too (a git
worktree), alternating the two trees rep by rep, so both sides of each ratio come from the
same minutes of the machine and a speed change can show that it kept every output.

    python benchmarks/bench_cores.py                      # ~1 min on a 2-vCPU VM
    python benchmarks/bench_cores.py --against HEAD~1     # A/B against a commit

Exit 1 when, against a commit, any core's outputs differ (each named).

Writes ``benchmarks/results/cores.json`` and prints the table of docs/results.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# the code under test: this tree, or another's (``--root``, as the A/B replay runs it)
TREE = Path(sys.argv[sys.argv.index("--root") + 1]) if "--root" in sys.argv else ROOT
sys.path.insert(0, str(TREE))
sys.path.insert(1, str(ROOT))

SCENARIOS = ("dome_real", "plate_real", "sine_surface", "cylinder_cross")
CORES = ("robot_sim", "controller", "estimator")
RESULTS = ROOT / "benchmarks" / "results" / "cores.json"
CLOCK_FIELDS = {"wall_ns", "command_latency_us"}  # what differs from run to run by design


def record(name: str, out: Path) -> int:
    """Run ``name`` in process and write each core's inputs, encoded, to ``out``."""
    import msgpack

    from common.config import load_scenario
    from common.messages import TERMINAL_PHASES
    from forcetrace.inprocess import LaggedEstimates
    from services.controller.core import ControllerCore
    from services.estimator.core import EstimatorCore
    from services.planner.core import PlannerCore
    from services.robot_sim.core import SimCore

    sc = load_scenario(name)
    planner = PlannerCore(sc)
    sc = sc.resolved(planner.path.duration)
    sim, est = SimCore(sc), EstimatorCore.from_scenario(sc)
    ctl = ControllerCore.from_path(sc, planner.path.to_msg())
    rows: list[list[bytes | None]] = []
    status = None
    lagged = LaggedEstimates(sc)  # as forcetrace.inprocess hands the controller its estimate
    while True:
        state = sim.state()
        used = lagged.due
        cmd, new_status = ctl.update(state, used)
        lagged.push(est.update(state, status))
        rows.append([state.encode(), status.encode() if status else None,
                     used.encode() if used else None, cmd.encode()])  # fmt: skip
        status = new_status
        if status.phase in TERMINAL_PHASES:
            break
        sim.step_period(cmd.dq)
        if sim.stopped:  # as forcetrace.inprocess.run_inprocess ends (its dataflow, with the
            break  # commands and the estimate each update was given kept for the replay)
    out.write_bytes(msgpack.packb(rows, use_bin_type=True))
    return len(rows)


def replay(name: str, core: str, inputs: Path, reps: int) -> dict[str, Any]:
    """Time ``core`` alone over the recorded ``inputs`` (best of ``reps``); hash its outputs."""
    import msgpack
    import numpy as np

    from common.config import load_scenario
    from common.messages import ControllerStatus, Estimate, JointVelocityCommand, RobotState
    from services.controller.core import ControllerCore
    from services.estimator.core import EstimatorCore
    from services.planner.core import PlannerCore
    from services.robot_sim.core import SimCore

    sc = load_scenario(name)
    planner = PlannerCore(sc)
    sc = sc.resolved(planner.path.duration)
    path = planner.path.to_msg()

    def dec(cls: Any, b: bytes | None) -> Any:
        return None if b is None else cls.decode(b)

    rows = [
        (dec(RobotState, s), dec(ControllerStatus, st), dec(Estimate, e),
         dec(JointVelocityCommand, c))
        for s, st, e, c in msgpack.unpackb(inputs.read_bytes(), raw=False)
    ]  # fmt: skip

    def digest(h: Any, msg: Any) -> None:
        for fname, _tp, _shape in msg._fields_spec():
            if fname not in CLOCK_FIELDS:
                v = getattr(msg, fname)
                h.update(v.tobytes() if isinstance(v, np.ndarray) else repr(v).encode())

    best, md5 = float("inf"), ""
    for _ in range(reps):
        h = hashlib.md5()
        if core == "robot_sim":
            sim = SimCore(sc)
            t0 = time.perf_counter()
            for _s, _st, _e, cmd in rows:
                digest(h, sim.state())
                digest(h, sim.truth())
                sim.step_period(cmd.dq)
        elif core == "controller":
            ctl = ControllerCore.from_path(sc, path)
            t0 = time.perf_counter()
            for state, _st, est, _c in rows:
                cmd, status = ctl.update(state, est)
                digest(h, cmd)
                digest(h, status)
        else:
            estimator = EstimatorCore.from_scenario(sc)
            t0 = time.perf_counter()
            for state, status, _e, _c in rows:
                digest(h, estimator.update(state, status))
        best = min(best, time.perf_counter() - t0)
        md5 = h.hexdigest()
    return {"us_per_period": best / len(rows) * 1e6, "periods": len(rows), "md5": md5}


def child(tree: Path, *args: str) -> dict[str, Any]:
    """This script's ``args`` run by a fresh interpreter on ``tree``'s code."""
    res = subprocess.run(
        [sys.executable, __file__, "--root", str(tree), *args], cwd=tree, capture_output=True,
        text=True,
    )  # fmt: skip
    if res.returncode != 0:
        raise RuntimeError(f"{tree}: {' '.join(args)} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    p.add_argument("--against", metavar="REV", help="a commit to replay the same inputs on")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    p.add_argument("--record", nargs=2, metavar=("SCENARIO", "FILE"), help=argparse.SUPPRESS)
    p.add_argument("--replay", nargs=3, metavar=("SCENARIO", "CORE", "FILE"),
                   help=argparse.SUPPRESS)  # fmt: skip
    args = p.parse_args()
    tree = TREE
    if args.record:
        sys.stdout.write(json.dumps({"periods": record(args.record[0], Path(args.record[1]))}))
        return 0
    if args.replay:
        name, core, file = args.replay
        sys.stdout.write(json.dumps(replay(name, core, Path(file), args.reps)) + "\n")
        return 0
    from benchmarks.bench_builtins import commit, machine

    command = "python benchmarks/bench_cores.py" + (
        f" --against {args.against}" if args.against else ""
    )
    data: dict[str, Any] = {"machine": machine(), "commit": commit(),
                            "date": dt.date.today().isoformat(), "command": command,
                            "against": args.against, "rows": []}  # fmt: skip
    say = sys.stdout.write
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        trees = {"this": tree}
        if args.against:
            other = tmp / "against"
            subprocess.run(["git", "worktree", "add", "--detach", "-q", str(other), args.against],
                           cwd=ROOT, check=True)  # fmt: skip
            trees[args.against] = other
        try:
            for name in args.scenarios:
                inputs = tmp / f"{name}.msgpack"
                child(tree, "--record", name, str(inputs))
                for core in CORES:
                    res: dict[str, dict[str, Any]] = {}
                    for rep in range(args.reps):  # alternate the trees, one rep at a time
                        order = list(trees) if rep % 2 == 0 else list(trees)[::-1]
                        for label in order:
                            r = child(trees[label], "--replay", name, core, str(inputs),
                                      "--reps", "1")  # fmt: skip
                            if label not in res or r["us_per_period"] < res[label]["us_per_period"]:
                                res[label] = r
                    data["rows"].append({"scenario": name, "core": core, **{
                        label: r for label, r in res.items()}})  # fmt: skip
        finally:
            if args.against:
                subprocess.run(["git", "worktree", "remove", "--force", str(trees[args.against])],
                               cwd=ROOT, check=False)  # fmt: skip
    head = "| scenario | core | periods | this tree [us/period] |"
    sep = "|---|---|---|---|"
    if args.against:
        head += f" {args.against} [us/period] | speed-up | outputs to the bit |"
        sep += "---|---|---|"
    say(f"\n{head}\n{sep}\n")
    differ = []
    for row in data["rows"]:
        a = row["this"]
        line = f"| {row['scenario']} | {row['core']} | {a['periods']} | {a['us_per_period']:.0f} |"
        if args.against:
            b = row[args.against]
            same = "same" if a["md5"] == b["md5"] else "DIFFERENT"
            if same != "same":
                differ.append(f"{row['scenario']} {row['core']}")
            ratio = b["us_per_period"] / a["us_per_period"]
            line += f" {b['us_per_period']:.0f} | {ratio:.2f}x | {same} |"
        say(line + "\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    say(f"\n{data['machine']}; commit {data['commit']}, {data['date']}; `{command}`\n")
    if differ:  # the exit status says it too: a check of the bits that fails when they moved
        say(f"\noutputs differ from {args.against}'s: {', '.join(differ)}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
