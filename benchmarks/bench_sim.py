"""Benchmark: simulator core steps/s in sliding contact per workpiece kind (and CAD meshes:
the analytic dome tessellated into 50,000 and 313,000 triangles, with the contact proxy and
with one convex prism per triangle), and the robot_sim node's lockstep ticks/s against an
echo client (node in its own process).

    .venv/bin/python benchmarks/bench_sim.py [--no-facets]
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
from forcetrace.rig import Presser, scenario_for  # noqa: E402

POINTS = {
    "plane": (-0.02, 0.0),
    "sine": (-0.02, 0.0),
    "dome": (-0.03, 0.0),
    "cylinder": (-0.03, 0.0),
}


def core_steps_per_s(  # type: ignore[no-untyped-def]
    kind: str, steps: int = 3000, scenario=None
) -> float:
    pr = Presser(scenario if scenario is not None else scenario_for(kind, noise=0.03))
    x0, y0 = POINTS[kind]
    point, normal = pr.surface_point(x0, y0)
    target = pr.place(point, normal)
    pr.hold(target, normal, 200)
    v = 0.015  # m/s along the part's x, the target following the surface
    sim_time = 0.0
    for i in range(steps):
        point, normal = pr.surface_point(x0 + v * i * 1e-3, y0)
        target = point + normal * (pr.r - 0.001)
        st = pr.sim.state()
        pr.kin.update(st.q)
        p, R = pr.kin.tip_pose()
        J = pr.kin.tip_jacobian()
        vel = pr.surface.R_base_wp @ np.array([v, 0.0, 0.0])
        e = np.concatenate([vel + 20 * (target - p), 5 * np.cross(R[:, 2], -normal)])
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


def mesh_dome(edge: float, collision: str, folder: Path) -> tuple[object, int]:
    """scenario_for("dome") with the dome as a mesh of ``edge`` [m] (and its face count)."""

    from common import parts
    from common.surfaces import make_shape

    path = folder / f"dome_{edge * 1e5:.0f}.ply"
    if not path.exists():
        parts.write(path, *parts.tessellated_dome(0.15, 0.05, edge))
    sc = scenario_for("dome", noise=0.03)
    wp = sc.workpiece.replace(kind="mesh", file=str(path), collision=collision)
    return sc.replace(workpiece=wp), make_shape(wp).mesh.n_faces


def main() -> None:
    import tempfile

    POINTS["mesh"] = POINTS["dome"]
    sys.stdout.write("simulator core, sliding contact at 15 mm/s (step + state + truth):\n")
    rates = {}
    for kind in ("plane", "sine", "dome", "cylinder"):
        rates[kind] = core_steps_per_s(kind)
        sys.stdout.write(f"  {kind:9s} {rates[kind]:8.0f} steps/s\n")
    with tempfile.TemporaryDirectory() as tmp:
        runs = [(0.00125, "proxy"), (0.0005, "proxy")]
        if "--no-facets" not in sys.argv:
            runs.append((0.00125, "facets"))
        for edge, collision in runs:
            t0 = time.perf_counter()
            sc, n = mesh_dome(edge, collision, Path(tmp))
            rate = core_steps_per_s("mesh", 1500 if collision == "facets" else 3000, sc)
            sys.stdout.write(
                f"  dome as a mesh, {n:7d} triangles, {edge * 1e3:.2f} mm edges, {collision:6s}: "
                f"{rate:8.0f} steps/s ({rates['dome'] / rate:.2f}x slower than the analytic "
                f"dome; set-up {time.perf_counter() - t0:.1f} s)\n"
            )
    rate = node_lockstep_ticks_per_s()
    sys.stdout.write(f"robot_sim node, lockstep vs an echo client: {rate:.0f} ticks/s\n")


if __name__ == "__main__":
    main()
