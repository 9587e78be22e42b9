"""Benchmark: simulator core steps/s in sliding contact per workpiece kind, and the
robot_sim node's lockstep ticks/s against an echo client (node in its own process).

    .venv/bin/python benchmarks/bench_sim.py
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.keys import Keys  # noqa: E402
from common.messages import JointVelocityCommand, RobotState, now_ns  # noqa: E402
from common.transport import ZenohArgs, free_port, open_session  # noqa: E402
from tests.helpers import Presser, scenario_for  # noqa: E402

POINTS = {
    "plane": (-0.02, 0.0),
    "sine": (-0.02, 0.0),
    "dome": (-0.03, 0.0),
    "cylinder": (-0.03, 0.0),
}


def core_steps_per_s(kind: str, steps: int = 3000) -> float:
    pr = Presser(scenario_for(kind, noise=0.03))
    point, normal = pr.surface_point(*POINTS[kind])
    target = pr.place(point, normal)
    pr.hold(target, normal, 200)
    v = np.array([0.015, 0.0, 0.0])
    sim_time = 0.0
    for i in range(steps):
        st = pr.sim.state()
        pr.kin.update(st.q)
        p, R = pr.kin.tip_pose()
        J = pr.kin.tip_jacobian()
        e = np.concatenate([v + 20 * (target + v * i * 1e-3 - p), 5 * np.cross(R[:, 2], -normal)])
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), e)
        t0 = time.perf_counter()
        pr.sim.step(dq)
        pr.sim.state()
        pr.sim.truth()
        sim_time += time.perf_counter() - t0
    assert pr.sim.truth().in_contact, "lost contact while sliding"
    return steps / sim_time


def node_lockstep_ticks_per_s(ticks: int = 3000) -> float:
    ns = f"bench/{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohArgs(mode="router", listen=(endpoint,)))
    keys = Keys(ns)
    states = session.declare_subscriber(keys.robot_state, zenoh.handlers.FifoChannel(4096))
    pub = session.declare_publisher(keys.robot_command, express=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.robot_sim", "--scenario", "plate_line", "--namespace", ns,
         "--connect", endpoint, "--mode", "peer", "--insecure",
         "--set", f"run.max_time={ticks / 1000}",
         "--log-level", "WARNING"],
        cwd=ROOT,
    )  # fmt: skip
    try:
        t0 = None
        last = -1
        while last < ticks:
            st = RobotState.decode(states.recv().payload.to_bytes())
            if st.tick == last:
                continue
            last = st.tick
            if st.tick == 10:
                t0 = time.perf_counter()
            pub.put(JointVelocityCommand(tick=st.tick, stamp=st.stamp, wall_ns=now_ns(),
                                         dq=np.zeros(7)).encode())  # fmt: skip
        assert t0 is not None
        return (ticks - 10) / (time.perf_counter() - t0)
    finally:
        proc.wait(timeout=30)
        states.undeclare()
        pub.undeclare()
        session.close()


def main() -> None:
    sys.stdout.write("simulator core, sliding contact at 15 mm/s (step + state + truth):\n")
    for kind in ("plane", "sine", "dome", "cylinder"):
        sys.stdout.write(f"  {kind:9s} {core_steps_per_s(kind):8.0f} steps/s\n")
    rate = node_lockstep_ticks_per_s()
    sys.stdout.write(f"robot_sim node, lockstep vs an echo client: {rate:.0f} ticks/s\n")


if __name__ == "__main__":
    main()
