"""Scenario files: TOML loaded into frozen, validated config dataclasses.

The top-level keys ``name, mode, seed`` and the sections ``[workpiece] [path] [task] [sensor]``
are the public contract (see README). The other sections (``[probe] [robot] [controller]
[estimator] [run]``) are forcetrace's own tuning knobs; every key has a default.

Validation happens in ``__post_init__``; an unknown key, a wrong type or an out-of-range value
raises :class:`ConfigError` naming the dotted key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError
from common.surfaces import REGISTRY, make_shape
from common.validate import (
    PartParams,
    Vec2,
    Vec3,
    _check,
    _choice,
    _in_range,
    _non_negative,
    _positive,
)

log = logging.getLogger(__name__)

PATH_KINDS = ("line", "polyline", "sine", "raster", "csv")
MODES = ("lockstep", "realtime")
ESTIMATOR_METHODS = ("model", "fit", "friction", "tangent", "raw")
NORMAL_SOURCES = ("estimate", "nominal", "fixed")


# The Panda's joint position limits [rad] (example-robot-data URDF; checked against the
# Pinocchio model in tests/test_config.py), so robot.q0 is refused when the scenario loads.
PANDA_Q_MIN = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
PANDA_Q_MAX = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)


def _check_joint_limits(q0: tuple[float, ...]) -> None:
    for i, (v, lo, hi) in enumerate(zip(q0, PANDA_Q_MIN, PANDA_Q_MAX)):
        _check(
            f"robot.q0[{i}]",
            lo + 0.01 <= v <= hi - 0.01,
            f"must lie 0.01 rad inside the joint limits [{lo}, {hi}], got {v!r}",
        )


PART_KEYS = ("kind", "position", "rpy", "friction")  # the keys every kind has


def part_params_class(kind: str, prefix: str = "workpiece.") -> type[PartParams]:
    """The ``Params`` class of the registered kind ``kind`` (ConfigError naming the kind)."""
    try:
        return REGISTRY[kind].Params
    except KeyError:
        raise ConfigError(
            prefix + "kind", f"unknown kind {kind!r}; known: {', '.join(REGISTRY)}"
        ) from None


@dataclass(frozen=True)
class WorkpieceConfig:
    """The workpiece: its kind, pose in the robot base frame, Coulomb friction, and the kind's
    own keys (``params``, the kind's :class:`PartParams`; None: its defaults).

    In TOML all are keys of one ``[workpiece]`` table; :meth:`make` and :meth:`replace` take
    them the same way, flat (``WorkpieceConfig.make(kind="sine", amplitude=0.004)``).
    """

    kind: str = "dome"
    position: Vec3 = (0.55, 0.0, 0.10)  # m, origin of the workpiece frame in the base frame
    rpy: Vec3 = (0.0, 0.0, 0.0)  # rad
    friction: float = 0.3
    params: PartParams | None = None

    def __post_init__(self) -> None:
        cls = part_params_class(self.kind)
        _in_range("workpiece.friction", self.friction, 0.0, 2.0)
        for i, v in enumerate(self.rpy):
            _in_range(f"workpiece.rpy[{i}]", v, -math.pi, math.pi)
        if self.params is None:
            object.__setattr__(self, "params", cls())
        elif type(self.params) is not cls:
            raise ConfigError(
                "workpiece.kind",
                f"kind {self.kind!r} takes {cls.__name__}, got {type(self.params).__name__}",
            )

    @classmethod
    def make(cls, prefix: str = "workpiece.", **flat: Any) -> WorkpieceConfig:
        """From flat keys as in the ``[workpiece]`` table (TOML values: lists for vectors);
        a key the kind does not have is refused, naming it and the kind's keys."""
        kind = flat.get("kind", "dome")
        if not isinstance(kind, str):
            raise ConfigError(prefix + "kind", f"must be a string, got {kind!r}")
        pcls = part_params_class(kind, prefix)
        own = pcls.keys()
        bad = sorted(k for k in flat if k not in PART_KEYS and k not in own)
        if bad:
            mine = ", ".join(own) or "none"
            raise ConfigError(
                prefix + bad[0],
                f"not a key of kind {kind!r} (its own keys: {mine}; every kind's: "
                f"{', '.join(PART_KEYS)})",
            )
        hints = typing.get_type_hints(cls)
        phints = typing.get_type_hints(pcls)
        common = {k: _convert(prefix + k, v, hints[k]) for k, v in flat.items() if k in PART_KEYS}
        params = {k: _convert(prefix + k, v, phints[k]) for k, v in flat.items() if k in own}
        try:
            return cls(**common, params=pcls(**params))
        except ConfigError as exc:
            if prefix == "workpiece.":
                raise
            raise ConfigError(exc.key.replace("workpiece.", prefix, 1), exc.detail) from None

    def flat(self) -> dict[str, Any]:
        """Every key as in the ``[workpiece]`` table (the inverse of :meth:`make`)."""
        out: dict[str, Any] = {k: getattr(self, k) for k in PART_KEYS}
        assert self.params is not None
        out.update({k: getattr(self.params, k) for k in self.params.keys()})
        return out

    def replace(self, prefix: str = "workpiece.", **flat: Any) -> WorkpieceConfig:
        """This part with the given flat keys replaced; another ``kind`` keeps the keys it
        shares with this one (e.g. a plane's ``size`` for a sine) and the rest default."""
        data = self.flat()
        kind = flat.get("kind", self.kind)
        if kind != self.kind:
            keep = set(PART_KEYS) | set(part_params_class(kind, prefix).keys())
            data = {k: v for k, v in data.items() if k in keep}
        data.update(flat)
        return WorkpieceConfig.make(prefix, **data)


@dataclass(frozen=True)
class WorldConfig:
    """The part as it really is (robot_sim only): any ``[workpiece]`` key, overriding it.

    Absent keys equal the nominal ones (``overrides``: the ``[world]`` table as given, checked
    when merged: a key neither every kind's nor the merged kind's is refused naming
    ``world.<key>``). The planner and the controller never see this; the simulator builds
    its contact geometry and the ground truth from the merged part.
    """

    overrides: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def make(cls, **keys: Any) -> WorldConfig:
        def frozen(v: Any) -> Any:
            return tuple(frozen(x) for x in v) if isinstance(v, list | tuple) else v

        return cls(tuple((k, frozen(v)) for k, v in keys.items()))

    def get(self, key: str, default: Any = None) -> Any:
        return dict(self.overrides).get(key, default)

    def apply(self, nominal: WorkpieceConfig) -> WorkpieceConfig:
        """The simulated part: the nominal one with these keys replaced (errors: ``world.X``)."""
        if not self.overrides:
            return nominal
        return nominal.replace("world.", **dict(self.overrides))


@dataclass(frozen=True)
class PathConfig:
    """The path in the workpiece frame's xy, projected onto the surface along -z."""

    kind: str = "line"
    start: Vec2 = (-0.06, 0.0)
    end: Vec2 = (0.06, 0.0)
    points: tuple[Vec2, ...] = ()
    amplitude: float = 0.01  # m, sine path: lateral amplitude
    wavelength: float = 0.06  # m, sine path
    file: str = ""  # csv path: x,y,z points on the surface, robot base frame
    # raster (coverage) path: zig-zag lines over a rectangle of the part frame's xy, ``spacing``
    # apart, along ``direction`` (rad; 0: lines along x), with turns rounded to spacing / 2
    region: tuple[Vec2, Vec2] = ((-0.03, -0.02), (0.03, 0.02))
    spacing: float = 0.01  # m
    direction: float = 0.0  # rad
    speed: float = 0.015  # m/s along the path
    accel: float = 0.1  # m/s^2, bound on the along-path acceleration at both ends
    # rad/s^2, bound on the probe's angular acceleration where it turns with the normal
    # (the wrist swinging the probe around crests and inflections; 0: no bound). Measured
    # (sine_surface asked for 100 mm/s, 4 ms contact): force error RMS 0.34 N unbounded,
    # 0.095 N at 2, 0.053 N at 1 (trace 2.4 / 3.5 / 4.6 s); 0.093 N at 2 with 6 ms
    turn_accel: float = 2.0
    resolution: float = 0.0002  # m, arc-length spacing of the resampled path

    def __post_init__(self) -> None:
        _choice("path.kind", self.kind, PATH_KINDS)
        _in_range("path.speed", self.speed, 1e-4, 0.2)
        _in_range("path.accel", self.accel, 1e-3, 10.0)
        _in_range("path.turn_accel", self.turn_accel, 0.0, 1000.0)
        _in_range("path.resolution", self.resolution, 1e-5, 0.005)
        _positive("path.amplitude", self.amplitude)
        _positive("path.wavelength", self.wavelength)
        if self.kind == "polyline":
            _check("path.points", len(self.points) >= 2, "polyline needs at least 2 points")
        if self.kind == "csv":
            _check("path.file", bool(self.file), "csv path needs path.file")
        if self.kind == "raster":
            _in_range("path.spacing", self.spacing, 5e-4, 0.5)
            _in_range("path.direction", self.direction, -2 * math.pi, 2 * math.pi)
            (x0, y0), (x1, y1) = self.region
            _check("path.region", x1 > x0 and y1 > y0,
                   f"[[x0, y0], [x1, y1]] with x1 > x0 and y1 > y0, got {self.region}")  # fmt: skip


@dataclass(frozen=True)
class TaskConfig:
    force: float = 2.0  # N, desired normal force pressing into the surface
    # The normal the controller uses in the trace: "estimate" (online, default), "nominal"
    # (the nominal part's normal at the desired point: the CAD baseline), "fixed" (the first
    # path point's nominal normal held: the paper's baseline).
    normal_source: str = "estimate"
    normal_update: bool = True  # alias kept from earlier files: false means "fixed"

    def __post_init__(self) -> None:
        _in_range("task.force", self.force, 0.1, 50.0)
        _choice("task.normal_source", self.normal_source, NORMAL_SOURCES)
        if not self.normal_update:
            _check(
                "task.normal_update",
                self.normal_source in ("estimate", "fixed"),
                f"false means normal_source = 'fixed'; it contradicts normal_source = "
                f"{self.normal_source!r}",
            )
            object.__setattr__(self, "normal_source", "fixed")
        elif self.normal_source == "fixed":
            object.__setattr__(self, "normal_update", False)


@dataclass(frozen=True)
class SensorConfig:
    """The F/T sensor as robot_sim simulates it (seeded by ``seed``); unknown to the others."""

    noise: float = 0.03  # N, std of white noise on each force axis
    torque_noise: float = 0.001  # N m, std on each torque axis
    # N, N m, sensor frame: constant offset, unknown to the estimator and controller (tared)
    bias: tuple[float, float, float, float, float, float] = (0.0,) * 6
    drift: float = 0.0  # N/sqrt(s), random walk on each force axis (torques: x DRIFT_LEVER)
    rate: float = 1000.0  # Hz, sample rate; between samples the last sample is held

    def __post_init__(self) -> None:
        _in_range("sensor.noise", self.noise, 0.0, 5.0)
        _in_range("sensor.torque_noise", self.torque_noise, 0.0, 1.0)
        for i, v in enumerate(self.bias):
            _in_range(f"sensor.bias[{i}]", v, -50.0, 50.0)
        _in_range("sensor.drift", self.drift, 0.0, 1.0)
        _in_range("sensor.rate", self.rate, 10.0, 100000.0)


@dataclass(frozen=True)
class ProbeConfig:
    """Probe: F/T sensor on the flange, a rigid shaft, and a compliant ball tip on its axis."""

    radius: float = 0.005  # m, ball tip radius
    length: float = 0.10  # m, sensor face to nominal ball centre
    sensor_offset: float = 0.015  # m, flange to sensor measuring frame
    mass: float = 0.15  # kg, probe shaft (below the sensor)
    # kg: the moving mass of the compliant tip, here the ball itself (a 10 mm steel ball:
    # 4.1 g). 10 g chattered (one-tick contact drops every ~20 ms) at mu >= 0.5 above
    # ~20 mm/s, and at 50 mm/s on the dome (README "Simulation").
    ball_mass: float = 0.0041
    stiffness: float = 2000.0  # N/m, tip compliance along the probe axis
    damping: float = 9.0  # N s/m

    def __post_init__(self) -> None:
        _in_range("probe.radius", self.radius, 0.001, 0.03)
        _in_range("probe.length", self.length, 0.02, 0.3)
        _in_range("probe.sensor_offset", self.sensor_offset, 0.0, 0.1)
        _in_range("probe.mass", self.mass, 0.01, 2.0)
        _in_range("probe.ball_mass", self.ball_mass, 0.001, 0.5)
        _in_range("probe.stiffness", self.stiffness, 100.0, 1e6)
        _in_range("probe.damping", self.damping, 0.0, 1e4)


@dataclass(frozen=True)
class RobotConfig:
    name: str = "panda"
    # rad; default: probe tip 5 cm above the default workpiece origin, pointing down
    q0: tuple[float, ...] = (0.0, 0.2362, 0.0, -2.2163, 0.0, 2.4525, 0.785)
    command_timeout: float = 0.015  # s, a command older than this is replaced by zero velocity
    servo_kp: float = 3000.0  # N m/rad, joint servo tracking the integrated velocity command
    servo_kd: float = 120.0  # N m s/rad
    armature: float = 0.1  # kg m^2, reflected rotor inertia per joint
    delay: float = 0.0  # s, a command takes effect this long after it was sent
    packet_loss: float = 0.0  # fraction of commands lost (the robot holds the last one)
    # real time: this many consecutive ticks whose command came late or not at all stop the
    # arm and end the run (the FCI stops on a burst; a late command is not applied in time,
    # the previous one is held meanwhile, as the Franka controller extrapolates)
    max_late: int = 500
    # s: a stale-command hold (no command at all) longer than this ends the run, exit 1,
    # naming it (the launcher adds whose heartbeat stopped); the arm is stopped meanwhile
    max_hold: float = 1.0
    # actuator-boundary limits, the robot's own (defence in depth behind the controller's):
    # the contact force from the F/T reading minus the tool's weight [N] (0: auto, above the
    # controller's own limit: max(3 task.force, task.force + 5) + 3 N), never above
    # ``force_cap``; and a workspace box: the nominal part's box and the start pose, grown by
    # ``workspace_margin`` [m]. Exceeded: zero velocity, a short retract, the run ends (exit 1).
    max_force: float = 0.0
    force_cap: float = 50.0
    workspace_margin: float = 0.1

    def __post_init__(self) -> None:
        _check(
            "robot.name",
            self.name.replace("_", "").replace("-", "").isalnum(),
            f"must be letters, digits, '-' or '_', got {self.name!r}",
        )
        _check("robot.q0", len(self.q0) == 7, f"must have 7 joint angles, got {len(self.q0)}")
        _in_range("robot.command_timeout", self.command_timeout, 0.002, 1.0)
        _positive("robot.servo_kp", self.servo_kp)
        _positive("robot.servo_kd", self.servo_kd)
        _non_negative("robot.armature", self.armature)
        _in_range("robot.delay", self.delay, 0.0, 0.1)
        _in_range("robot.packet_loss", self.packet_loss, 0.0, 0.5)
        _in_range("robot.max_hold", self.max_hold, 0.05, 3600.0)
        _in_range("robot.max_force", self.max_force, 0.0, 1000.0)
        _in_range("robot.force_cap", self.force_cap, 0.5, 1000.0)
        _in_range("robot.workspace_margin", self.workspace_margin, 0.02, 2.0)
        _check("robot.max_force", self.max_force <= self.force_cap,
               f"must be <= robot.force_cap ({self.force_cap}), got {self.max_force}")  # fmt: skip
        _check("robot.max_late", type(self.max_late) is int and 1 <= self.max_late <= 100_000,
               f"must be an integer in [1, 100000], got {self.max_late!r}")  # fmt: skip
        _check_joint_limits(self.q0)

    def force_limit(self, task_force: float) -> float:
        """The robot's own contact force limit [N] for a task pressing ``task_force``:
        ``max_force``, or (0: auto) above the controller's own limit, max(3 f, f + 5) + 3 N;
        never above ``force_cap``."""
        auto = max(3.0 * task_force, task_force + 5.0) + 3.0
        return min(self.max_force or auto, self.force_cap)


# The first contact (seek -> press) peaks at up to this multiple of task.force (measured on
# plate_line: 1.17 at 3 N, 1.19 at 10 N, 1.38 at 20 N, 1.37 at 30 N, 1.30 at 38 N): a force
# whose peak would reach the robot's limit is refused before the run, not failed at contact.
CONTACT_PEAK = 1.4
AUTO_MAX_TIME_BASE = 60.0  # s: run.max_time = 0 gives this plus the trace's own limit


@dataclass(frozen=True)
class ControllerConfig:
    """Gains of the hybrid force-motion controller (eqs. 1-27, 39-49) and the phase logic."""

    # the estimate is of tick k-1 (the estimator runs beside the controller): extrapolate the
    # normal one tick along its rate (benchmarks/bench_loop.py measures both)
    predict_estimate: bool = True
    # s: in contact, an estimate older than this (the estimator stalled or died) is a fault:
    # the probe retracts and the run ends, naming it (real time; lockstep waits instead)
    estimate_timeout: float = 0.05
    # s: in the trace, an estimate older than this holds the motion along the path (the
    # trajectory clock and the integrators stop, the force loop goes on along the last
    # normal) until estimates come again; a stalled estimator stops the probe in place
    estimate_hold: float = 0.01
    k_ee: float = 30.0  # 1/s, position feedback inside v_des (approach and trace)
    k_i: float = 60.0  # 1/s^2, integral precision term on the motion-projected error
    k_adm: float = 0.01  # (m/s)/N, admittance gain
    k_f: float = 10.0  # 1/s, feedback to the admittance reference (force directions)
    # probe alignment: "task" (the two tilts as a task below the contact point's, with the
    # nominal normal's rate fed forward) | "nullspace" (the paper's gradient, eq. 49)
    alignment: str = "task"
    k_align: float = 1.0  # 1/s, "task": gain on the tilt error (3 and 10 measured worse)
    # rad/s^2, bound on the change of the fed-forward turn rate (a curvature step of the part,
    # e.g. where a fillet meets a flat, asks for a step of the wrist's velocity otherwise)
    align_accel: float = 50.0
    # m, the fed-forward turn rate is the nominal normal's over the time the path's top speed
    # takes for this length, centred on the setpoint (0: the last tick's change)
    align_window: float = 0.005
    alpha: float = 1.0  # null-space alignment gain (eq. 39) in contact
    alpha_free: float = 10.0  # the same before contact (approach), where slip cannot occur
    k_posture: float = 0.5  # 1/s, null-space pull toward q0 (secondary to alignment)
    damping: float = 1e-3  # damped least squares for J^+
    # m, d of eqs. (5)-(8): stand-off before contact seeking; larger than the part's
    # expected pose error, so the sensor is tared in the air
    approach_offset: float = 0.01
    approach_speed: float = 0.1  # m/s, peak tip speed of the approach; cap of the retract
    approach_tolerance: float = 0.0002  # m
    seek_speed: float = 0.01  # m/s, cap on the normal speed while seeking contact
    contact_force: float = 0.5  # N, contact declared above this normal force
    settle_time: float = 0.3  # s, press before tracing starts
    settle_tau: float = 0.05  # s, low-pass on the normal force for the settle test
    settle_tolerance: float = 0.1  # fraction of task.force the filtered force must stay within
    # N: a contact force beyond this ends the run (retract along the force, exit 1); 0 means
    # max(3 x task.force, task.force + 5 N)
    max_force: float = 0.0
    tare: bool = True  # measure the sensor offset at the stand-off point (probe in the air)
    tare_time: float = 0.3  # s held still at the stand-off point: half settling, half averaging
    # N: the averaging goes on past tare_time until the force offset's standard error is
    # below this (a noisy sensor: 0.15 N at 250 Hz needs ~0.9 s), up to tare_time_max [s]
    tare_tolerance: float = 0.01
    tare_time_max: float = 2.0
    seek_distance: float = 0.03  # m beyond the stand-off point searched before giving up
    approach_time_max: float = 30.0  # s
    press_time_max: float = 5.0  # s for the filtered force to settle
    retract_time_max: float = 5.0  # s
    trace_time_margin: float = 2.0  # s beyond the planned trace duration (x 1.2)
    retract_distance: float = 0.02  # m
    compensate_deflection: bool = True  # use the probe's calibrated stiffness
    task_point: str = "contact"  # in contact: "contact" (no slip on alignment) | "ball"
    # the force loop reads the surface's force less the tool's inertial force m a too
    # (common/tool.py), as the estimator does
    inertia: bool = True

    def __post_init__(self) -> None:
        for name in ("k_ee", "k_adm", "approach_speed", "seek_speed", "contact_force"):
            _positive(f"controller.{name}", getattr(self, name))
        for name in ("k_i", "k_f", "alpha", "alpha_free", "k_posture", "damping", "settle_time"):
            _non_negative(f"controller.{name}", getattr(self, name))
        _in_range("controller.k_adm", self.k_adm, 1e-5, 0.1)
        _in_range("controller.estimate_timeout", self.estimate_timeout, 0.005, 10.0)
        _in_range("controller.estimate_hold", self.estimate_hold, 0.002, self.estimate_timeout)
        _in_range("controller.approach_offset", self.approach_offset, 0.0, 0.05)
        _in_range("controller.approach_tolerance", self.approach_tolerance, 1e-5, 0.01)
        _in_range("controller.retract_distance", self.retract_distance, 0.0, 0.2)
        _choice("controller.task_point", self.task_point, ("contact", "ball"))
        _choice("controller.alignment", self.alignment, ("task", "nullspace"))
        _in_range("controller.k_align", self.k_align, 0.0, 200.0)
        _in_range("controller.align_accel", self.align_accel, 0.01, 1000.0)
        _in_range("controller.align_window", self.align_window, 0.0, 0.5)
        _in_range("controller.settle_tau", self.settle_tau, 0.0, 1.0)
        _in_range("controller.max_force", self.max_force, 0.0, 200.0)
        _in_range("controller.settle_tolerance", self.settle_tolerance, 0.01, 0.5)
        _in_range("controller.tare_time", self.tare_time, 0.01, 5.0)
        _in_range("controller.tare_tolerance", self.tare_tolerance, 1e-4, 1.0)
        _in_range("controller.tare_time_max", self.tare_time_max, 0.01, 30.0)
        _in_range("controller.seek_distance", self.seek_distance, 0.001, 0.2)
        for name in ("approach_time_max", "press_time_max", "retract_time_max"):
            _in_range(f"controller.{name}", getattr(self, name), 0.1, 600.0)
        _in_range("controller.trace_time_margin", self.trace_time_margin, 0.0, 600.0)


@dataclass(frozen=True)
class EstimatorConfig:
    """Algorithm 1 and the safety gates where the paper is silent (see README)."""

    # "fit": the nominal part moved by a rigid motion fitted to the traced contact points and
    # Algorithm 1's normals (README) | "model": Algorithm 1's normal as a deviation from the
    # nominal normal at the desired point, low-passed over residual_tau | "friction":
    # Algorithm 1 | "tangent": the force less its component along the measured slip (no mu)
    # | "raw": f_s / ||f_s||
    method: str = "fit"
    residual_tau: float = 0.3  # s, "model": low-pass of the deviation from the nominal normal
    fit_memory: float = 3.0  # s, "fit": memory of the part's pose-error fit
    fit_position_sigma: float = 5e-5  # m, "fit": noise of one contact point's height
    # rad, "fit": noise of one force-based normal; wider than the white noise, since a
    # normal error is mostly systematic over a trace (a mu estimate a little off, a sensor
    # bias left): 0.05 let it steer the tangential shift where the part is nearly flat
    fit_normal_sigma: float = 0.1
    window: int = 500  # m, number of past mu_k in the moving average
    weights: str = "uniform"  # "uniform" | "linear" (newest weighs most)
    v_eps: float = 0.002  # m/s, velocity threshold of Algorithm 1
    mu0: float = 0.0  # initial mu estimate filling the window
    mu_max: float = 1.5  # mu_k clipped to [0, mu_max]
    f_min: float = 0.5  # N, no update below this contact force
    max_step_deg: float = 20.0  # deg, a raw normal further than this from the estimate is dropped
    filter_tau: float = 0.04  # s, first-order low-pass on the normal direction
    filter: str = "single"  # "single" (first order) | "double" (no lag on a steady turn)
    warmup: float = 0.2  # s of moving mu samples before the normal is first updated
    # v_hat: "contact" (commanded slip of the contact point) | "v_des" | "measured"
    velocity: str = "measured"
    # remove the tool's inertial force m a (its centre of mass's acceleration from the joint
    # angles' kinematics) from the reading, not only its weight
    inertia: bool = True

    def __post_init__(self) -> None:
        _choice("estimator.method", self.method, ESTIMATOR_METHODS)
        _in_range("estimator.window", self.window, 1, 100000)
        _choice("estimator.weights", self.weights, ("uniform", "linear"))
        _non_negative("estimator.v_eps", self.v_eps)
        _in_range("estimator.mu0", self.mu0, 0.0, 2.0)
        _in_range("estimator.mu_max", self.mu_max, 0.0, 5.0)
        _non_negative("estimator.f_min", self.f_min)
        _in_range("estimator.max_step_deg", self.max_step_deg, 0.1, 90.0)
        _in_range("estimator.filter_tau", self.filter_tau, 0.0, 1.0)
        _in_range("estimator.warmup", self.warmup, 0.0, 10.0)
        _in_range("estimator.residual_tau", self.residual_tau, 0.0, 10.0)
        _in_range("estimator.fit_memory", self.fit_memory, 0.0, 600.0)
        _in_range("estimator.fit_position_sigma", self.fit_position_sigma, 1e-7, 0.01)
        _in_range("estimator.fit_normal_sigma", self.fit_normal_sigma, 1e-4, 1.0)
        _choice("estimator.filter", self.filter, ("double", "single"))
        _choice("estimator.velocity", self.velocity, ("contact", "v_des", "measured"))


@dataclass(frozen=True)
class RunConfig:
    dt: float = 0.001  # s, control and simulation period
    # s of simulated time before the run is cut; 0 (the default): 60 s for the approach, tare,
    # seek, press and retract plus the trace's own limit (1.2 x its planned duration +
    # controller.trace_time_margin), so a long path is never cut by a fixed default
    max_time: float = 0.0
    lockstep_timeout: float = 10.0  # s of wall time a lockstep peer may stay silent
    # s the per-tick chain's receivers in lockstep (the controller's state input, robot_sim's
    # command input) poll (yielding the CPU) before they block; 0: block at once. A
    # blocked thread's wake-up costs ~0.1-0.2 ms a hop here; against blocking at once, 1 ms
    # measured +4-23 % lockstep speed on dome_arc and 2 ms another +10-14 %
    # (benchmarks/bench_loop.py --transport); the estimator never polls.
    spin_wait: float = 0.002

    def __post_init__(self) -> None:
        _in_range("run.dt", self.dt, 1e-4, 0.01)
        _check("run.max_time", self.max_time == 0.0 or 0.001 <= self.max_time <= 86400.0,
               f"must be 0 (auto) or in [0.001, 86400.0] s, got {self.max_time}")  # fmt: skip
        _in_range("run.lockstep_timeout", self.lockstep_timeout, 0.1, 600.0)
        _in_range("run.spin_wait", self.spin_wait, 0.0, 0.1)


@dataclass(frozen=True)
class Scenario:
    name: str = "dome_arc"
    mode: str = "lockstep"
    seed: int = 0
    workpiece: WorkpieceConfig = field(default_factory=WorkpieceConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    path: PathConfig = field(default_factory=PathConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    run: RunConfig = field(default_factory=RunConfig)
    base_dir: str = field(default=".", metadata={"internal": True})  # for relative csv files

    def __post_init__(self) -> None:
        _check("name", bool(self.name), "must not be empty")
        _choice("mode", self.mode, MODES)
        _in_range("seed", self.seed, 0, 2**32 - 1)
        self.world.apply(self.workpiece)  # a bad merged part is refused when loading
        f = self.task.force
        limit = self.robot.force_limit(f)
        _check(
            "task.force", CONTACT_PEAK * f <= limit,
            f"{f:g} N leaves too little margin below the robot's force limit {limit:g} N "
            f"(robot.max_force, robot.force_cap): the first contact peaks at up to "
            f"{CONTACT_PEAK:g} x task.force; at most {limit / CONTACT_PEAK:.1f} N, or raise "
            "robot.force_cap (and robot.max_force if set)",
        )  # fmt: skip

    @property
    def world_workpiece(self) -> WorkpieceConfig:
        """The part robot_sim simulates: ``[workpiece]`` with ``[world]``'s keys replaced."""
        return self.world.apply(self.workpiece)

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)

    def resolved(self, trace_s: float) -> Scenario:
        """This scenario with ``run.max_time`` = 0 (auto) resolved for a trace planned to take
        ``trace_s`` (see RunConfig.max_time); a value the user set is kept."""
        if self.run.max_time > 0.0:
            return self
        auto = AUTO_MAX_TIME_BASE + 1.2 * trace_s + self.controller.trace_time_margin
        return dataclasses.replace(self, run=dataclasses.replace(self.run, max_time=round(auto, 3)))


# --------------------------------------------------------------------------------------------
# Generic, strict dict -> dataclass conversion


def _convert(key: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, f"must be a table, got {type(value).__name__}")
        if tp is WorkpieceConfig:  # one flat table: the common keys and the kind's own
            return WorkpieceConfig.make(key + ".", **value)
        if tp is WorldConfig:  # checked against the merged kind by Scenario
            return WorldConfig.make(**value)
        return _build(tp, value, key + ".")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(key, f"must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, f"must have {len(args)} elements, got {len(value)}")
        return tuple(_convert(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:  # Optional[T]: None is "absent"
            return _convert(key, value, args[0])
        raise ConfigError(key, "union types are not supported")  # pragma: no cover
    raise ConfigError(key, f"unsupported type {tp!r}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        allowed = ", ".join(sorted(fields))
        raise ConfigError(prefix + unknown[0], f"unknown key; allowed here: {allowed}")
    kwargs = {name: _convert(prefix + name, value, hints[name]) for name, value in data.items()}
    return cls(**kwargs)


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word is a string


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides (TOML values) to a raw scenario dict, in place."""
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(item, "an override must look like section.key=value")
        parts = key.split(".")
        node = data
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(key, f"{part!r} is not a table")
        node[parts[-1]] = _parse_value(text.strip())
    return data


def builtin_scenarios() -> dict[str, Path]:
    """Names of the built-in scenarios and their files."""
    root = resources.files("common") / "scenarios"
    return {p.name[:-5]: Path(str(p)) for p in root.iterdir() if p.name.endswith(".toml")}


def resolve_scenario_path(name_or_file: str) -> Path:
    path = Path(name_or_file)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError("scenario", f"no such file: {name_or_file}")
        return path
    builtins = builtin_scenarios()
    if name_or_file not in builtins:
        names = ", ".join(sorted(builtins))
        raise ConfigError("scenario", f"unknown scenario {name_or_file!r}; built-in: {names}")
    return builtins[name_or_file]


def scenario_from_dict(data: dict[str, Any], base_dir: str = ".") -> Scenario:
    scenario = _build(Scenario, data)
    return dataclasses.replace(scenario, base_dir=base_dir)


def load_scenario(name_or_file: str, overrides: list[str] | None = None) -> Scenario:
    """Load a scenario by file path or built-in name, with ``--set`` style overrides."""
    path = resolve_scenario_path(name_or_file)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from exc
    apply_overrides(data, overrides or [])
    _drop_other_kinds_keys(data, overrides or [])
    scenario = scenario_from_dict(data, base_dir=str(path.parent.resolve()))
    if scenario.path.kind == "csv" and not Path(scenario.path.file).is_absolute():
        absolute = str((path.parent / scenario.path.file).resolve())
        scenario = scenario.replace(path=dataclasses.replace(scenario.path, file=absolute))
    wp_file = getattr(scenario.workpiece.params, "file", "")
    if wp_file and not Path(wp_file).is_absolute():
        absolute = str((path.parent / wp_file).resolve())
        scenario = scenario.replace(workpiece=scenario.workpiece.replace(file=absolute))
    world_file = scenario.world.get("file")
    if isinstance(world_file, str) and world_file and not Path(world_file).is_absolute():
        absolute = str((path.parent / world_file).resolve())
        keys = {**dict(scenario.world.overrides), "file": absolute}
        scenario = scenario.replace(world=WorldConfig.make(**keys))
    check_parts(scenario)
    return scenario


def _drop_other_kinds_keys(data: dict[str, Any], overrides: list[str]) -> None:
    """A ``--set workpiece.kind=...`` (or ``world.kind``) turns the file's part into another
    kind: the file's keys the new kind does not have are dropped (logged), so a dome
    scenario can be run on a mesh; a key set by an override itself is still checked."""
    given = {o.partition("=")[0].strip() for o in overrides}
    for section in ("workpiece", "world"):
        table = data.get(section)
        if f"{section}.kind" not in given or not isinstance(table, dict):
            continue
        try:
            own = set(part_params_class(str(table["kind"]), section + ".").keys())
        except ConfigError:
            continue  # refused when the table is built, naming the kind
        for key in [k for k in table if k not in PART_KEYS and k not in own]:
            if f"{section}.{key}" not in given:
                log.info("%s.%s dropped: kind %r has no such key", section, key, table["kind"])
                del table[key]


def check_parts(scenario: Scenario) -> None:
    """Refuse, before anything starts, a part its kind cannot build (a mesh file missing,
    unreadable or without an upward face)."""
    for key, part in (("workpiece", scenario.workpiece), ("world", scenario.world_workpiece)):
        try:
            make_shape(part)
        except ConfigError as exc:
            raise ConfigError(exc.key.replace("workpiece.", key + ".", 1), exc.detail) from None


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """Every key with its resolved value (the inverse of :func:`scenario_from_dict`)."""

    def conv(obj: Any) -> Any:
        if isinstance(obj, WorkpieceConfig):
            return {k: conv(v) for k, v in obj.flat().items()}
        if isinstance(obj, WorldConfig):
            return {k: conv(v) for k, v in obj.overrides}
        if dataclasses.is_dataclass(obj):
            return {
                f.name: conv(getattr(obj, f.name))
                for f in dataclasses.fields(obj)
                if not f.metadata.get("internal") and getattr(obj, f.name) is not None
            }
        if isinstance(obj, tuple):
            return [conv(v) for v in obj]
        return obj

    return conv(scenario)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):  # numpy's repr is "np.float64(...)"
        return repr(float(value))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(value)  # pragma: no cover


def scenario_to_toml(scenario: Scenario) -> str:
    data = scenario_to_dict(scenario)
    lines: list[str] = []
    tables = []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for name, table in tables:
        lines.append("")
        lines.append(f"[{name}]")
        for key, value in table.items():
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"
