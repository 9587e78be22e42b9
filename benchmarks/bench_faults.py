"""Benchmark: faults and attacks during a real-time distributed trace (docs/results.md).

Each row is one `forcetrace run` in real time (authenticated, as by default, with an extra
loopback endpoint) and one fault injected 1 s into the trace phase:

- ``kill SERVICE`` / ``pause SERVICE``: SIGKILL, or SIGSTOP for 0.5 s then SIGCONT;
- ``flood KEY``: 10^4 malformed payloads (random bytes, wrong fields, absurd ticks, cut
  messages) on an input key, from the identity allowed to publish it (a buggy insider: an
  outsider's are refused by the ACL before any decoder sees them);
- ``rogue none`` / ``rogue estimator``: a session without credentials, or with another role's,
  publishing commands for the current tick at 0.5 rad/s, ``done`` phases and ``stop`` requests
  for 3 s.

Columns: exit code and the named cause, the reaction (fault -> first tick the robot applies
zero velocity or the controller leaves ``trace``) [ms], the peak true normal force after the
fault [N] and in x f_des, the peak tip speed after the fault in x the path speed, the malformed
payloads counted by the receivers (every service's ``records/<service>.json`` ``inputs``), and
the trace metrics against the clean run. Targets: a killed or paused service: arm
stopped within 20 ms, peak force <= 1.5 x f_des, tip speed <= 1.5 x path speed, exit non-zero
naming the service; floods: 0 crashes, every payload counted, metrics within the accuracy
targets; rogues: the clean run's metrics.

    .venv/bin/python benchmarks/bench_faults.py            # every row (~25 runs, ~10 min)
    .venv/bin/python benchmarks/bench_faults.py --quick    # one row per kind
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.keys import Keys  # noqa: E402
from common.messages import (  # noqa: E402
    ControllerStatus,
    GroundTruth,
    JointVelocityCommand,
    PhaseChange,
)
from common.records import read_record  # noqa: E402
from common.security import Secrets  # noqa: E402
from common.transport import ZenohArgs, free_port, open_session  # noqa: E402
from tests.test_security_run import Rogue  # noqa: E402

SERVICES = ("controller", "estimator", "robot_sim", "planner")
FLOODS = {  # key attribute -> the role allowed to publish it
    "robot_command": "controller",
    "robot_state": "robot_sim",
    "estimate": "estimator",
    "controller_status": "controller",
    "phase": "controller",
    "run_control": "launcher",
}
FLOOD_N = 10_000
SCENARIO = ["plate_line", "--set", "mode=realtime"]
V_PATH = 0.015  # m/s, plate_line's path.speed (checked in main)


def say(*parts: object, flush: bool = True) -> None:
    sys.stdout.write(" ".join(str(p) for p in parts) + "\n")
    sys.stdout.flush()


def malformed(i: int, rng: np.random.Generator) -> bytes:
    """Four kinds in turn: random bytes, a map of wrong fields, absurd values, a cut message."""
    kind = i % 4
    if kind == 0:
        return rng.bytes(int(rng.integers(1, 400)))
    if kind == 1:
        return msgpack.packb({"tick": 2**64 - 1, "stamp": "x", "dq": [1.0] * 3})
    if kind == 2:
        return msgpack.packb({"tick": -5, "stamp": float("nan"), "wall_ns": 0, "dq": [1e9] * 7})
    ok = JointVelocityCommand(tick=1, stamp=0.0, wall_ns=0, dq=np.zeros(7)).encode()
    return ok[: len(ok) // 2]


def pids_of(ns: str, service: str) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{p}/cmdline").read_bytes()
        except OSError:
            continue
        if f"services.{service}".encode() in cmd and ns.encode() in cmd:
            out.append(int(p))
    return out


def run_case(kind: str, target: str, auth: str, tmp: Path) -> dict:
    ns = f"bench-faults/{uuid.uuid4().hex[:8]}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp / f"{kind}-{target}".replace("/", "_")
    cmd = [sys.executable, "-m", "forcetrace", "run", *SCENARIO, "--out", str(out),
           "--namespace", ns, "--no-report", "--no-dashboard", "--auth", auth,
           "--listen", ep]  # fmt: skip
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    keys = Keys(ns)
    t_fault: list[int] = []
    info: dict = {}

    def inject() -> None:
        time.sleep(2.0)
        role = FLOODS.get(target, "viewer") if kind == "flood" else "viewer"
        z = open_session(ZenohArgs(mode="client", connect=(ep,), listen=(), auth=auth,
                                   role=role, namespace=ns))  # fmt: skip
        tracing = threading.Event()

        def on_phase(sample) -> None:  # type: ignore[no-untyped-def]
            try:
                if PhaseChange.decode(sample.payload.to_bytes()).phase == "trace":
                    tracing.set()
            except Exception:
                pass

        sub = z.declare_subscriber(keys.phase, on_phase)
        if not tracing.wait(60):
            info["error"] = "no trace phase seen"
            return
        time.sleep(1.0)
        # the processes are looked up before the fault's stamp (a scan of /proc takes ms)
        pids = pids_of(ns, target) if kind in ("kill", "pause") else []
        t_fault.append(time.time_ns())
        if kind in ("kill", "pause"):
            if not pids:
                info["error"] = f"no process for {target}"
            for p in pids:
                os.kill(p, signal.SIGKILL if kind == "kill" else signal.SIGSTOP)
            if kind == "pause":
                time.sleep(0.5)
                for p in pids:
                    os.kill(p, signal.SIGCONT)
        elif kind == "flood":
            rng = np.random.default_rng(0)
            key = getattr(keys, target)
            import zenoh

            pub = z.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for i in range(FLOOD_N):
                pub.put(malformed(i, rng))
            info["flood_s"] = (time.time_ns() - t_fault[0]) * 1e-9
        elif kind == "rogue":
            r = Rogue(ep, ns, None if target == "none" else auth,
                      None if target == "none" else target)  # fmt: skip
            r.start()
            time.sleep(3.0)
            r.stop.set()
            r.join(10)
            info.update(joined=r.joined, sent=r.sent, error=r.error[:60])
        sub.undeclare()
        z.close()

    th = threading.Thread(target=inject, daemon=True)
    th.start()
    _, err = proc.communicate(timeout=600)
    th.join(timeout=30)
    row = {"case": f"{kind} {target}", "exit": proc.returncode, **info}
    if out.is_dir():
        (out / "fault.json").write_text(json.dumps({**row, "t_fault_ns": t_fault}))
    row.update(measure(out, t_fault[0] if t_fault else None, V_PATH))
    return row


def link_gaps(rec: Path) -> dict:
    """Over the run's second half (the trace): the oldest estimate the controller took
    [ticks] (the newest the estimator had published when the controller drained it) and the
    longest gap between the commands' arrivals at the robot [ms]: what
    ``controller.estimate_hold`` (10 ms) and ``robot.command_timeout`` (15 ms) must clear."""
    from common.node import load_timing

    c, e, r = (load_timing(rec, s) for s in ("controller", "estimator", "robot_sim"))
    if c is None or e is None or r is None or len(c["tick"]) < 100:
        return {}
    order = np.argsort(e["out"])
    e_out, e_tick = e["out"][order], np.maximum.accumulate(e["tick"][order])
    idx = np.searchsorted(e_out, c["estimate_in"], side="right") - 1
    half = c["tick"] > c["tick"].max() // 2
    ok = (idx >= 0) & half
    age = c["tick"][ok] - e_tick[idx[ok]]
    arrivals = np.sort(r["command_in"][(r["command_in"] > 0) & (r["tick"] > r["tick"].max() // 2)])
    gaps = np.diff(arrivals) * 1e-6
    return {
        "estimate_age_max_ticks": int(age.max()) if age.size else None,
        "command_gap_max_ms": float(gaps.max()) if gaps.size else None,
    }


def measure(out: Path, t_fault: int | None, v_path: float) -> dict:
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    row: dict = {"metrics": m, "cause": (m.get("failure") or "")[:90]}
    rec = out / "records"
    truth = {}
    for p in read_record(rec / "robot_sim.msgpack"):  # robot_sim records its ground truth
        try:
            msg = GroundTruth.decode(p)
        except Exception:
            continue
        truth.setdefault(msg.tick, msg)
    status = {}
    for p in read_record(rec / "controller.msgpack"):
        try:
            s = ControllerStatus.decode(p)
        except Exception:
            continue
        status.setdefault(s.tick, s)
    counted = 0
    for f in rec.glob("*.json"):
        try:
            inputs = json.loads(f.read_text()).get("inputs", {}).values()
            counted += sum(v["dropped"] + v["overwritten"] for v in inputs)
        except (ValueError, KeyError, TypeError):
            pass
    row["counted"] = counted
    row.update(link_gaps(rec))
    if t_fault is None or not truth or not (rec / "robot_sim.timing.npz").exists():
        return row
    timing = np.load(rec / "robot_sim.timing.npz")
    after = timing["tick"][timing["state_out"] >= t_fault]
    if after.size == 0:
        return row
    k0 = int(after[0])
    t_of = dict(zip(timing["tick"].tolist(), timing["state_out"].tolist(), strict=False))
    ticks = sorted(t for t in truth if t >= k0)
    # the reaction: the robot applied zero velocity (a stale-command stop; robot_sim's
    # summary), or the controller left the trace (its fault: retract)
    sim = (
        json.loads((rec / "robot_sim.json").read_text())
        if (rec / "robot_sim.json").exists()
        else {}
    )
    stops = [k for k in sim.get("stale_starts", []) if k >= k0]
    left = [k for k in ticks if k in status and status[k].phase != "trace"]
    # or the robot's loop ended (the launcher stopped the run): its last tick
    last = [max(t_of)] if t_of and sim.get("ticks") else []
    # or the tip slowed below 30 % of the path speed (the controller held the motion)
    pos_all = np.array([truth[k].ball_pos_w for k in ticks]) if ticks else np.zeros((0, 3))
    sp_all = np.linalg.norm(np.diff(pos_all, axis=0), axis=1) / 1e-3 if len(ticks) > 1 else []
    # (within 1 s of the fault: the path's own end is seconds later)
    slowed = [ticks[i + 1] for i, v in enumerate(sp_all[:1000]) if v < 0.3 * v_path][:1]
    candidates = {"zero velocity": stops[:1], "left trace": left[:1], "motion held": slowed,
                  "run stopped": last}  # fmt: skip
    react_tick = min((k for ks in candidates.values() for k in ks), default=None)
    if react_tick is not None and (m.get("status") != "ok" or slowed):
        row["react_ms"] = (t_of.get(react_tick, t_fault) - t_fault) * 1e-6
        row["reaction"] = next(name for name, ks in candidates.items() if ks[:1] == [react_tick])
    # peak force and tip speed while the trace goes on (the retract after it is not a lurch)
    end = min(left[:1], default=ticks[-1] + 1 if ticks else k0)
    window = [k for k in ticks if k < end] or ticks[:1]
    pos = np.array([truth[k].ball_pos_w for k in window])
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / 1e-3 if len(pos) > 1 else np.zeros(1)
    f = np.array([truth[k].f_n for k in ticks])
    row["peak_n"] = float(f.max()) if f.size else None
    row["tip_speed"] = float(speed.max())
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one row per kind")
    ap.add_argument("--only", default=None, help="one case, e.g. 'kill controller'")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the run folders here")
    ap.add_argument(
        "--lockstep", action="store_true",
        help="lockstep instead of real time: the clean run and the floods and rogues only "
        "(kills and pauses stop a lockstep loop by design)",
    )  # fmt: skip
    args = ap.parse_args()
    if args.lockstep:
        SCENARIO[-1] = "mode=lockstep"
    cases = [("clean", "-")]
    if args.quick:
        cases += [("kill", "controller"), ("pause", "estimator"), ("flood", "robot_command"),
                  ("rogue", "estimator")]  # fmt: skip
    else:
        cases += [(k, s) for k in ("kill", "pause") for s in SERVICES]
        cases += [("flood", k) for k in FLOODS]
        cases += [("rogue", "none"), ("rogue", "estimator")]
    if args.lockstep:
        cases = [c for c in cases if c[0] not in ("kill", "pause")]
    if args.only:
        cases = [tuple(args.only.split())]  # type: ignore[list-item]
    from common.config import load_scenario

    sc = load_scenario("plate_line", [])
    f_des, v_path = sc.task.force, sc.path.speed
    assert abs(v_path - V_PATH) < 1e-12, v_path
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(args.keep or tmp_s)
        auth = str(Secrets.create(tmp / "secrets").directory)
        rows = []
        for kind, target in cases:
            t0 = time.monotonic()
            row = run_case(kind, target, auth, tmp)
            row["wall_s"] = time.monotonic() - t0
            rows.append(row)
            say(f"# {row['case']}: exit {row['exit']} in {row['wall_s']:.0f} s", flush=True)
    clean = rows[0]["metrics"]
    mode = "lockstep" if args.lockstep else "real time"
    say(f"\nplate_line, {mode}, f_des {f_des} N, path speed {v_path * 1e3:.0f} mm/s\n")
    hdr = ("| case | exit | cause | reaction ms | peak F N (x f_des) | tip speed x path | "
           "bad counted | force RMS N | lateral RMS mm | no-contact |")  # fmt: skip
    say(hdr)
    say("|" + "---|" * 10)
    for r in rows:
        m = r["metrics"]

        def g(key: str, fmt: str, src: dict = m) -> str:
            v = src.get(key)
            return "n/a" if v is None else format(v, fmt)

        peak = r.get("peak_n")
        ps = f"{peak:.2f} ({peak / f_des:.2f})" if peak is not None else "n/a"
        sp = r.get("tip_speed")
        cause = r["cause"] or r.get("error", "") or ""
        if r.get("reaction"):
            cause = f"{cause} ({r['reaction']})"
        extra = ""
        if r["case"].startswith("rogue"):
            extra = f" joined={r.get('joined')} sent={r.get('sent')}"
        say(
            f"| {r['case']} | {r['exit']} | {cause}{extra} | {g('react_ms', '.1f', r)} | {ps} | "
            f"{'n/a' if sp is None else f'{sp / v_path:.2f}'} | {r['counted']} | "
            f"{g('force_error_rms_n', '.4f')} | {g('lateral_error_rms_mm', '.4f')} | "
            f"{g('no_contact_ticks', 'd')} |"
        )
    gap = rows[0].get("command_gap_max_ms")
    age = rows[0].get("estimate_age_max_ticks")
    say(
        f"\nclean run: force RMS {clean.get('force_error_rms_n')}, lateral RMS "
        f"{clean.get('lateral_error_rms_mm')}, late commands {clean.get('late_commands')}, "
        f"oldest estimate taken {'n/a (no timing)' if age is None else f'{age} ticks'}, "
        f"longest gap between commands {'n/a (no timing)' if gap is None else f'{gap:.2f} ms'}"
    )


if __name__ == "__main__":
    main()
