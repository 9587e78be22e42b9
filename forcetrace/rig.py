"""A probe rig on the real simulator core, for studies of the simulated contact (friction,
force, geometry: ``benchmarks/bench_friction.py``, ``bench_sim.py``) and the tests: it places
the probe on a surface point by IK and holds a Cartesian target with a small Jacobian
controller, no controller service in the loop."""

from __future__ import annotations

import dataclasses

import numpy as np

from common.config import Scenario, SensorConfig, WorkpieceConfig
from common.kinematics import ArmKinematics
from common.surfaces import Surface
from services.robot_sim.core import SimCore


def scenario_for(
    kind: str, friction: float = 0.3, rpy=(0.0, 0.0, 0.0), noise: float = 0.0
) -> Scenario:
    wp = WorkpieceConfig.make(kind=kind, friction=friction, rpy=rpy)
    if kind == "sine":
        wp = wp.replace(size=(0.16, 0.08))
    if kind == "cylinder":
        wp = wp.replace(radius=0.12)
    return Scenario(workpiece=wp, sensor=SensorConfig(noise=noise, torque_noise=0.0))


class Presser:
    """Places the probe on a surface point (IK) and holds a Cartesian target."""

    def __init__(self, scenario: Scenario) -> None:
        self.sc = scenario
        self.sim = SimCore(scenario)
        self.kin = ArmKinematics(scenario.probe, scenario.robot.model)
        self.surface = Surface(scenario.workpiece)
        self.r = scenario.probe.radius

    def surface_point(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        p = self.surface.to_base(self.surface.project_wp(x, y))
        n = self.surface.R_base_wp @ self.surface.normal_wp(x, y)
        return p, n

    def place(self, point: np.ndarray, normal: np.ndarray, preload: float = 0.001) -> np.ndarray:
        """Teleport so the nominal ball centre is ``preload`` inside the surface."""
        target = point + normal * (self.r - preload)
        q = self.kin.solve_ik(target, -normal, np.array(self.sc.robot.q0), tol=1e-10)
        self.sim.set_configuration(q)
        return target

    def hold(self, target: np.ndarray, axis: np.ndarray, ticks: int, v_ff=None) -> None:
        v_ff = np.zeros(3) if v_ff is None else v_ff
        for i in range(ticks):
            st = self.sim.state()
            self.kin.update(st.q)
            p, R = self.kin.tip_pose()
            J = self.kin.tip_jacobian()
            tgt = target + v_ff * (i * self.sim.dt)
            e = np.concatenate([v_ff + 20 * (tgt - p), 5 * np.cross(R[:, 2], -axis)])
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), e)
            self.sim.step(dq)


def sliding_friction(
    mu: float, force: float, speed: float = 0.015, kind: str = "plane", ticks: int = 1500
) -> tuple[float, float]:
    """(median |f_t|/|f_n|, mean f_n [N]) of the probe sliding at ``speed`` [m/s] over a
    part of friction ``mu``, pressed with about ``force`` [N] (ground truth of the contact).
    The probe is made stiff (20 kN/m) so 20 N stays within the tip's travel; the press depth
    is servoed to the force before the slide, then held."""
    sc = scenario_for(kind, friction=mu)
    sc = sc.replace(
        probe=dataclasses.replace(sc.probe, stiffness=20000.0, damping=40.0),
        robot=dataclasses.replace(sc.robot, max_force=min(3.0 * force + 5.0, sc.robot.force_cap)),
    )
    pr = Presser(sc)
    point, normal = pr.surface_point(-0.02, 0.0)
    depth = force / sc.probe.stiffness
    target = pr.place(point, normal, preload=depth)
    stiffness = sc.probe.stiffness  # N/m, probe and contact in series: measured below
    for _ in range(8):  # the contact's own compliance adds to the probe's: servo the depth
        pr.hold(target, normal, 150)
        f_n = pr.sim.truth().f_n
        if abs(f_n - force) < 0.005 * force:
            break
        step = float(np.clip((force - f_n) / stiffness, -0.5 * depth, depth))
        depth += step
        target = point + normal * (pr.r - depth)
        pr.hold(target, normal, 150)
        f_new = pr.sim.truth().f_n
        if abs(step) > 1e-7 and f_new - f_n > 0.01 * force:
            stiffness = float(np.clip((f_new - f_n) / step, 500.0, 1e6))
    v = np.array([speed, 0.0, 0.0])
    ratios, forces = [], []
    for i in range(ticks):
        pr.hold(target + v * (i * pr.sim.dt), normal, 1, v_ff=v)
        if i > ticks // 3:
            t = pr.sim.truth()
            if t.in_contact:
                ratios.append(t.f_t / t.f_n)
                forces.append(t.f_n)
    return float(np.median(ratios)), float(np.mean(forces))
