"""Algorithm 1 on synthetic forces with known normal and friction."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import EstimatorConfig, ProbeConfig
from common.errors import ConfigError
from common.geometry import angle_between_deg
from common.messages import ControllerStatus, RobotState
from common.tool import GRAVITY_W
from services.estimator.core import EstimatorCore

PROBE = ProbeConfig()
TOOL = PROBE.mass + PROBE.ball_mass


def state_with_force(
    tick: int, f_surface: np.ndarray, n: np.ndarray | None = None,
    force_noise: np.ndarray | None = None, torque_noise: np.ndarray | None = None,
) -> RobotState:  # fmt: skip
    """The reading of a probe pointing up the world's z (sensor at -length z, tip at the
    origin) pushed by ``f_surface`` [N] at the contact point below the ball along the
    outward normal ``n`` (default: the force's direction): the force and its moment about
    the sensor, with the tool's weight, and each channel's noise if given."""
    f_surface = np.asarray(f_surface, float)
    n = f_surface / np.linalg.norm(f_surface) if n is None else np.asarray(n, float)
    z = np.array([0.0, 0.0, 1.0])
    deflection = -float(f_surface @ z) / PROBE.stiffness
    lever = z * (PROBE.length - deflection) - PROBE.radius * n
    com = z * (PROBE.mass * PROBE.length / 2 + PROBE.ball_mass * PROBE.length) / TOOL
    moment = np.cross(lever, f_surface) + np.cross(com, TOOL * GRAVITY_W)
    if torque_noise is not None:
        moment = moment + torque_noise
    force = f_surface + TOOL * GRAVITY_W
    if force_noise is not None:
        force = force + force_noise
    wrench_w = np.concatenate([force, moment])
    z7 = np.zeros(7)
    return RobotState.single(tick=tick, stamp=tick * 1e-3, wall_ns=0, q=z7, dq=z7, dq_applied=z7,
                      wrench_s=wrench_w.copy(), wrench_w=wrench_w, tip_pos_w=np.zeros(3),
                      tip_rot_w=np.eye(3))  # fmt: skip


def status(
    tick: int, v: np.ndarray, phase: str = "trace", n_ref=(0.0, 0.0, 1.0)
) -> ControllerStatus:
    v = np.asarray(v, float)
    z = np.zeros(3)
    return ControllerStatus(tick=max(tick, 0), stamp=0.0, wall_ns=0, phase=phase, v_des=v, v_cmd=v,
                            v_contact=v, v_measured=v, n_used=np.array(n_ref, float), x_des=z,
                            x_cnt_hat=z, wrench_offset_s=np.zeros(6),
                            n_nom=np.array(n_ref, float))  # fmt: skip


def run(
    cfg: EstimatorConfig, n_true: np.ndarray, mu: float, ticks: int, noise: float, seed=0,
    n_nom: np.ndarray | None = None,
):  # fmt: skip
    """Slide along t (tangent to n_true) with Coulomb friction; return the last estimate.
    ``n_nom``: the nominal part's normal the controller reports (default: the true one)."""
    n_nom = n_true if n_nom is None else n_nom
    rng = np.random.default_rng(seed)
    core = EstimatorCore(cfg, PROBE, 1e-3)
    t = np.cross(n_true, [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t)
    v = 0.015 * t
    est = None
    errors = []
    for k in range(ticks):
        f = 2.0 * n_true - mu * 2.0 * t
        f_noise = rng.standard_normal(3) * noise
        state = state_with_force(k, f, n_true, force_noise=f_noise)
        phase = "press" if k < 10 else "trace"  # as in a run: pressed first, then tracing
        est = core.update(state, status(k - 1, v, phase, n_ref=n_nom))
        if k >= ticks // 2:
            errors.append(angle_between_deg(est.n_hat, n_true))
    core.error_rms_deg = float(np.sqrt(np.mean(np.square(errors))))
    return core, est


@pytest.mark.parametrize("mu", [0.1, 0.3, 0.5])
def test_friction_compensated_normal_and_mu_converge(mu: float) -> None:
    n_true = np.array([np.sin(0.4), 0.0, np.cos(0.4)])
    core, est = run(EstimatorConfig(method="friction"), n_true, mu, 2000, noise=0.03)
    assert est.mu_bar == pytest.approx(mu, abs=0.01)
    assert core.error_rms_deg < 0.3  # 0.03 N noise per axis on 2 N
    assert est.valid


def test_model_method_learns_the_part_error_with_less_noise() -> None:
    """The nominal normal is 2 deg off the true one; "model" learns the deviation (seen by
    Algorithm 1's normal) and averages it over residual_tau, so at 0.1 N noise it is ~3x
    less noisy than Algorithm 1 alone; the nominal normal keeps its 2 deg."""
    n_true = np.array([np.sin(0.4), 0.0, np.cos(0.4)])
    n_nom = np.array([np.sin(0.4 + np.radians(2.0)), 0.0, np.cos(0.4 + np.radians(2.0))])
    errors = {}
    for method in ("model", "friction"):
        core, est = run(EstimatorConfig(method=method), n_true, 0.3, 3000, 0.1, n_nom=n_nom)
        errors[method] = core.error_rms_deg
    assert errors["model"] < 0.3  # measured 0.15 deg
    assert errors["model"] < 0.6 * errors["friction"]  # measured 0.15 vs 0.42 deg


def test_a_trace_planned_slower_than_v_eps_still_slides() -> None:
    """The slip threshold is at most a quarter of the planned speed: sliding at 1.5 mm/s on
    a path planned at 2 mm/s, Algorithm 1 compensates the friction (the raw normal of a
    2 mm/s threshold is the force's, off by the friction angle: 16.7 deg at mu 0.3)."""
    n_true = np.array([np.sin(0.2), 0.0, np.cos(0.2)])
    t = np.cross(n_true, [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t)
    friction = EstimatorConfig(method="friction")
    assert EstimatorCore(friction, PROBE, 1e-3, path_speed=0.015).state.v_eps == 0.002
    assert EstimatorCore(
        EstimatorConfig(method="friction", v_eps_share=0.0), PROBE, 1e-3, path_speed=0.002
    ).state.v_eps == 0.002  # fmt: skip
    errors = {}
    for speed in (None, 0.002):
        core = EstimatorCore(EstimatorConfig(method="friction"), PROBE, 1e-3, path_speed=speed)
        for k in range(800):
            f = 2.0 * n_true - 0.3 * 2.0 * t
            est = core.update(state_with_force(k, f), status(k - 1, 0.0015 * t, "trace"))
        errors[speed] = angle_between_deg(est.n_raw, n_true)
    assert core.state.v_eps == pytest.approx(0.0005)
    assert errors[0.002] < 0.1 and errors[None] > 15.0, errors  # deg


def test_fit_method_needs_the_nominal_part() -> None:
    with pytest.raises(ConfigError, match="estimator.method"):
        EstimatorCore(EstimatorConfig(method="fit"), PROBE, 1e-3)


def test_tangent_method_needs_no_mu() -> None:
    """Removing the force along the slip leaves the normal, whatever mu is (no warm-up)."""
    n_true = np.array([np.sin(0.3), 0.0, np.cos(0.3)])
    for mu in (0.1, 0.6):
        core, est = run(EstimatorConfig(method="tangent"), n_true, mu, 600, noise=0.0)
        assert angle_between_deg(est.n_hat, n_true) < 1e-6
        assert est.mu_bar == pytest.approx(mu, abs=1e-6)


def test_raw_method_is_biased_by_the_friction_angle() -> None:
    n_true = np.array([0.0, 0.0, 1.0])
    # the force channels alone: the torque's lateral force needs the contact point, which
    # a normal 17 deg off places 1.5 mm astray (0.4 deg more or less of the bias)
    _, est = run(EstimatorConfig(method="raw", torque=False), n_true, 0.3, 1500, noise=0.0)
    assert angle_between_deg(est.n_hat, n_true) == pytest.approx(
        np.degrees(np.arctan(0.3)), abs=0.2
    )


def test_no_update_outside_trace_or_when_static_or_unloaded() -> None:
    core = EstimatorCore(EstimatorConfig(method="model"), PROBE, 1e-3)
    tilted = np.array([0.5, 0.0, 1.0])
    # approach: the estimate is the controller's reference normal, whatever the force says
    est = core.update(
        state_with_force(1, 2 * tilted), status(0, [0.01, 0, 0], "approach", (0, 0, 1))
    )
    assert np.allclose(est.n_hat, [0, 0, 1]) and not est.valid
    # trace but static: no mu samples, the normal stays (warm-up not reached)
    for k in range(2, 400):
        est = core.update(state_with_force(k, 2 * tilted), status(k - 1, [0, 0, 0]))
    assert np.allclose(est.n_hat, [0, 0, 1]) and not est.valid
    # trace, moving, but no contact force: nothing learned
    for k in range(400, 800):
        est = core.update(state_with_force(k, np.array([0, 0, 0.1])), status(k - 1, [0.01, 0, 0]))
    assert est.mu_bar == 0.0 and not est.valid


def test_jump_gate_rejects_outliers() -> None:
    n_true = np.array([0.0, 0.0, 1.0])
    core, est = run(EstimatorConfig(method="model"), n_true, 0.3, 800, noise=0.0)
    before = est.n_hat.copy()
    sideways = np.array([2.0, 0.0, 0.2])  # 84 deg away: an impact, not a surface
    est = core.update(state_with_force(800, sideways), status(799, [0.015, 0, 0]))
    assert np.allclose(est.n_hat, before) and not est.valid and core.rejected == 1


def test_mu_sign_kept_and_clipped() -> None:
    core = EstimatorCore(EstimatorConfig(method="model", warmup=0.0), PROBE, 1e-3)
    # a force along the motion is not friction: mu_k clipped at 0
    for k in range(50):
        est = core.update(
            state_with_force(k, np.array([0.5, 0, 2.0])), status(k - 1, [0.015, 0, 0])
        )
    assert est.mu_k == 0.0


def test_linear_weights_favour_recent_samples() -> None:
    cfg = EstimatorConfig(method="friction", window=100, weights="linear", warmup=0.0)
    core = EstimatorCore(cfg, PROBE, 1e-3)
    n = np.array([0.0, 0.0, 1.0])
    for k in range(100):
        mu = 0.1 if k < 50 else 0.5
        core.update(state_with_force(k, 2 * n - mu * 2 * np.array([1.0, 0, 0])),
                    status(k - 1, [0.015, 0, 0]))  # fmt: skip
    assert core.window_mean() > 0.3  # the uniform mean would be 0.3


def test_every_configured_method_is_a_registered_class() -> None:
    """estimator.method names a class of the registry (the config validates the names
    without importing services); each is built by name, none by an if/elif chain."""
    from common.config import ESTIMATOR_METHODS
    from services.estimator.methods import METHODS, NormalMethod

    assert set(METHODS) == set(ESTIMATOR_METHODS)
    for name, cls in METHODS.items():
        assert issubclass(cls, NormalMethod) and cls.name == name
        if name not in ("fit", "local"):  # these need the nominal part
            core = EstimatorCore(EstimatorConfig(method=name), PROBE, 1e-3)
            assert type(core.method) is cls


@pytest.mark.parametrize("torque", [False, True])
def test_the_torque_reads_the_force_across_the_probe_past_a_drift_of_the_force_channels(
    torque: bool,
) -> None:
    """Sliding with Coulomb friction while the force channels drifted 0.06 N across the slip
    since the tare (noise 0.1 N; the torque channels 5 mN m, no drift): the force alone
    tilts the normal by atan(0.06 / 2 N) = 1.7 deg; the torque's share of the lateral force,
    weighed by the two measured noises ((0.1)^2 against (0.005 N m / 0.105 m)^2: 0.8),
    takes most of it away."""
    rng = np.random.default_rng(3)
    n_true = np.array([0.0, 0.0, 1.0])
    u = np.array([1.0, 0.0, 0.0])  # the slip
    drift = np.array([0.0, 0.06, 0.0])  # N, across the slip
    core = EstimatorCore(EstimatorConfig(method="friction", torque=torque), PROBE, 1e-3)
    errors = []
    for k in range(3000):
        f = 2.0 * n_true - 0.3 * 2.0 * u
        state = state_with_force(
            k, f, n_true, force_noise=drift + rng.standard_normal(3) * 0.1,
            torque_noise=rng.standard_normal(3) * 0.005,
        )  # fmt: skip
        est = core.update(state, status(k - 1, 0.015 * u, "press" if k < 10 else "trace"))
        if k >= 1500:
            errors.append(angle_between_deg(est.n_hat, n_true))
    err = float(np.mean(errors))
    if torque:
        assert core.lateral is not None
        assert core.lateral.weight == pytest.approx(0.8, abs=0.08)  # measured: 0.77
        assert err < 0.8  # measured: 0.48 deg
    else:
        assert err == pytest.approx(np.degrees(np.arctan(0.03)), abs=0.3)  # measured: 1.7


def test_on_the_simulated_arm_the_torque_keeps_the_normal_where_the_force_channels_drifted() -> (
    None
):
    """Real MuJoCo and Panda, plate_line with a realistic sensor's noise (0.05 N, 2 mN m):
    half a second into the trace the force channels' offset steps 0.1 N across the probe
    (a drift, unknown to all; the torque channels unchanged). With the force channels
    alone the normal leans by it (measured 2.1 deg over the trace's second half); with the
    torque's share (its weight measured 0.86) 0.25 deg."""
    from common.config import load_scenario
    from services.controller.core import ControllerCore
    from services.planner.core import PlannerCore
    from services.robot_sim.core import SimCore

    errors = {}
    for torque in (False, True):
        sets = ["sensor.noise=0.05", "sensor.torque_noise=0.002"]
        sc = load_scenario("plate_line", [*sets, f"estimator.torque={str(torque).lower()}"])
        planner = PlannerCore(sc)
        sc = sc.resolved(planner.path.duration)
        path = planner.path.to_msg()
        sim, core = SimCore(sc), EstimatorCore.from_scenario(sc)
        ctl = ControllerCore.from_path(sc, path)
        status = est = None
        stepped = False
        late: list[float] = []
        while sim.tick < round(sc.run.max_time / sc.run.dt):
            state, truth = sim.state(), sim.truth()
            cmd, new_status = ctl.update(state, est)
            est = core.update(state, status)
            status = new_status
            if status.phase in ("done", "failed"):
                break
            if status.phase == "trace":
                k = state.tick - ctl.trace_tick
                if not stepped and k > 500:
                    sim.sensor._bias = sim.sensor._bias + np.array([0.1, 0, 0, 0, 0, 0])
                    stepped = True
                if k > 4000 and truth.in_contact:
                    late.append(angle_between_deg(truth.normal_w, est.n_hat))
            sim.step_period(cmd.dq)
        assert status.phase == "done" and stepped and len(late) > 500, status.fault
        errors[torque] = float(np.mean(late))
        if torque:
            assert core.lateral is not None and 0.6 < core.lateral.weight < 0.95  # 0.86
    assert errors[False] > 1.4  # measured 2.1 deg: the check sees the drift
    assert errors[True] < 0.75  # measured 0.25 deg


def test_the_local_filter_carries_a_quadratic_deviation_along_any_turning_path() -> None:
    """The local filter's surface deviation is e + g.p + p^T K p / 2 in the tangent plane (K
    symmetric): moved on by tangent steps that turn (a circle, a polyline's corner), its
    predicted height and slope are the quadratic's own at the point reached, whatever the
    order of the steps (a curvature state along the path, k = dg/ds, was right only while
    the path went straight)."""
    from common.config import load_scenario
    from services.estimator.local import I_K, NX

    core = EstimatorCore.from_scenario(load_scenario("plate_real"))
    f = core.method
    e0, g, K = 1e-4, np.array([0.01, -0.02]), np.array([[3.0, -1.5], [-1.5, 0.5]])
    rng = np.random.default_rng(0)
    for order in range(3):
        f.x = np.zeros(NX)
        f.x[0], f.x[1:3], f.x[I_K] = e0, g, [K[0, 0], K[0, 1], K[1, 1]]
        f.P = np.zeros((NX, NX))
        steps = rng.normal(size=(24, 2)) * 5e-4  # m: a wandering path
        if order == 1:
            steps = steps[::-1]
        p = np.zeros(2)
        for d in steps:
            f._delta = d.copy()
            f._predict()
            p += d
            assert f.x[0] == pytest.approx(e0 + g @ p + 0.5 * p @ K @ p, abs=1e-15)
            assert np.allclose(f.x[1:3], g + K @ p, atol=1e-15)
        assert np.array_equal(f.x[I_K], [K[0, 0], K[0, 1], K[1, 1]])


def test_the_curvature_prior_is_the_same_along_every_direction() -> None:
    """The tangent basis's orientation is arbitrary, so the curvature's prior and walk must
    not depend on it: with the off-diagonal entry at half the diagonals' variance, the
    curvature along any direction u, u^T K u, has the prior's own variance (the former
    equal shares gave up to 1.5 x along the diagonals, and the minute-long drifting
    dome_real measured 0.431 deg against 0.416 re-tared every 10 s)."""
    from services.estimator.local import K_SHARE

    P = np.diag(K_SHARE)  # per unit of the prior's variance
    for angle in np.linspace(0.0, np.pi, 13):
        u0, u1 = np.cos(angle), np.sin(angle)
        a = np.array([u0 * u0, 2.0 * u0 * u1, u1 * u1])  # u^T K u = a . [K00, K01, K11]
        assert a @ P @ a == pytest.approx(1.0, abs=1e-12)
