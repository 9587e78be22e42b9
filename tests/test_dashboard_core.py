"""The live dashboard's core without Zenoh: what it computes for a batch of messages."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import rerun as rr

from common.config import load_scenario
from dashboards.live import DashboardCore


def test_a_batchs_link_poses_are_each_states_forward_kinematics() -> None:
    sc = load_scenario("dome_real")
    rec = rr.RecordingStream("test", recording_id="dash-core")
    core = DashboardCore(sc, rec, flush_every=100)
    rng = np.random.default_rng(0)
    qs = [np.array(sc.robot.q0) + rng.normal(size=7) * 0.2 for _ in range(30)]
    for k, q in enumerate(qs):
        msg = SimpleNamespace(stamp=0.02 * k, q=q, tick=20 * k, command_latency_us=300.0)
        core.on_state(msg)  # type: ignore[arg-type]
    core._link_rows()
    model, data = core.kin.model, core.kin.data
    for i in (1, 4, 7):
        col = core._cols[f"world/robot/link{i}"]
        assert col.times == [0.02 * k for k in range(30)]
        for q, p, quat in zip(qs, col.fields["translation"], col.fields["quaternion"]):
            pin.forwardKinematics(model, data, q)
            M = data.oMi[i]
            assert np.allclose(p, M.translation, atol=1e-12)
            R = pin.Quaternion(quat[3], *quat[:3]).toRotationMatrix()  # xyzw -> wxyz
            assert np.allclose(R, M.rotation, atol=1e-12)
    assert len(core._cols["plots/latency_ms"].times) == 29  # tick 0's is the hand-shake's
