"""A realistic world: the part is not its model, the sensor and the command path are real.

Pure cores on the real Panda model and real MuJoCo; whole in-process runs where the number
asserted is a run's result (bounds ~3x the measured values, docs/results.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from common import approach, generate
from common.approach import (
    CLEARANCE_MARGIN,
    PATH_MARGIN,
    path_margin,
    path_targets,
    plan_approach,
    workspace_box,
)
from common.config import (
    RobotConfig,
    Scenario,
    SensorConfig,
    WorldConfig,
    load_scenario,
    scenario_from_dict,
    scenario_to_toml,
)
from common.errors import ConfigError, KinematicsError, PathError
from common.generate import random_scenario, random_scenario_dict
from common.geometry import angle_between_deg, matrix_to_rpy, rpy_to_matrix
from common.kinematics import ArmKinematics
from common.runfolder import compute_metrics, lateral_error, samples_columns
from common.surfaces import Surface
from common.tool import Tare, ToolModel, TrackedTare
from forcetrace.inprocess import run_inprocess
from services.planner.core import PlannerCore
from services.robot_sim.core import SimCore
from services.robot_sim.devices import CommandPath, FTSensorModel
from tests.helpers import Presser, scenario_for
from tests.test_robot_sim_core import KINDS
from tests.test_robot_sim_core import TILTED_POINTS as POINTS


def _metrics(sc: Scenario) -> tuple[dict, str | None]:
    r = run_inprocess(sc)
    return compute_metrics(samples_columns(r.samples), r.path, sc.run.dt, r.wall_s), r.failure


# --- the scenario contract ----------------------------------------------------------------
def test_world_overrides_only_what_it_names() -> None:
    sc = load_scenario("dome_arc", ["world.position=[0.551, 0.0, 0.102]", "world.friction=0.5"])
    w = sc.world_workpiece
    assert w.position == (0.551, 0.0, 0.102) and w.friction == 0.5
    assert (w.kind, w.params, w.rpy) == (sc.workpiece.kind, sc.workpiece.params, sc.workpiece.rpy)
    assert sc.workpiece.position == (0.55, 0.0, 0.10)  # the nominal part is untouched
    assert load_scenario("dome_arc").world_workpiece == load_scenario("dome_arc").workpiece
    with pytest.raises(ConfigError, match=r"world\.height"):
        load_scenario("dome_arc", ["world.height=0.5"])
    with pytest.raises(ConfigError, match=r"world\.kind"):
        load_scenario("dome_arc", ["world.kind='torus'"])
    with pytest.raises(ConfigError, match=r"world\.colour: not a key of kind .dome."):
        load_scenario("dome_arc", ["world.colour=1"])


def test_realism_keys_are_validated() -> None:
    for override, key in (
        ("sensor.drift=-1", "sensor.drift"),
        ("sensor.rate=1", "sensor.rate"),
        ("sensor.bias=[1,2,3]", "sensor.bias"),
        ("robot.delay=0.5", "robot.delay"),
        ("robot.packet_loss=0.9", "robot.packet_loss"),
        ("task.normal_source='cad'", "task.normal_source"),
        ("robot.q0=[0,0,0,0,0,0,0]", "robot.q0[3]"),
    ):
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            load_scenario("dome_arc", [override])
    fixed = load_scenario("dome_arc", ["task.normal_update=false"])
    assert fixed.task.normal_source == "fixed"  # the old key is an alias
    with pytest.raises(ConfigError, match="task.normal_update"):
        load_scenario("dome_arc", ["task.normal_update=false", "task.normal_source='nominal'"])


# --- robot_sim's devices --------------------------------------------------------------------
def test_sensor_model_bias_noise_drift_and_sample_hold() -> None:
    cfg = SensorConfig(noise=0.1, torque_noise=0.0, bias=(1.0, -2.0, 0.5, 0, 0, 0), rate=250.0)
    sensor = FTSensorModel(cfg, 0.001, seed=3)
    true = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    reads = []
    for k in range(4000):
        reads.append(sensor.read(true, k * 0.001))
        sensor.advance()
    reads = np.array(reads)
    assert np.allclose(reads[:, :3].mean(axis=0), [1.0, -2.0, 2.5], atol=0.01)
    assert reads[:, 0].std() == pytest.approx(0.1, rel=0.15)
    # 250 Hz on a 1 kHz loop: each sample is held for 4 ticks
    changes = np.count_nonzero(np.diff(reads[:, 0]))
    assert changes == pytest.approx(999, abs=2)
    drifting = FTSensorModel(dataclasses.replace(cfg, noise=0.0, drift=0.01), 0.001, seed=3)
    finals = []
    for seed in range(40):
        d = FTSensorModel(dataclasses.replace(cfg, noise=0.0, drift=0.01), 0.001, seed=seed)
        for _ in range(1000):
            d.advance()
        finals.append(d.drift[0])
    # a random walk of 0.01 N/sqrt(s): after 1 s the spread is 0.01 N
    assert np.std(finals) == pytest.approx(0.01, rel=0.35)
    assert drifting.drift[3] == 0.0  # nothing walked before advance()


def test_command_path_delays_and_holds_lost_commands() -> None:
    path = CommandPath(RobotConfig(delay=0.003), 0.001, seed=0)
    out = [path.push(np.full(7, float(k)))[0] for k in range(1, 8)]
    assert out == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]  # 3 ticks late
    lossy = CommandPath(RobotConfig(packet_loss=0.2), 0.001, seed=1)
    applied = [lossy.push(np.full(7, float(k)))[0] for k in range(1, 2001)]
    assert lossy.lost == pytest.approx(400, rel=0.15)
    held = sum(1 for k, a in enumerate(applied, start=1) if a != k)
    assert held == lossy.lost  # a lost command: the previous one is held
    assert all(a <= k for k, a in enumerate(applied, start=1))


@pytest.mark.parametrize("kind", KINDS)
def test_ground_truth_is_the_analytic_contact_of_the_world_part(kind: str) -> None:
    """Truth is good to 0.1 deg on every kind, on the facets of the sine model too, and it
    comes from [world], not from [workpiece]."""
    base = scenario_for(kind)
    world = WorldConfig.make(position=(0.5515, 0.001, 0.1012), rpy=(0.02, -0.015, 0.01))
    sc = dataclasses.replace(base, world=world)
    pr = Presser(sc)
    pr.surface = Surface(sc.world_workpiece)  # press on the real part
    x, y = POINTS[kind]
    point, normal = pr.surface_point(x, y)
    target = pr.place(point, normal)
    worst = 0.0
    for step in range(6):
        pr.hold(target + step * 0.0003 * np.cross(normal, [0, 0, 1.0]), normal, 150)
        truth = pr.sim.truth()
        assert truth.in_contact
        wp = pr.surface.to_wp(truth.contact_pos_w)
        analytic = pr.surface.R_base_wp @ pr.surface.normal_wp(wp[0], wp[1])
        assert abs(wp[2] - pr.surface.height(wp[0], wp[1])) < 1e-9  # on the world surface
        worst = max(worst, angle_between_deg(truth.normal_w, analytic))
        # MuJoCo's own contact normal agrees (facets of the sine model: within 0.5 deg)
        assert angle_between_deg(pr.sim.mujoco_contact_normal(), truth.normal_w) < 0.5
    assert worst < 0.1
    nominal = Surface(base.workpiece)
    wp_nom = nominal.to_wp(truth.contact_pos_w)
    n_nom = nominal.R_base_wp @ nominal.normal_wp(wp_nom[0], wp_nom[1])
    assert angle_between_deg(truth.normal_w, n_nom) > 0.5  # the model is not the world


def test_a_start_resting_on_the_simulated_part_is_told(caplog: pytest.LogCaptureFixture) -> None:
    """The real plate 7 mm above the start ball's bottom (an arm left resting on its
    part): robot_sim says so, how deep and what the tip's spring takes, and starts; a
    start clear of the part says nothing."""
    with caplog.at_level("WARNING", logger="services.robot_sim.core"):
        sim = SimCore(load_scenario("plate_line", ["world.position=[0.55, 0.0, 0.157]"]))
    assert sim.start_penetration == pytest.approx(0.007, abs=0.001)
    assert "starts 7.0 mm inside the simulated part" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="services.robot_sim.core"):
        assert SimCore(load_scenario("plate_line")).start_penetration == 0.0
    assert "inside the simulated part" not in caplog.text


def test_a_cylinder_part_ends_flat_at_its_length() -> None:
    """Generator seed 9055: the default start's ball sits 28 mm beyond the end of a 175 mm
    radius cylinder, under its top. Simulated as a capsule, the cap reached it (30 mm deep
    at the start, 15 N at tick 16, the run failed); a cylinder ends where its length does:
    no contact at the start, and the trace runs within every target (measured 0.014 mm,
    0.018 N, 0.61 deg)."""
    sc = random_scenario(9055)
    sim = SimCore(sc)
    assert not sim.truth().in_contact and sim.start_penetration == 0.0
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["lateral_error_rms_mm"] < 0.045 and m["force_error_rms_n"] < 0.05
    assert m["normal_error_rms_deg"] < 1.0


# --- the tool model and the tare ------------------------------------------------------------
def test_tare_removes_bias_for_every_later_orientation() -> None:
    sc = Scenario(sensor=SensorConfig(noise=0.05, bias=(1.5, -2.0, 1.8, 0.04, -0.05, 0.03)))
    sim = SimCore(sc)
    tool = ToolModel(sc.probe)
    tare = Tare(tool)
    for _ in range(500):  # the arm settles on its servo first
        sim.step(np.zeros(7))
    for _ in range(300):
        st = sim.state()
        tare.add(st.wrench_s, st.tip_rot_w)
        sim.step(np.zeros(7))
    assert tare.force_noise == pytest.approx(0.05, rel=0.2)
    # another orientation, in the air: the tared surface force is ~0 (weight removed)
    q = np.array(sc.robot.q0) + np.array([0.3, -0.2, 0.4, 0.3, -0.5, 0.4, 0.8])
    sim.set_configuration(q)
    sim.step(np.zeros(7))
    forces = []
    for _ in range(200):
        st = sim.state()
        forces.append(tool.surface_force_w(st.wrench_w, st.tip_rot_w, tare.offset_s))
        sim.step(np.zeros(7))
    assert np.linalg.norm(np.mean(forces, axis=0)) < 0.02
    untared = tool.surface_force_w(st.wrench_w, st.tip_rot_w)
    assert np.linalg.norm(untared) > 2.0  # without the tare the bias would be "contact"


def test_the_tracked_tare_follows_the_drift_to_the_touch_and_leaves_the_touch_out() -> None:
    """The sensor of the generator's realistic draws (0.09 N noise at 500 Hz, 0.01 N/sqrt(s)
    drift), held still for a 0.3 s tare (the second half averaged), then 1.2 s of seek in
    the air: the offset's error at the touch over 60 sensor seeds, the tare's alone
    against the tare tracked through the seek (tau 0.4 s). Then a touch ramping up over
    the last 0.1 s never enters the tracked offset."""
    tool = ToolModel(Scenario().probe)
    R = np.eye(3)
    load = tool.weight_load_s(R)
    cfg = SensorConfig(noise=0.09, torque_noise=0.0, bias=(0.0,) * 6, drift=0.01, rate=500.0)
    dt, errs_tare, errs_tracked = 0.001, [], []
    for seed in range(60):
        sensor = FTSensorModel(cfg, dt, seed=seed)
        tare = Tare(tool)
        k = 0
        for _ in range(300):
            reading = sensor.read(load, k * dt)
            if k >= 150:
                tare.add(reading, R)
            sensor.advance()
            k += 1
        tracked = TrackedTare(tool, tare.offset_s, 0.4, 0.1, dt)
        for _ in range(1200):
            tracked.add(sensor.read(load, k * dt), R)
            sensor.advance()
            k += 1
        truth = sensor.drift[2]
        errs_tare.append(tare.offset_s[2] - truth)
        errs_tracked.append(tracked.offset_s[2] - truth)
    rms_tare = float(np.sqrt(np.mean(np.square(errs_tare))))
    rms_tracked = float(np.sqrt(np.mean(np.square(errs_tracked))))
    # measured 0.0165 N and 0.0069 N
    assert rms_tracked < 0.6 * rms_tare, (rms_tracked, rms_tare)
    assert rms_tracked < 0.011
    quiet = TrackedTare(tool, np.zeros(6), 0.4, 0.1, dt)
    for i in range(1000):
        touch = np.array([0.0, 0.0, max(i - 900, 0) * 0.05, 0.0, 0.0, 0.0])
        quiet.add(load + touch, R)
    assert np.allclose(quiet.offset_s, 0.0, atol=1e-12)


def test_a_large_bias_leaves_no_visible_force_error() -> None:
    """+-2 N / 0.05 N m of unknown bias: the same trace as without it, to 1 %."""
    base = load_scenario("dome_arc", ["path.end=[-0.02, 0.0]"])
    clean, f0 = _metrics(base)
    biased = dataclasses.replace(
        base, sensor=dataclasses.replace(base.sensor, bias=(2.0, -2.0, 2.0, 0.05, -0.05, 0.05))
    )
    m, f1 = _metrics(biased)
    assert f0 is None and f1 is None
    assert m["force_error_rms_n"] <= 1.01 * clean["force_error_rms_n"] + 1e-4
    assert m["normal_error_rms_deg"] <= 1.01 * clean["normal_error_rms_deg"] + 1e-3
    assert m["force_error_rms_n"] < 0.03  # measured 0.0086 N


# --- phases that cannot hang ----------------------------------------------------------------
def test_noisy_sensor_settles_and_traces() -> None:
    """0.15 N noise: the press settles on the filtered force (it never did on raw samples)."""
    m, failure = _metrics(load_scenario("dome_arc", ["sensor.noise=0.15", "path.end=[-0.02, 0]"]))
    assert failure is None
    assert m["trace_ticks"] > 2000 and m["no_contact_ticks"] == 0
    assert m["force_error_rms_n"] < 0.08  # measured 0.024 N (whole arc)


def test_a_part_far_below_its_model_fails_in_seek_naming_it() -> None:
    sc = load_scenario("plate_line", ["world.position=[0.55, 0.0, 0.05]"])
    m, failure = _metrics(sc)
    assert failure is not None and "seek: no contact within 30 mm" in failure
    assert m["trace_ticks"] == 0
    json.dumps(m, allow_nan=False)  # valid JSON: no NaN


def test_max_time_names_the_phase() -> None:
    m, failure = _metrics(load_scenario("dome_arc", ["run.max_time=4.0"]))
    assert failure is not None and "run.max_time (4 s)" in failure and "phase" in failure
    json.dumps(m, allow_nan=False)


def test_press_limit_names_the_force() -> None:
    sc = load_scenario("plate_line", ["controller.press_time_max=0.2", "controller.settle_time=1"])
    _, failure = _metrics(sc)
    assert failure is not None and failure.startswith("controller: press:")


def test_turned_sine_part_is_approached_within_the_limits() -> None:
    """The case that stalled 30 mm short of the stand-off point (a joint at its limit)."""
    sc = load_scenario(
        "sine_surface",
        ["workpiece.rpy=[0.0, 0.0, 1.9]", "workpiece.position=[0.45, 0.25, 0.12]",
         "path.end=[-0.03, 0.0]"],
    )  # fmt: skip
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["no_contact_ticks"] == 0 and m["coverage"] > 0.98


@pytest.mark.parametrize(
    ("name", "force", "peak_measured"), [("plate_line", 20.0, 1.10), ("plate_line", 2.0, 1.058)]
)
def test_the_first_contact_does_not_overshoot(
    name: str, force: float, peak_measured: float
) -> None:
    """The press raises its set-point along a minimum-jerk curve (controller.press_rate),
    its rate fed forward, the force integral held, the admittance speed capped: the peak
    normal force of seek and press within 20 % of the set force (measured 10 % at 20 N,
    5.8 % at 2 N; a linear rise with the integral running 6 % and 17 %, and 20-23 % on 14
    of 38 held-out generator seeds; a step gave 50 % at 20 N)."""
    sc = load_scenario(name, [f"task.force={force}", "path.end=[-0.05, 0.0]"])
    r = run_inprocess(sc)
    assert r.failure is None, r.failure
    cols = samples_columns(r.samples)
    touch = np.isin(cols["phase"], ["seek", "press"])
    peak = float(np.max(cols["f_n_true"][touch])) / force
    assert peak <= min(1.2, 1.0 + 1.5 * (peak_measured - 1.0)), peak
    # the figure the run's metrics (and bench_generator) report
    m = compute_metrics(cols, r.path, sc.run.dt, r.wall_s)
    assert m["touch_force_peak_ratio"] == pytest.approx(peak, rel=1e-12)


# --- reach ----------------------------------------------------------------------------------
def _approach(sc: Scenario):  # type: ignore[no-untyped-def]
    path = PlannerCore(sc).path
    kin = ArmKinematics(sc.probe)
    r, ctl = sc.probe.radius, sc.controller
    standoff = path.points[0] + path.normals[0] * (r + ctl.approach_offset)
    move = plan_approach(
        kin, path.surface, np.array(sc.robot.q0), standoff, path.normals[0], r,
        ctl.approach_offset, ctl.approach_speed, sc.robot.workspace_margin,
        path_targets(path.points, path.normals, r),
    )  # fmt: skip
    return kin, path, move


def test_a_part_above_the_start_is_reached_over_a_clearance_plane() -> None:
    """The part's top 95 mm above the probe's start, beside it: the approach rises to the
    clearance plane (50 mm above the part's top), traverses, descends along the normal, its
    ball never within the clearance of the part; then the trace runs."""
    sc = load_scenario(
        "plate_line", ["workpiece.position=[0.45, 0.3, 0.25]", "path.end=[-0.02, 0.0]"]
    )
    kin, path, move = _approach(sc)
    assert len(move.waypoints) >= 4  # rise, traverse, descent, stand-off
    top = path.surface.extent_base()[1][2]
    p_rise, _ = kin.forward(move.waypoints[1])
    assert p_rise[2] >= top + CLEARANCE_MARGIN - 1e-6
    for t in np.linspace(0.0, move.duration, 400):
        q, _ = move.at(float(t))
        p, _ = kin.forward(q)
        w = path.surface.to_wp(p)
        if path.surface.contains_xy(w[0], w[1]):
            assert w[2] - path.surface.height(w[0], w[1]) > sc.probe.radius
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["no_contact_ticks"] == 0 and m["coverage"] > 0.98


def _heights_over_part(sc: Scenario, kin, path, move) -> list[float]:  # type: ignore[no-untyped-def]
    """The ball's heights [m] over the nominal part along the approach, where over it."""
    out = []
    for t in np.linspace(0.0, move.duration, 600):
        p, _ = kin.forward(move.at(float(t))[0])
        w = path.surface.to_wp(p)
        if path.surface.contains_xy(w[0], w[1]):
            out.append(float(w[2] - path.surface.height(w[0], w[1])))
    return out


@pytest.mark.parametrize(
    "seed, how",
    [(6, "the start just over a sine part, closer than the clearance"),
     (7, "the start beside a mesh part, below its top, at its edge")],
)  # fmt: skip
def test_an_approach_from_next_to_the_part_rises_clear_of_it(seed: int, how: str) -> None:
    """Generator seeds 6 and 7 were refused ("the rise over the clearance plane passes
    within 1 mm / under 4 mm"): from a start just over the part the rise only moves away
    from it, and from a start beside it the rise first steps out, away from the part; both
    then trace."""
    sc = random_scenario(seed)
    kin, path, move = _approach(sc)
    heights = _heights_over_part(sc, kin, path, move)
    p0 = kin.forward(np.array(sc.robot.q0))[0]
    w0 = path.surface.to_wp(p0)
    start_h = (
        float(w0[2] - path.surface.height(w0[0], w0[1]))
        if path.surface.contains_xy(w0[0], w0[1])
        else None
    )
    floor = sc.probe.radius if start_h is None else min(sc.probe.radius, start_h - 5e-4)
    assert heights and min(heights) >= floor, (how, min(heights), floor)
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["no_contact_ticks"] == 0 and m["coverage"] > 0.98


def test_the_approach_stays_inside_the_robot_s_workspace_box() -> None:
    """A tilted cylinder low beside the start (generator seed 9006): the straight joint
    move to it swung the tip 100 mm up, out of the robot's workspace box, and the robot
    stopped the run; the approach goes through Cartesian waypoints instead, inside the box
    the robot itself enforces, and the run traces."""
    sc = load_scenario(
        "cylinder_cross",
        ["workpiece.radius=0.0883", "workpiece.length=0.2655",
         "workpiece.rpy=[-0.0185, -0.2995, -0.5663]",
         "workpiece.position=[0.3806, -0.1813, 0.0286]",
         "path.start=[-0.0198, -0.01682]", "path.end=[-0.0434, 0.02309]"],
    )  # fmt: skip
    kin, path, move = _approach(sc)
    lo, hi = workspace_box(path.surface, kin.forward(np.array(sc.robot.q0))[0],
                           sc.robot.workspace_margin)  # fmt: skip
    for t in np.linspace(0.0, move.duration, 600):
        p, _ = kin.forward(move.at(float(t))[0])
        assert np.all(p >= lo) and np.all(p <= hi), (t, p, lo, hi)
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["no_contact_ticks"] == 0 and m["coverage"] > 0.98


def test_the_stand_off_configuration_leaves_the_joints_room_along_the_path() -> None:
    """Generator seed 9039 (a plate turned 1.5 rad and tilted, near the base): the
    configuration IK reaches from the start folds the elbow to 1.1 deg of its limit along
    the path, and the trace ran into it 6.5 mm short of the end. The approach now goes to a
    stand-off configuration that leaves every joint PATH_MARGIN of room along the path, and
    the trace runs within every target (measured 0.012 mm, 0.025 N, 0.25 deg; without the
    survey circle 0.004 mm, 0.017 N, 0.07 deg: a plate only moved, where the circle pins the
    start's normal to the sensor's noise)."""
    sc = random_scenario(9039)
    kin, path, move = _approach(sc)
    targets = path_targets(path.points, path.normals, sc.probe.radius)
    standoff = path.points[0] + path.normals[0] * (sc.probe.radius + sc.controller.approach_offset)
    q_near = kin.solve_ik(standoff, -path.normals[0], np.array(sc.robot.q0), iterations=400)
    assert path_margin(kin, q_near, targets) < math.radians(2.0)  # measured 1.1 deg
    assert path_margin(kin, move.waypoints[-1], targets) >= PATH_MARGIN
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["coverage"] > 0.99 and m["no_contact_ticks"] == 0
    assert m["lateral_error_rms_mm"] < 0.035 and m["force_error_rms_n"] < 0.075
    assert m["normal_error_rms_deg"] < 0.75


def test_a_trace_the_arm_cannot_finish_fails_naming_the_joint(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Seed 9039 again, the stand-off configuration the one nearest the start whatever room
    it leaves: following the path the arm reaches a joint limit and the trace's clock runs
    out short of the end. That is a failure named so, not a trace that ends well and a
    retract that fails."""
    monkeypatch.setattr(approach, "PATH_MARGIN", -math.inf)
    sc = random_scenario(9039)
    _, failure = _metrics(sc)
    assert failure is not None and "short of the path's end" in failure, failure
    assert "from its limit" in failure, failure


def test_a_re_tare_lift_from_an_outstretched_arm_rises_without_ringing() -> None:
    """Generator seed 30039 (a reshaped sine far out, from Franka's ready pose): the lift
    after the survey circle was a step to the approach speed fed back alone, which rang the
    outstretched arm's joint servo: the ball rose 17 mm of its 10 mm, came down into the
    part and the run failed ("lift: contact force 8.1 N over the limit 7.8 N"). As a
    minimum-jerk move it rises 9.75 mm (the 10 mm less the probe's spring relaxing) and
    no more, and the trace runs within every target (measured 0.013 mm, 0.029 N, 0.20 deg).
    Bounds: the lift's peak at most 1.1x approach_offset; 3x the measured errors."""
    sc = random_scenario(30039)
    r = run_inprocess(sc)
    assert r.failure is None, r.failure
    cols = samples_columns(r.samples)
    lift = np.flatnonzero(np.asarray(cols["phase"]) == "lift")
    assert lift.size > 0
    ball = ("x_hat_cnt", "y_hat_cnt", "z_hat_cnt")
    x = np.stack([np.asarray(cols[k], dtype=float)[lift] for k in ball], axis=1)
    n = np.array([float(cols[k][lift[0]]) for k in ("n_used_x", "n_used_y", "n_used_z")])
    rise = (x - x[0]) @ n
    assert rise.max() <= 1.1 * sc.controller.approach_offset, rise.max()
    m = compute_metrics(cols, r.path, sc.run.dt, r.wall_s)
    assert m["coverage"] > 0.99 and m["no_contact_ticks"] == 0, m
    assert m["lateral_error_rms_mm"] < 0.04 and m["force_error_rms_n"] < 0.09, m
    assert m["normal_error_rms_deg"] < 0.6, m


def test_a_start_under_the_part_is_refused_naming_why() -> None:
    with pytest.raises(PathError, match=r"starts \d+ mm under the part's surface"):
        PlannerCore(load_scenario("plate_line", ["workpiece.position=[0.55, 0.0, 0.25]"]))


def test_limit_aware_ik_reaches_what_the_arm_reaches() -> None:
    kin = ArmKinematics(Scenario().probe)
    rng = np.random.default_rng(5)
    q0 = np.array(Scenario().robot.q0)
    solved = 0
    for _ in range(30):
        q = rng.uniform(kin.q_min + 0.1, kin.q_max - 0.1)
        p, R = kin.forward(q)
        try:
            qs = kin.solve_ik(p, R[:, 2], q0, tol=1e-9)
        except KinematicsError:
            continue
        solved += 1
        p2, R2 = kin.forward(qs)
        assert np.linalg.norm(p2 - p) < 1e-8 and R2[:, 2] @ R[:, 2] > 1 - 1e-12
        assert np.all(qs >= kin.q_min) and np.all(qs <= kin.q_max)
    assert solved >= 28  # measured 30/30 (59/60 over a larger draw)
    with pytest.raises(KinematicsError, match="did not converge"):
        kin.solve_ik(np.array([1.5, 0.0, 0.1]), np.array([0, 0, -1.0]), q0)


def test_reach_check_names_the_first_unreachable_point() -> None:
    sc = load_scenario("plate_line", ["workpiece.position=[0.85, 0.0, 0.1]", "path.end=[0.09, 0]"])
    with pytest.raises(PathError, match=r"out of the arm's reach"):
        PlannerCore(sc)


def test_a_stretch_out_of_reach_between_sparse_checks_is_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Generator seed 30001 (the fillet mesh far out, a sine path up its 30 deg turn):
    from s = 38 mm on the pose is out of reach with the probe along the normal, between
    two of nine checks along the 71 mm path, and the trace found it: the arm's smallest
    singular value 0.147 -> 0.033, the joints at 2.6 rad/s for a 37 mm/s trace, contact
    lost and hit again at 15.4 N, the robot's force limit. Followed every 2 mm, the planner
    refuses it before it starts, naming the point; with the checks as sparse as before it
    does not (the check is what refuses)."""
    from common import paths

    with pytest.raises(PathError, match=r"s = 0\.03\d m\) is out of the arm's reach"):
        PlannerCore(random_scenario(30001))
    monkeypatch.setattr(paths, "REACH_STEP", 1.0)
    PlannerCore(random_scenario(30001))


# --- metrics ----------------------------------------------------------------------------------
def test_lateral_error_ignores_the_offset_along_the_normal() -> None:
    poly = np.array([[x, 0.0, 0.0] for x in np.linspace(0, 0.1, 101)])
    pts = np.array([[0.05, 0.0004, 0.003], [0.02, -0.001, -0.002]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    assert np.allclose(lateral_error(pts, normals, poly), [0.0004, 0.001])
    tilted = np.array([[0.0, math.sin(0.1), math.cos(0.1)]] * 2)
    d = lateral_error(pts, tilted, poly)
    assert d[0] == pytest.approx(abs(0.0004 * math.cos(0.1) - 0.003 * math.sin(0.1)), rel=1e-6)


def test_lateral_error_near_a_few_points_is_the_whole_paths_to_the_bit() -> None:
    # a raster (lines 5 mm apart, so other lines are within the 20 mm candidates) and a
    # random walk; batches of a few nearby points, and one far from the path (the margin
    # does not hold its nearest segment: the whole path is looked at)
    rng = np.random.default_rng(3)
    lines = [np.c_[np.linspace(0, 0.1, 200)[:: (-1) ** i], np.full(200, 0.005 * i), np.zeros(200)]
             for i in range(6)]  # fmt: skip
    walk = np.cumsum(rng.normal(size=(400, 3)) * 0.002, axis=0)
    for poly in (np.concatenate(lines), walk):
        for _ in range(20):
            centre = poly[rng.integers(len(poly))]
            pts = centre + rng.normal(size=(16, 3)) * 0.002
            normals = rng.normal(size=(16, 3))
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            whole = lateral_error(pts, normals, poly)
            assert np.array_equal(lateral_error(pts, normals, poly, margin=0.025), whole)
        far = np.array([poly.mean(axis=0) + [0.0, 0.0, 0.04]])
        up = np.array([[0.0, 0.0, 1.0]])
        assert np.array_equal(
            lateral_error(far, up, poly, margin=0.025), lateral_error(far, up, poly)
        )


def test_matrix_to_rpy_inverts_rpy_to_matrix() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        assert np.allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-12)


# --- estimation and the baselines -----------------------------------------------------------
def test_realistic_dome_meets_the_targets_and_beats_the_nominal_normal() -> None:
    """dome_real: 2 deg turned, 2 mm high, 0.1 N noise, 1 N bias, drift, 500 Hz, 2 ms delay,
    1 % loss. Measured (the default estimator, local): lateral 0.033 mm, force 0.030 N,
    normal 0.435 deg (the controller's, low-passed, 0.623), probe alignment 1.10 deg; the
    controller on the nominal normal 2.05 deg (3.3x)."""
    sc = load_scenario("dome_real")
    est, f0 = _metrics(sc)
    assert f0 is None
    assert est["lateral_error_rms_mm"] <= 0.1
    assert est["force_error_rms_n"] <= 0.08
    assert est["normal_error_rms_deg"] <= 1.0
    assert est["no_contact_ticks"] == 0 and est["coverage"] >= 0.98
    assert est["alignment_rms_deg"] <= 2.5
    nominal, _ = _metrics(load_scenario("dome_real", ["task.normal_source=nominal"]))
    assert nominal["used_normal_error_rms_deg"] >= 2 * est["used_normal_error_rms_deg"]
    assert nominal["used_normal_error_rms_deg"] >= 3 * est["normal_error_rms_deg"]


def test_fit_sees_the_tilted_plate_through_the_drift() -> None:
    """plate_real (tilted 2 deg, drifting sensor): the traced contact points pin the plane,
    so the normal does not rest on the drifting force alone. Measured: fit 0.53 deg (0.26
    with the contact points weighed as 50 um each, which the generator's curved parts did
    not bear), model 0.90, nominal 1.97 deg, as the controller used them (on the 4 ms force
    window: fit 0.55, model 0.67); the estimates themselves (before the controller's
    extrapolation to its own tick): fit 0.34, model 0.42 deg."""
    fit, f0 = _metrics(load_scenario("plate_real", ["estimator.method=fit"]))
    model, f1 = _metrics(load_scenario("plate_real", ["estimator.method=model"]))
    assert f0 is None and f1 is None
    assert fit["normal_error_rms_deg"] <= 0.8
    assert fit["used_normal_error_rms_deg"] <= 0.9 * model["used_normal_error_rms_deg"]
    assert fit["normal_error_rms_deg"] <= 0.95 * model["normal_error_rms_deg"]
    assert fit["lateral_error_rms_mm"] <= 0.045  # measured 0.015


def test_the_local_method_follows_a_reshaped_dome_beyond_its_cad() -> None:
    """Generator seed 12: the real dome another shape than its CAD (wider and flatter). The
    local method, the default (a Kalman filter on the part's deviation from its CAD, from
    the ball's track and the force), measured 0.55 deg, lateral 0.049 mm, force 0.047 N;
    the rigid pose fit 1.95 deg, 0.148 mm, 0.061 N."""
    local, f0 = _metrics(random_scenario(12))
    assert f0 is None
    assert local["normal_error_rms_deg"] <= 1.0
    assert local["lateral_error_rms_mm"] <= 0.1
    assert local["force_error_rms_n"] <= 0.1
    assert local["no_contact_ticks"] == 0 and local["coverage"] >= 0.98


def test_the_local_method_follows_a_dent_without_a_lag_of_its_own() -> None:
    """Generator seed 338: a 0.88 mm dent, 15 mm in radius, on the dome a polyline crosses at
    23 mm/s. The estimate is the filter's own slope, weighed against its noise; a low-pass
    of 0.1 s on it lagged the dent's slope. Measured 0.324 deg (the low-passed 0.688)."""
    local, f0 = _metrics(random_scenario(338))
    assert f0 is None
    assert local["normal_error_rms_deg"] <= 0.5
    assert local["lateral_error_rms_mm"] <= 0.1 and local["force_error_rms_n"] <= 0.1


def test_the_trace_follows_a_bump_the_normal_in_use_lags() -> None:
    """Generator seed 359: a 0.79 mm bump, 24 mm in radius, crossed at 36 mm/s at 4.2 N.
    The normal the controller follows is low-passed (0.8 s); along it the motion follows
    the estimate's own normal (controller.surface_feedforward), or the admittance meets the
    slope it lags as force. Measured: force 0.033 N, without the feed-forward 0.069."""
    on, f0 = _metrics(random_scenario(359))
    data = random_scenario_dict(359)
    data.setdefault("controller", {})["surface_feedforward"] = False
    off, f1 = _metrics(scenario_from_dict(data))
    assert f0 is None and f1 is None
    assert on["force_error_rms_n"] <= 0.05
    assert off["force_error_rms_n"] >= 1.5 * on["force_error_rms_n"]


def test_the_survey_measures_a_warped_plate_before_the_trace_starts() -> None:
    """Generator seed 28: a plane CAD over a warped sheet, its normal 3 deg off the CAD's
    where the probe touches. Measured: with the survey (1.5 mm, 10 mm/s, then the re-tare's
    lift) the estimate 0.33 deg and the controller's low-passed normal 0.95, lateral 0.067
    mm, force 0.034 N; without it 0.96 and 1.51 deg, 0.139 mm, 0.032 N (the first 0.3 s of
    trace carry 2.7 deg: the filter starts from the CAD and the static press tells
    nothing). The circle runs once, between the first press and the trace, within its
    radius of the touch point's circle."""
    on = random_scenario(28)  # the survey is on by default
    assert on.controller.survey_radius == 0.0015 and on.controller.survey_retare
    sc = dataclasses.replace(on, controller=dataclasses.replace(on.controller, survey_radius=0.0))
    r = run_inprocess(on)
    assert r.failure is None
    c = samples_columns(r.samples)
    phases = [p for i, p in enumerate(c["phase"]) if i == 0 or p != c["phase"][i - 1]]
    assert phases.count("survey") == 1
    assert phases[phases.index("survey") - 1] == "press"
    # then off the part for a re-tare and down again: the circle's drift is not the trace's
    assert phases[phases.index("survey") + 1 : phases.index("survey") + 6] == [
        "lift", "tare", "seek", "press", "trace",
    ]  # fmt: skip
    circle = np.flatnonzero(c["phase"] == "survey")
    x_des = np.stack([c["x_des"], c["y_des"], c["z_des"]], axis=1)[circle]
    reach = np.linalg.norm(x_des - x_des[0], axis=1).max()
    assert 2.9e-3 <= reach <= 3.0e-3 + 1e-9  # the circle's diameter
    with_survey = compute_metrics(c, r.path, on.run.dt, r.wall_s)
    r0 = run_inprocess(sc)
    assert r0.failure is None
    c0 = samples_columns(r0.samples)
    assert "survey" not in set(c0["phase"])  # survey_radius 0: straight into the trace
    without = compute_metrics(c0, r0.path, sc.run.dt, r0.wall_s)
    assert with_survey["normal_error_rms_deg"] <= 1.0
    assert with_survey["normal_error_rms_deg"] <= without["normal_error_rms_deg"]
    # the estimate does not wait for the controller's 0.8 s low-pass of it
    assert without["normal_error_rms_deg"] <= 0.75 * without["used_normal_error_rms_deg"]
    assert with_survey["used_normal_error_rms_deg"] <= 0.7 * without["used_normal_error_rms_deg"]
    assert with_survey["lateral_error_rms_mm"] <= 0.1
    assert with_survey["force_error_rms_n"] <= 0.08


def test_the_local_methods_mu_holds_on_a_slow_trace() -> None:
    """plate_real at 4 mm/s (half its path): the local filter's mu over the trace's second
    half against the simulated part's 0.25. Along a gently curving path mu and the
    sensor-drift state tilt the force nearly alike; with the measured slip's direction
    (wandering at this speed, the friction not following) in the filter, mu fell to 0.214
    (-14 %) while the drift state took the friction; with the planned direction, 0.252
    (+0.8 %)."""
    sc = load_scenario("plate_real", ["path.speed=0.004", "path.end=[0.0, 0.0]"])
    r = run_inprocess(sc)
    assert r.failure is None
    c = samples_columns(r.samples)
    trace = np.flatnonzero(c["phase"] == "trace")
    mu = float(np.median(c["mu_hat"][trace[len(trace) // 2 :]]))
    assert abs(mu / sc.world_workpiece.friction - 1.0) <= 0.05, mu


def test_the_tangent_basis_is_carried_by_the_minimal_rotation() -> None:
    """The local method's tangent basis follows the nominal normal as it turns: still
    orthonormal and perpendicular to the new normal, and a direction perpendicular to both
    normals (the turn's axis) is kept."""
    from services.estimator.local import transport

    m_old = np.array([0.0, 0.0, 1.0])
    B = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    m_new = np.array([np.sin(0.2), 0.0, np.cos(0.2)])  # turned 0.2 rad about y
    B2 = transport(B, m_old, m_new)
    assert np.allclose(B2.T @ B2, np.eye(2), atol=1e-12)
    assert np.allclose(B2.T @ m_new, 0.0, atol=1e-12)
    assert np.allclose(B2[:, 1], [0.0, 1.0, 0.0], atol=1e-12)  # the turn's axis
    assert np.allclose(B2[:, 0], [np.cos(0.2), 0.0, -np.sin(0.2)], atol=1e-12)


# --- the generator -------------------------------------------------------------------------
def test_generator_is_seeded_and_valid() -> None:
    assert random_scenario_dict(7) == random_scenario_dict(7)
    assert random_scenario_dict(7) != random_scenario_dict(8)
    drawn = [random_scenario(s).workpiece for s in range(40)]
    assert {w.kind for w in drawn} == set(generate.KINDS)
    assert {Path(w.params.file).name for w in drawn if w.kind == "mesh"} == set(generate.MESH_PARTS)
    for s in range(40):
        sc = random_scenario(s)
        turn = angle_between_deg(
            rpy_to_matrix(sc.world_workpiece.rpy)[:, 2], rpy_to_matrix(sc.workpiece.rpy)[:, 2]
        )
        assert turn <= 2.0 + 1e-6
        offset = np.subtract(sc.world_workpiece.position, sc.workpiece.position)
        assert np.linalg.norm(offset) <= 0.003 + 1e-6
        assert sc.sensor.noise >= 0.05 and max(map(abs, sc.sensor.bias[:3])) <= 1.0


def test_generator_draws_real_parts_of_another_shape_and_starts_of_every_kind() -> None:
    """About half the seeds simulate another shape than the CAD the planner and controller
    are told (each kind's way; a plate warped as a sine), from streams of their own: the
    rest of a seed's scenario is the same with or without them."""
    shapes, starts = set(), set()
    for s in range(80):
        data = random_scenario_dict(s)
        what, keys = generate.shape_error(data["workpiece"], s, data["path"])
        starts.add(generate.start_pose(data["workpiece"], s)[0])
        sc = random_scenario(s)
        nominal, real = sc.workpiece, sc.world_workpiece
        if not what:
            assert (real.kind, real.params) == (nominal.kind, nominal.params)
            continue
        shapes.add(what)
        if what == "plate warped":
            assert nominal.kind == "plane" and real.kind == "sine"
            assert 0.0005 <= real.params.amplitude <= 0.002
        elif what in ("dome bump", "dome dent"):
            assert real.params == nominal.params and nominal.bump[2] == 0.0
            x, y, height, radius = real.bump
            assert 0.0003 <= abs(height) <= 0.001 and 0.012 <= radius <= 0.03
            assert (height > 0) == (what == "dome bump")
            assert Surface(real).shape.has_proxy  # a bump touches through the proxy
        elif what == "mesh scaled":
            assert real.params.file == nominal.params.file
            assert real.params.scale != nominal.params.scale == (1.0, 1.0, 1.0)
        else:
            assert real.kind == nominal.kind and real.params != nominal.params
        assert data["path"] == random_scenario_dict(s)["path"]
    assert shapes == {
        "dome reshaped", "dome bump", "dome dent", "cylinder radius", "sine reshaped",
        "plate warped", "mesh scaled",
    }  # fmt: skip
    assert starts == set(generate.START_KINDS)


def test_a_generated_start_is_never_in_the_part() -> None:
    """A drawn start whose ball would be in the part (held-out 30016: the default pose 13
    mm under a 22 mm panel's surface, which the planner refuses; seed 6: the ball 3.6 mm
    into a sine part, the tip's spring taking 7.2 N) is drawn above the part instead."""
    data = random_scenario_dict(30016)
    assert generate.starts_in_part(data["workpiece"], None)
    assert generate.start_pose(data["workpiece"], 30016)[0] == "above"
    assert not generate.starts_in_part(data["workpiece"], data["robot"]["q0"])
    PlannerCore(random_scenario(30016))  # an approach exists: not refused
    for s in range(40):
        data = random_scenario_dict(s)
        assert not generate.starts_in_part(data["workpiece"], data["robot"].get("q0")), s


def test_generated_scenarios_round_trip_through_toml(tmp_path: Path) -> None:
    """What ``forcetrace generate`` writes loads back as the same scenario (it once wrote
    ``np.float64(...)`` into [world], which no TOML reader takes), and so does the
    scenario.toml the launcher writes for the services."""
    for s in range(40):
        sc = random_scenario(s)
        path = tmp_path / f"{s}.toml"
        path.write_text(scenario_to_toml(sc))
        loaded = load_scenario(str(path))
        assert loaded == dataclasses.replace(sc, base_dir=loaded.base_dir), s


# the first four seeds (a dome and a plane from Franka's ready pose and the default start, two
# mesh parts whose real mesh is their CAD scaled by 1-10 %): lateral [mm], force [N] and
# normal [deg] error RMS, measured by
# `python benchmarks/bench_generator.py --first 0 --count 4` (bb6c810, 2026-12-25)
GENERATED_MEASURED = {
    0: (0.0053, 0.0292, 0.161),
    1: (0.0206, 0.0413, 0.370),
    2: (0.0194, 0.0409, 0.887),
    3: (0.0232, 0.0511, 0.437),
}


@pytest.mark.parametrize("seed", sorted(GENERATED_MEASURED))
def test_generated_scenarios_trace_or_are_refused(seed: int) -> None:
    """Never a hang, never a silent success: refused before start, or traced and measured.
    Seed 3 (a mesh part, its real mesh scaled from its CAD, 2.1 N) misses the force target
    by 0.0011 N (0.044 N with sensor.drift = 0), see docs/results.md;
    benchmarks/bench_generator.py runs the held-out seeds and reports every miss."""
    sc = random_scenario(seed)
    try:
        PlannerCore(sc)
    except PathError:
        return
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["no_contact_ticks"] == 0 and m["coverage"] >= 0.98
    targets = {"lateral_error_rms_mm": 0.1, "force_error_rms_n": 0.05, "normal_error_rms_deg": 1.0}
    for (key, target), measured in zip(targets.items(), GENERATED_MEASURED[seed], strict=True):
        # 3x the measured value, but never past the target it meets; a known miss: 1.5x
        bound = min(3 * measured, target) if measured <= target else 1.5 * measured
        assert m[key] <= bound, (key, m[key], bound)


def test_a_metric_that_is_not_a_number_prints_as_n_a() -> None:
    """The summary line never prints nan: a metric not measured reads n/a."""
    from common.runfolder import format_metric

    m = {"nan": float("nan"), "inf": float("inf"), "none": None, "ok": 0.25}
    assert [format_metric(m, k, ".2f") for k in ("nan", "inf", "none", "missing", "ok")] == [
        "n/a", "n/a", "n/a", "n/a", "0.25",
    ]  # fmt: skip


def test_the_summary_line_tells_a_trace_held_back_from_its_plan() -> None:
    from forcetrace.run import summary_line

    line = summary_line({"trace_time_s": 8.5, "planned_trace_time_s": 8.0, "coverage": 1.0})
    assert "trace 8.50 s of 8.00 s planned (+6.2 %)" in line, line
    assert "trace n/a s of n/a s planned" in summary_line({}), summary_line({})
    nan = summary_line({"trace_time_s": float("nan"), "planned_trace_time_s": 8.0})
    assert "trace n/a s of 8.00 s planned," in nan and "nan" not in nan, nan


def test_a_hard_press_does_not_mislead_the_local_filter() -> None:
    """Generator seed 31 (a cylinder 1 % smaller than its CAD, realistic sensor) pressed
    with 15 N instead of its 1.3 N: the ball sinks ~6.5 mm into the simulated part, and
    as it starts to slide it sinks anew by 0.2-0.3 mm, which the track's heights read as a
    10-14 deg slope. The filter lets its slope go after a run of force tilts it dropped,
    and counts the start's settling in the ball's net travel, not in its noisy steps; the
    survey circle presses at most controller.survey_force (5 N) and the trace presses 15 N
    from its own touch (measured: the controller's normal 0.40 deg RMS, the estimate 0.41,
    force 0.078 N; the circle at 15 N: 3.27 and 5.94 deg, 0.37 N; no circle: 1.07 and 2.18
    deg; with every force tilt dropped from 0.3 s into the trace on, 4.69 and 5.78; the
    servo's yield led from the measured force instead of the contact's model: 1.16 and 2.09
    deg, 0.128 N)."""
    sc = random_scenario(31)
    sc = dataclasses.replace(sc, task=dataclasses.replace(sc.task, force=15.0))
    m, failure = _metrics(sc)
    assert failure is None, failure
    assert m["used_normal_error_rms_deg"] < 1.2, m
    assert m["normal_error_rms_deg"] < 1.25, m
