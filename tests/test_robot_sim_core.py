"""robot_sim core on the real Panda model in real MuJoCo: kinematics, F/T, friction, normals."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from common.config import Scenario, load_scenario
from common.geometry import angle_between_deg
from common.kinematics import ArmKinematics
from services.robot_sim.core import SimCore
from services.robot_sim.devices import PANDA_DDDQ_MAX
from tests.helpers import Presser, scenario_for, sliding_friction

KINDS = ["plane", "sine", "dome", "cylinder"]
# a point of each surface where the normal is tilted (workpiece frame xy)
TILTED_POINTS = {
    "plane": (0.02, 0.01),
    "sine": (0.01, 0.0),
    "dome": (0.04, 0.02),
    "cylinder": (0.05, 0.02),
}


def test_pinocchio_and_mujoco_agree_on_the_tip() -> None:
    sim = SimCore(Scenario())
    kin = ArmKinematics(Scenario().probe)
    rng = np.random.default_rng(0)
    worst_p, worst_r = 0.0, 0.0
    for _ in range(50):
        q = rng.uniform(kin.q_min, kin.q_max)
        sim.data.qpos[:7] = q
        sim.data.qpos[7] = 0.0
        mujoco.mj_kinematics(sim.model, sim.data)
        p, R = kin.forward(q)
        worst_p = max(worst_p, float(np.abs(sim.data.site("tip_nominal").xpos - p).max()))
        worst_r = max(
            worst_r, float(np.abs(sim.data.site("tip_nominal").xmat.reshape(3, 3) - R).max())
        )
    assert worst_p < 1e-6
    assert worst_r < 1e-6


def test_commands_are_clamped_to_velocity_and_position_limits() -> None:
    sim = SimCore(load_scenario("dome_arc", ["robot.workspace_margin=2.0"]))  # far from the part
    big = np.array([10.0, -10.0, 0.1, 5.0, -0.2, 9.0, 0.0])
    sim.step(big)  # the motion generator's first tick: within the jerk limit
    st = sim.state()
    assert np.all(np.abs(st.dq_applied) <= PANDA_DDDQ_MAX * sim.dt**2 + 1e-12)
    for _ in range(400):  # it ramps to the command within the acceleration limits
        sim.step(big)
    st = sim.state()
    assert np.all(np.abs(st.dq_applied) <= sim.dq_max + 1e-12)
    assert st.dq_applied[0] == pytest.approx(2.175) and st.dq_applied[1] == pytest.approx(-2.175)
    assert st.dq_applied[2] == pytest.approx(0.1)  # within limits: untouched
    assert st.clamped
    # drive joint 4 (limit -0.0698) upward for a long time: q_ref must stop inside the limit
    for _ in range(3000):
        sim.step(np.array([0, 0, 0, 2.0, 0, 0, 0]))
    assert sim.q_ref[3] <= sim.q_max[3] + 1e-12
    assert sim.data.qpos[3] < sim._kin.q_max[3]
    assert sim.state().dq_applied[3] == pytest.approx(0.0, abs=1e-9)
    # NaN commands are replaced by zero velocity and flagged stale
    sim.step(np.full(7, np.nan))
    assert sim.state().stale and np.allclose(sim.state().dq_applied, 0.0, atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_static_press_sensor_matches_contact_force(kind: str) -> None:
    pr = Presser(scenario_for(kind))
    point, normal = pr.surface_point(*TILTED_POINTS[kind])
    target = pr.place(point, normal)
    pr.hold(target, normal, 600)
    truth = pr.sim.truth()
    st = pr.sim.state()
    assert truth.in_contact
    assert 0.5 < truth.f_n < 4.0  # 1 mm into the surface: the probe and contact in series
    f_sensor = pr.sim.surface_force_from_sensor(st.wrench_s)
    rel = np.linalg.norm(f_sensor - truth.force_w) / np.linalg.norm(truth.force_w)
    assert rel < 0.02, (f_sensor, truth.force_w)
    # the world-frame wrench of the state is the same reading turned
    assert np.allclose(st.wrench_w[:3] + pr.sim.tool_mass * 9.81 * np.array([0, 0, 1.0]), f_sensor)


@pytest.mark.parametrize("force", [1.0, 5.0, 20.0])
@pytest.mark.parametrize("mu", [0.1, 0.3, 0.5, 0.8])
def test_sliding_friction_is_the_world_s_over_forces(mu: float, force: float) -> None:
    """The simulated friction is the one the scenario sets: sliding at 2 mm/s (the slowest
    trace speed, where MuJoCo's soft friction is weakest), |f_t|/|f_n| within 3 % of
    world.friction at 1, 5 and 20 N (measured: within 0.5 % at each; impratio 1 gave 0.27
    for mu 0.5 at 5 N and 0.08 for every mu at 20 N; benchmarks/bench_friction.py has the
    grid over 2-50 mm/s). The normal force at the depth pressed at rest: within 25 % of the
    press's (measured: at most 14.4 %, 1.144 N for 1 N at mu 0.8: the friction rows' pull on
    it)."""
    ratio, f_n = sliding_friction(mu, force, speed=0.002)
    assert abs(f_n / force - 1.0) < 0.25, f_n
    assert abs(ratio / mu - 1.0) <= 0.03, ratio


def test_sliding_contact_force_does_not_grow_with_the_speed() -> None:
    """The normal force of a contact held at one depth is the same at 5, 15 and 50 mm/s
    (mu 0.8, 1 N, the largest pull of the friction rows on it): within 2 % (measured: 1.319
    / 1.319 / 1.317 N; with the friction damping at solref's own above 9.5 mm/s 1.20 / 1.31
    / 2.08 N, the ball rising out of the part as it sped up)."""
    forces = [sliding_friction(0.8, 1.0, speed=v)[1] for v in (0.005, 0.015, 0.05)]
    assert max(forces) / min(forces) - 1.0 < 0.02, forces


@pytest.mark.parametrize("speed", [0.002, 0.015, 0.05])
def test_sliding_friction_opposes_the_slip(speed: float) -> None:
    """Coulomb's friction points against the slip, not only with mu's size: the probe held
    on a plane and slid at 2-50 mm/s along x and at 60 deg to it (mu 0.4, 2 N), the
    friction's mean direction within 0.3 deg of the slip's reverse (measured: 0.103 deg at
    50 mm/s and 60 deg, within 0.01 deg at 2 and 15 mm/s), and the ball's own travel along
    the commanded line."""
    for angle_deg in (0.0, 60.0):
        pr = Presser(scenario_for("plane", friction=0.4))
        point, normal = pr.surface_point(-0.02, 0.0)
        target = pr.place(point, normal, preload=2.0 / pr.sc.probe.stiffness)
        pr.hold(target, normal, 300)
        a = math.radians(angle_deg)
        d = np.array([math.cos(a), math.sin(a), 0.0])
        off_deg, b0 = [], None
        for i in range(1200):
            pr.hold(target + speed * d * (i * pr.sim.dt), normal, 1, v_ff=speed * d)
            t = pr.sim.truth()
            assert t.in_contact
            if i == 400:
                b0 = t.ball_pos_w.copy()
            if i > 400:
                f_t = t.force_w - float(t.force_w @ normal) * normal
                off_deg.append(
                    math.degrees(math.atan2(float(np.cross(-d, f_t) @ normal), float(-d @ f_t)))
                )
        travel = pr.sim.truth().ball_pos_w - b0
        assert abs(float(np.mean(off_deg))) < 0.3, (angle_deg, np.mean(off_deg))
        assert angle_between_deg(travel - float(travel @ normal) * normal, d) < 0.1


def test_sliding_friction_follows_a_jittering_slip() -> None:
    """Coulomb's friction against the slip tick by tick while the arm's motion jitters, as a
    force loop's response to sensor noise makes it (a 2 mm/s slide, 1 mm/s at 30 Hz along
    the diagonal of the tangent plane, mu 0.4, 2 N): the friction of each step within 1.5
    deg RMS of the slip after it, its mean within 0.2 deg of the mean of the slip's
    directions (measured: 0.26 and 0.07 deg; b v at 1 m/s^2 0.67 and 0.14; with the
    contact's own friction damping at every speed 2.62 and 0.69 deg, and in a closed-loop
    trace 12-15 and 1.7-3.4 deg)."""
    pr = Presser(scenario_for("plane", friction=0.4))
    point, normal = pr.surface_point(-0.02, 0.0)
    target = pr.place(point, normal, preload=2.0 / pr.sc.probe.stiffness)
    pr.hold(target, normal, 300)
    d = np.array([1.0, 0.0, 0.0])
    e = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    w, amp, speed = 2.0 * math.pi * 30.0, 0.001, 0.002
    forces, slips, last = [], [], None
    for i in range(2000):
        t = i * pr.sim.dt
        v = speed * d + e * amp * math.cos(w * t)
        pr.hold(target + speed * d * t + e * (amp / w) * math.sin(w * t), normal, 1, v_ff=v)
        data = pr.sim.data
        assert data.ncon == 1
        adr = data.contact[0].efc_address
        if last is not None and i > 500:
            forces.append(last)  # a step's friction and the slip after it
            slips.append(data.efc_vel[adr + 1 : adr + 3].copy())
        last = data.efc_force[adr + 1 : adr + 3].copy()

    def angle(x: np.ndarray) -> np.ndarray:
        return np.degrees(np.arctan2(x[..., 1], x[..., 0]))

    f, v = -np.array(forces), np.array(slips)
    per_tick = (angle(f) - angle(v) + 180.0) % 360.0 - 180.0
    coulomb = angle((v / np.linalg.norm(v, axis=1)[:, None]).mean(axis=0))
    assert float(np.sqrt(np.mean(per_tick**2))) < 0.8
    assert abs(float(angle(f.mean(axis=0)) - coulomb)) < 0.2


def test_sliding_friction_ratio_is_steady() -> None:
    """Coulomb's friction tick by tick, not only on average (mu 0.5, 2 N, 15 mm/s)."""
    pr = Presser(scenario_for("plane", friction=0.5))
    point, normal = pr.surface_point(-0.02, 0.0)
    target = pr.place(point, normal)
    pr.hold(target, normal, 300)
    v = np.array([0.015, 0.0, 0.0])
    ratios = []
    for i in range(1500):
        pr.hold(target + v * (i * pr.sim.dt), normal, 1, v_ff=v)
        if i > 300:
            t = pr.sim.truth()
            ratios.append(t.f_t / t.f_n)
    assert np.mean(ratios) == pytest.approx(0.5, abs=0.01)
    assert np.max(np.abs(np.array(ratios) - 0.5)) < 0.05


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (0.15, -0.1, 0.6)])
@pytest.mark.parametrize("kind", KINDS)
def test_true_normal_matches_analytic(kind: str, rpy) -> None:
    pr = Presser(scenario_for(kind, rpy=rpy))
    worst = 0.0
    for xy in [(0.0, 0.0), TILTED_POINTS[kind], (-TILTED_POINTS[kind][0], 0.0)]:
        point, normal = pr.surface_point(*xy)
        target = pr.place(point, normal)
        pr.hold(target, normal, 250)
        t = pr.sim.truth()
        assert t.in_contact
        analytic = pr.surface.normal_base_at(t.contact_pos_w)
        worst = max(worst, angle_between_deg(t.normal_w, analytic))
        # the reported point lies on the undeformed surface
        p_wp = pr.surface.to_wp(t.contact_pos_w)
        assert abs(p_wp[2] - pr.surface.height(p_wp[0], p_wp[1])) < 2e-5
    assert worst < 0.5


def test_sensor_noise_has_the_configured_spread() -> None:
    sim = SimCore(scenario_for("plane", noise=0.03))
    samples = []
    for _ in range(2000):
        sim.step(np.zeros(7))
        samples.append(sim.state().wrench_s[:3] - sim.true_wrench_s()[:3])
    std = np.std(np.array(samples), axis=0)
    assert np.all(np.abs(std - 0.03) < 0.004)


def test_same_seed_same_noise_other_seed_other_noise() -> None:
    a, b = SimCore(Scenario(seed=3)), SimCore(Scenario(seed=3))
    c = SimCore(Scenario(seed=4))
    for s in (a, b, c):
        s.step(np.zeros(7))
    assert np.array_equal(a.state().wrench_s, b.state().wrench_s)
    assert not np.array_equal(a.state().wrench_s, c.state().wrench_s)
    assert math.isfinite(a.state().wrench_s.sum())


def _tip_velocity_command(sim: SimCore, v: np.ndarray) -> np.ndarray:
    sim._kin.update(sim.data.qpos[:7].copy())
    Jv = sim._kin.tip_jacobian()[:3]
    return Jv.T @ np.linalg.solve(Jv @ Jv.T + 1e-6 * np.eye(3), v)


def test_the_robot_stops_and_retracts_at_its_own_force_limit() -> None:
    """Whoever commands it, the robot pushes no harder than robot.max_force (auto: above the
    controller's own limit): it stops, retracts along the measured force and ignores every
    command after; the reason names the limit."""
    sc = load_scenario("plate_line")
    sim = SimCore(sc)
    assert sim.guard.max_force == pytest.approx(10.0)  # max(3 * 2, 2 + 5) + 3
    peak, z_trip = 0.0, None
    for _ in range(4000):
        if sim.fault and z_trip is None:
            z_trip = float(sim.data.site_xpos[sim._tip_site][2])
        sim.step(_tip_velocity_command(sim, np.array([0.0, 0.0, -0.05])))
        peak = max(peak, sim.truth().f_n)
        if sim.stopped:
            break
    assert sim.stopped and "robot.max_force" in sim.fault, sim.fault
    assert peak < 1.5 * sim.guard.max_force, peak  # caught early, not at 66 N
    z_end = float(sim.data.site_xpos[sim._tip_site][2])
    assert z_trip is not None and z_end > z_trip + 0.003  # it backed off ~5 mm
    for _ in range(200):  # commands are ignored now
        sim.step(_tip_velocity_command(sim, np.array([0.0, 0.0, -0.05])))
    assert sim.truth().f_n < 0.5
    assert abs(float(sim.data.site_xpos[sim._tip_site][2]) - z_end) < 1e-4


def test_the_robot_stops_when_the_tip_leaves_its_workspace_box() -> None:
    sc = load_scenario("plate_line", ["robot.workspace_margin=0.05"])
    sim = SimCore(sc)
    for _ in range(3000):
        sim.step(_tip_velocity_command(sim, np.array([0.0, 0.08, 0.0])))  # sideways, away
        if sim.stopped:
            break
    assert sim.stopped and "workspace box" in sim.fault, sim.fault
    tip = sim.data.site_xpos[sim._tip_site]
    assert tip[1] < sim.guard.box_hi[1] + 0.01  # stopped within a few mm of the box
    dq = sim.data.qvel[:7].copy()
    for _ in range(150):  # commands are ignored: the arm comes to rest within its limits
        sim.step(_tip_velocity_command(sim, np.array([0.0, 0.08, 0.0])))
    assert np.abs(sim.data.qvel[:7]).max() <= 0.1 * np.abs(dq).max() + 1e-4


def _slide(sc: Scenario, speed: float) -> tuple[int, float]:
    """Drive the ball centre along the surface at y = 0 (offset 1 mm into it along the
    normal, probe along -n) over 60 mm from x = -30 mm at ``speed``, position control only:
    (ticks without contact, std of the true normal force [N])."""
    pr = Presser(sc)
    dt = pr.sim.dt

    def target(x: float) -> tuple[np.ndarray, np.ndarray]:
        p, n = pr.surface_point(x, 0.0)
        return p + n * (pr.r - 0.001), n

    x0 = -0.03
    t0, n0 = target(x0)
    pr.place(*pr.surface_point(x0, 0.0))
    pr.hold(t0, n0, 300)
    lost, forces = 0, []
    for i in range(int(0.06 / speed / dt)):
        x = x0 + speed * i * dt
        tgt, n = target(x)
        v = (target(x + speed * dt)[0] - tgt) / dt
        st = pr.sim.state()
        pr.kin.update(st.q)
        p, R = pr.kin.tip_pose()
        J = pr.kin.tip_jacobian()
        e = np.concatenate([v + 20 * (tgt - p), 5 * np.cross(R[:, 2], -n)])
        pr.sim.step(J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), e))
        t = pr.sim.truth()
        if t.in_contact:
            forces.append(t.f_n)
        else:
            lost += 1
    return lost, float(np.std(forces))


def _slide_over_sine(collision: str, speed: float) -> tuple[int, float]:
    sc = scenario_for("sine")
    return _slide(sc.replace(workpiece=sc.workpiece.replace(collision=collision)), speed)


def _slide_on_plate(mu: float, speed: float) -> tuple[int, float]:
    return _slide(scenario_for("plane", friction=mu), speed)


def test_high_friction_fast_slide_does_not_chatter() -> None:
    """mu 0.5 and 0.8 at 100 mm/s on a plate, position control only, with friction as set:
    the ball stays on the plate (measured: 0 ticks without contact over 60 mm, force std
    0.077 / 0.094 N; with the friction rows' pull growing with the speed 0 / 15 ticks and
    0.14 / 0.77 N, with a 6 ms contact time constant 19 ticks and 0.61 N at mu 0.5: a
    friction-driven limit cycle)."""
    for mu in (0.5, 0.8):
        lost, std = _slide_on_plate(mu, 0.1)
        assert lost <= 2 and std < 0.28, (mu, lost, std)


def test_sine_proxy_keeps_contact_sliding_fast() -> None:
    """The sine's default contact (a tangent proxy at the analytic closest point) keeps the
    ball on the surface at 15 and 50 mm/s (measured: 0 ticks without contact, force std
    0.020 / 0.093 N, the arm's servo lag with the wrist swinging); the chord facets, also
    without a lost tick, shake the force more (0.078 / 0.165 N: the ball rolls over their
    edges; with the friction rows' pull growing with the speed they lost 26 ticks at 50
    mm/s), why they are not the default."""
    lost, std = _slide_over_sine("proxy", 0.015)
    assert lost == 0 and std < 0.06
    lost, std_proxy = _slide_over_sine("proxy", 0.05)
    assert lost == 0 and std_proxy < 0.28
    lost, std_facets = _slide_over_sine("facets", 0.05)
    assert lost == 0 and std_facets > 1.3 * std_proxy  # the reason: edges shake the force
