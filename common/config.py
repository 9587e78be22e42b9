"""Scenario files: TOML loaded into frozen, validated config dataclasses.

The top-level keys ``name, mode, seed`` and the sections ``[workpiece] [path] [task] [sensor]``
are the public contract (docs/scenarios.md). The other sections (``[probe] [robot] [controller]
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
    check_keys,
    setting,
)

log = logging.getLogger(__name__)

PATH_KINDS = ("line", "polyline", "sine", "raster", "csv")
MODES = ("lockstep", "realtime")
ESTIMATOR_METHODS = ("model", "fit", "local", "friction", "tangent", "raw")
NORMAL_SOURCES = ("estimate", "nominal", "fixed")


# The Panda's joint position limits [rad] (example-robot-data URDF; checked against the
# Pinocchio model in tests/test_config.py), so robot.q0 is refused when the scenario loads.
PANDA_Q_MIN = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
PANDA_Q_MAX = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
# the Franka Research 3's joint limits [rad] (its URDF, franka_description)
FR3_Q_MIN = (-2.9007, -1.8361, -2.9007, -3.077, -2.8763, 0.4398, -3.0508)
FR3_Q_MAX = (2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508)
ARM_Q_LIMITS = {"panda": (PANDA_Q_MIN, PANDA_Q_MAX), "fr3": (FR3_Q_MIN, FR3_Q_MAX)}


def _check_joint_limits(q0: tuple[float, ...], arm: str = "panda") -> None:
    q_min, q_max = ARM_Q_LIMITS[arm]
    for i, (v, lo, hi) in enumerate(zip(q0, q_min, q_max)):
        _check(
            f"robot.q0[{i}]",
            lo + 0.01 <= v <= hi - 0.01,
            f"must lie 0.01 rad inside the joint limits [{lo}, {hi}], got {v!r}",
        )


PART_KEYS = ("kind", "position", "rpy", "friction", "bump")  # the keys every kind has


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

    kind: str = setting(
        "dome",
        "",
        "the part's kind (one class each in common/surfaces)",
        allowed="plane \\| sine \\| dome \\| cylinder \\| mesh",
    )
    position: Vec3 = setting(
        (0.55, 0.0, 0.10), "m", "origin of the workpiece frame (the top) in the base frame"
    )
    rpy: Vec3 = setting(
        (0.0, 0.0, 0.0), "rad", "roll, pitch, yaw of the workpiece frame", lo=-math.pi, hi=math.pi
    )
    friction: float = setting(0.3, "", "Coulomb friction coefficient", lo=0.0, hi=2.0)
    bump: tuple[float, float, float, float] = setting(
        (0.0, 0.0, 0.0, 0.0),
        "m",
        "a smooth bump (height > 0) or dent (< 0) on the surface, mostly a [world] key (a "
        "feature the CAD has not): [x, y, height, radius], its centre in the part frame's xy; "
        "height 0: none (common/surfaces/bump.py)",
        allowed="radius > 0 and |height| < radius / 4 when height != 0",
    )
    params: PartParams | None = None

    def __post_init__(self) -> None:
        cls = part_params_class(self.kind)
        check_keys(self, "workpiece.")
        _, _, bump_h, bump_r = self.bump
        if bump_h != 0.0 and not (bump_r > 0.0 and abs(bump_h) < bump_r / 4):
            raise ConfigError(
                "workpiece.bump",
                f"a bump needs radius > 0 and |height| < radius / 4, got height {bump_h} m, "
                f"radius {bump_r} m",
            )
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

    kind: str = setting("line", "", "the path's shape", choices=PATH_KINDS)
    start: Vec2 = setting((-0.06, 0.0), "m", "line, sine: the start in the part frame's xy")
    end: Vec2 = setting((0.06, 0.0), "m", "line, sine: the end in the part frame's xy")
    points: tuple[Vec2, ...] = setting(
        (), "m", "polyline: its corners in the part frame's xy", allowed="at least 2 (polyline)"
    )
    amplitude: float = setting(0.01, "m", "sine path: lateral amplitude", positive=True)
    wavelength: float = setting(0.06, "m", "sine path: wavelength along the line", positive=True)
    file: str = setting(
        "",
        "",
        "csv path: x,y,z points on the surface, robot base frame (relative: to the scenario file)",
        allowed="required (csv)",
    )
    region: tuple[Vec2, Vec2] = setting(
        ((-0.03, -0.02), (0.03, 0.02)),
        "m",
        "raster (coverage): the rectangle [[x0, y0], [x1, y1]] of the part frame's xy",
        allowed="x1 > x0, y1 > y0 (raster)",
    )
    spacing: float = setting(
        0.01,
        "m",
        "raster: distance between lines (turns rounded to spacing / 2)",
        lo=5e-4,
        hi=0.5,
        when=("kind", "raster"),
    )
    direction: float = setting(
        0.0,
        "rad",
        "raster: direction of the lines (0: along x)",
        lo=-2 * math.pi,
        hi=2 * math.pi,
        when=("kind", "raster"),
    )
    speed: float = setting(0.015, "m/s", "speed along the path", lo=1e-4, hi=0.2)
    accel: float = setting(
        0.05,
        "m/s^2",
        "bound on every acceleration along and normal to the path (0.1: the force loop "
        "lags the contact's break-away at the start and every speed change, the generator's "
        "force 3-7 % worse)",
        lo=1e-3,
        hi=10.0,
    )
    turn_accel: float = setting(
        2.0,
        "rad/s^2",
        "bound on the probe's angular acceleration where it turns with the "
        "normal (crests, inflections); 0: no bound",
        lo=0.0,
        hi=1000.0,
    )
    resolution: float = setting(
        0.0002, "m", "arc-length spacing of the resampled path", lo=1e-5, hi=0.005
    )

    def __post_init__(self) -> None:
        check_keys(self, "path.")
        if self.kind == "polyline":
            _check("path.points", len(self.points) >= 2, "polyline needs at least 2 points")
        if self.kind == "csv":
            _check("path.file", bool(self.file), "csv path needs path.file")
        if self.kind == "raster":
            (x0, y0), (x1, y1) = self.region
            _check(
                "path.region",
                x1 > x0 and y1 > y0,
                f"[[x0, y0], [x1, y1]] with x1 > x0 and y1 > y0, got {self.region}",
            )


@dataclass(frozen=True)
class TaskConfig:
    force: float = setting(
        2.0, "N", "desired normal force pressing into the surface", lo=0.1, hi=50.0
    )
    normal_source: str = setting(
        "estimate",
        "",
        "the normal the controller uses in the trace: the online estimate, "
        "the nominal (CAD) part's at the desired point, or the first point's held (the "
        "paper's baseline)",
        choices=NORMAL_SOURCES,
    )
    normal_update: bool = setting(True, "", 'alias: false means normal_source = "fixed"')

    def __post_init__(self) -> None:
        check_keys(self, "task.")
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

    noise: float = setting(0.03, "N", "std of white noise on each force axis", lo=0.0, hi=5.0)
    torque_noise: float = setting(0.001, "N m", "std on each torque axis", lo=0.0, hi=1.0)
    bias: tuple[float, float, float, float, float, float] = setting(
        (0.0,) * 6,
        "N, N m",
        "constant offset in the sensor frame, unknown to the estimator and controller (tared)",
        lo=-50.0,
        hi=50.0,
    )
    drift: float = setting(
        0.0, "N/sqrt(s)", "random walk on each force axis (torques: x 0.05 m)", lo=0.0, hi=1.0
    )
    rate: float = setting(
        1000.0, "Hz", "sample rate; between samples the last one is held", lo=10.0, hi=100000.0
    )
    # a real arm's sensor (services/franka): where its readings come from
    source: str = setting(
        "sim",
        "",
        "the F/T readings: sim (robot_sim's model above), netft (an ATI Net F/T box over "
        "RDT/UDP at sensor.address), robot (the arm's own estimate, O_F_ext_hat_K)",
        allowed="sim, netft, robot",
    )
    address: str = setting("", "", "the Net F/T box: netft://HOST[:PORT] (port 49152 by default)")
    counts_per_force: float = setting(
        1e6, "counts/N", "the box's force scale (its configuration page)", positive=True
    )
    counts_per_torque: float = setting(
        1e6, "counts/(N m)", "the box's torque scale (its configuration page)", positive=True
    )
    mount_rpy: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0),
        "rad",
        "the sensor's measuring frame in the flange-aligned sensor frame (roll, pitch, yaw)",
        lo=-7.0,
        hi=7.0,
    )
    timeout: float = setting(
        2.0,
        "s",
        "a real sensor silent this long (at start or in the run) ends it",
        lo=0.01,
        hi=60.0,
    )

    def __post_init__(self) -> None:
        _check(
            "sensor.source",
            self.source in ("sim", "netft", "robot"),
            f"must be sim, netft or robot, got {self.source!r}",
        )
        check_keys(self, "sensor.")


@dataclass(frozen=True)
class ProbeConfig:
    """Probe: F/T sensor on the flange, a rigid shaft, and a compliant ball tip on its axis."""

    radius: float = setting(0.005, "m", "ball tip radius", lo=0.001, hi=0.03)
    length: float = setting(0.10, "m", "sensor face to nominal ball centre", lo=0.02, hi=0.3)
    sensor_offset: float = setting(0.015, "m", "flange to sensor measuring frame", lo=0.0, hi=0.1)
    mass: float = setting(0.15, "kg", "probe shaft (below the sensor)", lo=0.01, hi=2.0)
    ball_mass: float = setting(
        0.0041,
        "kg",
        "the compliant tip's moving mass, the ball itself (a 10 mm steel ball; "
        "10 g chattered at mu >= 0.5 above ~20 mm/s)",
        lo=0.001,
        hi=0.5,
    )
    stiffness: float = setting(
        2000.0, "N/m", "tip compliance along the probe axis", lo=100.0, hi=1e6
    )
    damping: float = setting(9.0, "N s/m", "tip damping along the probe axis", lo=0.0, hi=1e4)

    def __post_init__(self) -> None:
        check_keys(self, "probe.")


@dataclass(frozen=True)
class RobotConfig:
    name: str = setting(
        "panda",
        "",
        "the robot's name (the Zenoh namespace's last part)",
        allowed="letters, digits, '-' or '_'",
    )
    model: str = setting(
        "panda",
        "",
        "the arm's kinematic model, the same for the robot, controller, planner and IK "
        "(fr3 needs pip install 'forcetrace[franka]')",
        allowed="panda, fr3",
    )
    address: str = setting(
        "", "", "a real arm's FCI address (services/franka: the robot's or franky-sim's IP)"
    )
    dynamics_factor: float = setting(
        1.0,
        "",
        "a real arm: share of its joint velocity, acceleration and jerk limits its motion "
        "generator may use (franky's relative_dynamics_factor)",
        lo=0.01,
        hi=1.0,
    )
    q0: tuple[float, ...] = setting(
        (0.0, 0.2362, 0.0, -2.2163, 0.0, 2.4525, 0.785),
        "rad",
        "start configuration (default: the tip 5 cm above the default part, pointing down)",
        allowed="7 angles, 0.01 rad inside the joint limits",
    )
    command_timeout: float = setting(
        0.015,
        "s",
        "a command older than this is replaced by zero velocity (longer than the control "
        "period: at 50 Hz or below, raise it)",
        lo=0.002,
        hi=1.0,
    )
    servo_kp: float = setting(
        3000.0, "N m/rad", "joint servo tracking the integrated velocity command", positive=True
    )
    servo_kd: float = setting(120.0, "N m s/rad", "joint servo damping", positive=True)
    armature: float = setting(0.1, "kg m^2", "reflected rotor inertia per joint", non_negative=True)
    delay: float = setting(
        0.0, "s", "a command takes effect this long after it was sent", lo=0.0, hi=0.1
    )
    packet_loss: float = setting(
        0.0, "", "fraction of commands lost (the robot holds the last one)", lo=0.0, hi=0.5
    )
    max_late: int = setting(
        500,
        "ticks",
        "real time: this many consecutive ticks whose command came late or not "
        "at all stop the arm and end the run (the previous command is held meanwhile)",
        integer=True,
        lo=1,
        hi=100_000,
    )
    max_hold: float = setting(
        1.0,
        "s",
        "a stale-command hold (no command at all) longer than this ends the run",
        lo=0.05,
        hi=3600.0,
    )
    max_force: float = setting(
        0.0,
        "N",
        "the robot's own contact force limit (0: auto, above the controller's: "
        "max(3 task.force, task.force + 5) + 3), never above force_cap; exceeded: zero "
        "velocity, a short retract, the run ends",
        lo=0.0,
        hi=1000.0,
    )
    force_cap: float = setting(50.0, "N", "ceiling of the robot's force limit", lo=0.5, hi=1000.0)
    workspace_margin: float = setting(
        0.1,
        "m",
        "the workspace box: the nominal part's box, the start pose and the approach's "
        "clearance plane, grown by this",
        lo=0.02,
        hi=2.0,
    )

    def __post_init__(self) -> None:
        _check(
            "robot.name",
            self.name.replace("_", "").replace("-", "").isalnum(),
            f"must be letters, digits, '-' or '_', got {self.name!r}",
        )
        _check("robot.q0", len(self.q0) == 7, f"must have 7 joint angles, got {len(self.q0)}")
        check_keys(self, "robot.")
        _check(
            "robot.max_force",
            self.max_force <= self.force_cap,
            f"must be <= robot.force_cap ({self.force_cap}), got {self.max_force}",
        )
        _check(
            "robot.model",
            self.model in ARM_Q_LIMITS,
            f"must be one of {', '.join(ARM_Q_LIMITS)}, got {self.model!r}",
        )
        _check_joint_limits(self.q0, self.model)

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

    predict_estimate: bool = setting(
        True, "", "extrapolate the estimated normal (of tick k-1) one tick along its rate"
    )
    estimate_timeout: float = setting(
        0.25,
        "s",
        "in contact, an estimate older than this is a fault: retract, the run "
        "ends naming it (real time; lockstep waits instead). The motion is held "
        "from estimate_hold on, so a late estimate only stops the probe; this "
        "is the estimator's watchdog, above a loaded machine's scheduling gaps",
        lo=0.005,
        hi=10.0,
    )
    estimate_hold: float = setting(
        0.01,
        "s",
        "in the trace, an estimate older than this holds the motion along the "
        "path (the clock and integrators stop, the force loop goes on)",
        lo=0.002,
        hi="estimate_timeout",
    )
    k_ee: float = setting(
        30.0, "1/s", "position feedback inside v_des (approach and trace)", positive=True
    )
    k_i: float = setting(
        60.0, "1/s^2", "integral precision term on the motion-projected error", non_negative=True
    )
    k_adm: float = setting(0.01, "(m/s)/N", "admittance gain", positive=True, lo=1e-5, hi=0.1)
    k_f: float = setting(
        10.0, "1/s", "feedback to the admittance reference (force directions)", non_negative=True
    )
    alignment: str = setting(
        "task",
        "",
        "probe alignment: the two tilts as a task below the contact point's, "
        "with the nominal normal's rate fed forward, or the paper's null-space gradient "
        "(eq. 49)",
        choices=("task", "nullspace"),
    )
    k_align: float = setting(1.0, "1/s", '"task": gain on the tilt error', lo=0.0, hi=200.0)
    align_accel: float = setting(
        50.0,
        "rad/s^2",
        "bound on the change of the fed-forward turn rate (a curvature step of the part)",
        lo=0.01,
        hi=1000.0,
    )
    align_window: float = setting(
        0.005,
        "m",
        "the fed-forward turn rate is the nominal normal's over the time the "
        "path's top speed takes for this length (0: the last tick's change)",
        lo=0.0,
        hi=0.5,
    )
    alpha: float = setting(
        1.0, "", "null-space alignment gain (eq. 39) in contact", non_negative=True
    )
    alpha_free: float = setting(10.0, "", "the same before contact (approach)", non_negative=True)
    k_posture: float = setting(
        0.5, "1/s", "null-space pull toward the start posture", non_negative=True
    )
    damping: float = setting(1e-3, "", "damped least squares of J^+", non_negative=True)
    approach_offset: float = setting(
        0.01,
        "m",
        "d of eqs. 5-8: stand-off before contact seeking (larger than the part's "
        "expected pose error, so the sensor is tared in the air)",
        lo=0.0,
        hi=0.05,
    )
    approach_speed: float = setting(
        0.1, "m/s", "peak tip speed of the approach; cap of the retract", positive=True
    )
    move_accel: float = setting(
        0.5,
        "m/s^2",
        "peak acceleration of the moves off the part (a re-tare's lift, the retract): a "
        "minimum-jerk move, followed with k_ee",
        positive=True,
    )
    approach_tolerance: float = setting(
        0.0002, "m", "stand-off reached within this", lo=1e-5, hi=0.01
    )
    seek_speed: float = setting(
        0.01, "m/s", "cap on the normal speed while seeking contact", positive=True
    )
    contact_force: float = setting(
        0.5, "N", "contact declared above this normal force", positive=True
    )
    settle_time: float = setting(0.3, "s", "press before tracing starts", non_negative=True)
    press_rate: float = setting(
        25.0,
        "N/s",
        "press: the force set-point rises from the touch's force to task.force along a "
        "minimum-jerk curve at most this fast, its rate fed forward through the tip's "
        "spring, the force integral held and the admittance speed capped at seek_speed "
        "meanwhile, so the first contact does not overshoot (0: a step)",
        non_negative=True,
    )
    survey_radius: float = setting(
        0.0015,
        "m",
        "after the first press, before the trace: the probe slides once round a circle of "
        "this radius through the path's first point under the force loop, holding its "
        "orientation, so the estimator sees the friction from every direction and measures "
        "the part's slope and mu there before the trace starts from rest (the static press "
        "tells nothing of either; docs/results.md: the generator's normals 22-35 % and "
        "lateral errors 20-40 % lower with it); 0: straight into the trace (no circle on "
        "the part: a polishing pass that must not mark the start)",
        zero_ok=True,
        lo=2e-4,
        hi=0.02,
    )
    survey_retare: bool = setting(
        True,
        "",
        "after the survey circle the probe lifts off and the sensor is tared in the air "
        "again before the trace starts (the trace's clock held meanwhile, as for a "
        "re-tare), then touches down along the surveyed normal: the trace then carries no "
        "more of the sensor's drift since its tare than without the survey (the circle and "
        "the lift take ~2-4 s); what the estimator measured round the circle is kept. Off "
        "(or controller.tare off): the trace starts where the circle ends",
    )
    survey_force: float = setting(
        5.0,
        "N",
        "the normal force of the survey circle, at most (and of the press before it) when "
        "the re-tare after it is on, task.force if lower: pressed at 15 N the ball sinks "
        "millimetres into a soft part and the circle measures the sink, not the slope "
        "(docs/results.md); the trace then presses at task.force from its own touch",
        lo=0.5,
        hi=100.0,
    )
    survey_speed: float = setting(
        0.01,
        "m/s",
        "the survey's peak speed round its circle (a minimum-jerk turn: the circle takes "
        "1.875 x its circumference / this, 1.8 s for 1.5 mm at 10 mm/s; at 20 mm/s the "
        "friction's direction lags the slip's turn by degrees and the measured slope by "
        "0.2-0.4 deg more)",
        lo=0.001,
        hi=0.1,
    )
    settle_tau: float = setting(
        0.05, "s", "low-pass on the normal force for the settle test", lo=0.0, hi=1.0
    )
    settle_tolerance: float = setting(
        0.05,
        "",
        "fraction of task.force the filtered force must stay within (0.1 started the trace "
        "with the force loop's integral still settling: 2 N plate_line 0.042 against "
        "0.015 N)",
        lo=0.01,
        hi=0.5,
    )
    max_force: float = setting(
        0.0,
        "N",
        "a contact force beyond this ends the run (retract along the force); 0: "
        "max(3 task.force, task.force + 5 N)",
        lo=0.0,
        hi=200.0,
    )
    tare: bool = setting(True, "", "measure the sensor offset at the stand-off point (in the air)")
    tare_time: float = setting(
        0.3,
        "s",
        "held still at the stand-off point: half settling, half averaging",
        lo=0.01,
        hi=5.0,
    )
    tare_tolerance: float = setting(
        0.01,
        "N",
        "the averaging goes on past tare_time until the force offset's standard "
        "error is below this",
        lo=1e-4,
        hi=1.0,
    )
    tare_time_max: float = setting(2.0, "s", "the longest tare", lo=0.01, hi=30.0)
    seek_tare_tau: float = setting(
        0.4,
        "s",
        "the tared offset follows the sensor on through the seek, in the air (a drift "
        "between the tare and the touch removed): an exponential average of this time "
        "constant over the readings at least 0.1 s old; sigma sqrt(dt) / drift is best "
        "(docs/design.md); 0: the tare's offset is kept",
        lo=0.0,
        hi=30.0,
    )
    seek_distance: float = setting(
        0.03, "m", "beyond the stand-off point searched before giving up", lo=0.001, hi=0.2
    )
    approach_time_max: float = setting(30.0, "s", "the longest approach", lo=0.1, hi=600.0)
    press_time_max: float = setting(5.0, "s", "for the filtered force to settle", lo=0.1, hi=600.0)
    retract_time_max: float = setting(5.0, "s", "the longest retract", lo=0.1, hi=600.0)
    trace_time_margin: float = setting(
        2.0,
        "s",
        "beyond the planned trace duration (x 1.2) before the trace fails",
        lo=0.0,
        hi=600.0,
    )
    retract_distance: float = setting(
        0.02, "m", "the retract's length along the normal", lo=0.0, hi=0.2
    )
    retare_interval: float = setting(
        10.0,
        "s",
        "of trace between re-tares: the probe lifts off by approach_offset along the "
        "normal, the sensor is tared in the air again and the trace resumes where it left "
        "(the trace's clock held meanwhile); the planner puts each lift at the path's "
        "sharpest turn near the due time (a raster's line change). A sensor drifting "
        "0.01 N/sqrt(s) drifts 0.022 N RMS over 10 s (0.032 N over 20 s); 0 (or tare = "
        "false): never",
        zero_ok=True,
        lo=1.0,
        hi=86400.0,
    )
    compensate_deflection: bool = setting(True, "", "use the probe's calibrated stiffness")
    task_point: str = setting(
        "contact",
        "",
        "in contact: the probe's material point at the contact (no slip on "
        "alignment) or the ball centre",
        choices=("contact", "ball"),
    )
    inertia: bool = setting(
        True,
        "",
        "the force loop reads the surface's force less the tool's inertial force "
        "m a too, as the estimator does",
    )
    servo_lead: bool = setting(
        True,
        "",
        "the command leads the joint servo's lag behind the planned motion (M(q) qdd / "
        "robot.servo_kp through the servo's own time constant servo_kd / servo_kp; M the "
        "arm's inertia with its rotors and the tool): the lag of the shoulder and the "
        "elbow as the probe turns through a fillet presses the ball into the part and "
        "lifts it",
    )
    servo_lead_load: bool = setting(
        True,
        "",
        "the servo lead leads the joints' yield to the part's force too (J^T f / "
        "robot.servo_kp through the same time constant; f the model's: the set force "
        "along the normal and Coulomb's friction, the estimator's mu, against the planned "
        "slip): the friction that builds as the ball starts to slide bends the arm along "
        "the normal",
    )
    surface_feedforward: bool = setting(
        True,
        "",
        "in the trace the motion follows the estimator's own normal along the normal in "
        "use: the velocity along it that keeps the tangential motion on the surface the "
        "estimate measures (the normal in use is low-passed, and a slope it lags is "
        "otherwise met by the admittance as force error: k_adm 0.01 (m/s)/N, 2 deg at "
        "20 mm/s ~0.07 N)",
    )
    force_window: float = setting(
        0.004,
        "s",
        "the force loop reads the mean of the sensor samples of this last stretch of servo "
        "ticks, at most (1 tick: the newest sample; the generator's development seeds 0-39 "
        "at 250 Hz: 1 tick 26 of 40 within every target, force error mean 0.0428 N; 2 ticks "
        "27, 0.0407; 4 ticks 28, 0.0404, but sine_surface at 100 mm/s 0.1015 N against "
        "0.0941: hence force_window_travel)",
        lo=0.0,
        hi=0.1,
    )
    force_window_travel: float = setting(
        0.0002,
        "m",
        "the force window shortened so that the probe travels at most this far along the "
        "path at its planned speed (path.speed) meanwhile: a fast trace meets the part's "
        "features sooner than a slow one and wants the shorter lag (0: force_window alone)",
        zero_ok=True,
        lo=1e-6,
        hi=0.1,
    )

    def __post_init__(self) -> None:
        check_keys(self, "controller.")


@dataclass(frozen=True)
class EstimatorConfig:
    """Algorithm 1 and the safety gates where the paper is silent (docs/design.md)."""

    method: str = setting(
        "local",
        "",
        "the normal from contact: the part's local deviation from its CAD measured by a "
        "Kalman filter on the ball's track and the force (local), the nominal part moved by a "
        "rigid motion fitted to the contact points and Algorithm 1's normals (fit), "
        "Algorithm 1's normal as a "
        "low-passed deviation from the nominal one (model), Algorithm 1 (friction), the "
        "force less its component along the slip (tangent), f_s / ||f_s|| (raw)",
        choices=ESTIMATOR_METHODS,
    )
    residual_tau: float = setting(
        0.3, "s", "model: low-pass of the deviation from the nominal", lo=0.0, hi=10.0
    )
    fit_memory: float = setting(
        0.5,
        "s",
        "fit: memory of the part's pose-error fit (chosen on the generator's development "
        "seeds 0-39: 3 s 32 % within every target, 1 s 40 %, 0.5 s 45 %, 0.25 s 45 %)",
        lo=0.0,
        hi=600.0,
    )
    fit_position_sigma: float = setting(
        2e-4,
        "m",
        "fit: noise of one contact point's height, its errors being slow (the contact's "
        "sinking, the arm's kinematics), so above the tip's 50 um per sample; chosen on the "
        "generator's development seeds 0-39, normal error RMS mean (within every target): "
        "5e-5 m 1.17 deg (17 of 40), 1e-4 1.03 (18), 2e-4 0.99 (20), 5e-4 1.03 (23), "
        "2e-3 1.10 (22)",
        lo=1e-7,
        hi=0.01,
    )
    fit_normal_sigma: float = setting(
        0.1,
        "rad",
        "fit: noise of one force-based normal (mostly systematic over a trace)",
        lo=1e-4,
        hi=1.0,
    )
    fit_normal_rows: str = setting(
        "both",
        "",
        "fit: what a sliding normal tells: both tangent tilts (both), or only the tilt "
        "across the slip (cross: friction, and an error in mu, act along the slip; the "
        "contact points' track gives the slope along it)",
        choices=("both", "cross"),
    )
    fit_static_sigma: float = setting(
        0.1,
        "rad",
        "fit: noise of one normal from the press, at rest (static friction may tilt the "
        "force anywhere in its cone; 0: the press gives no normal rows)",
        lo=0.0,
        hi=10.0,
    )
    local_tilt_sigma: float = setting(
        0.05, "rad", "local: the prior on the part's slope deviation from its CAD", lo=1e-4, hi=1.0
    )
    local_curvature_sigma: float = setting(
        1.0,
        "1/m",
        "local: the prior on the part's curvature deviation along any direction (the "
        "symmetric 2x2's diagonal entries; the off-diagonal at half their variance). The "
        "generator's development seeds 0-39 with a walk of 10: 1, 3, 10 1/m -> 33 of 40 "
        "within every target each, normal mean 0.583 / 0.581 / 0.580 deg; the minute-long "
        "drifting dome_real, re-tared every 10 s: 0.431 / 0.460 / 0.482 deg (the entries "
        "then drawn alike), a looser prior letting the sensor's drift pass for curvature",
        lo=0.0,
        hi=1e4,
    )
    local_tilt_walk: float = setting(
        0.05,
        "rad/sqrt(m)",
        "local: how fast the slope deviation may wander along the path",
        lo=0.0,
        hi=100.0,
    )
    local_curvature_walk: float = setting(
        10.0,
        "1/(m sqrt(m))",
        "local: how fast the curvature deviation may wander along the path (the "
        "generator's development seeds 0-39: 1 -> 33 of 40 within every target, normal mean "
        "0.596 deg, 10 -> 33, 0.583; with a prior of 10 1/m, 30 -> 33, 100 -> 34, but "
        "dome_raster's ideal sensor 0.54 deg against 0.16: a loose walk follows what the "
        "filter does not model, at the raster's turns)",
        lo=0.0,
        hi=1e6,
    )
    local_mu_walk: float = setting(
        0.05, "1/sqrt(m)", "local: how fast mu may change along the path", lo=0.0, hi=100.0
    )
    local_sink_walk: float = setting(
        3e-4,
        "m/sqrt(m)",
        "local: how fast the contact's sinking into the part (beyond its "
        "give per newton) may wander along the path: the track's heights tell slopes only over "
        "longer runs than this",
        lo=0.0,
        hi=1.0,
    )
    local_force_drift: float = setting(
        0.01,
        "N/sqrt(s)",
        "local: the sensor's force drift after its tare (a random walk, per axis; a "
        "datasheet's or a measured figure): the force's tilt carries it as a bias the filter "
        "estimates beside the slope (0: the sensor does not drift)",
        lo=0.0,
        hi=10.0,
    )
    local_height_sigma: float = setting(
        2e-4,
        "m",
        "local: the least noise of one height of the track (its errors are slow: "
        "the contact's sinking, the arm's kinematics), above the force noise's share",
        lo=0.0,
        hi=0.1,
    )
    local_output_tau: float = setting(
        0.8,
        "s",
        "local: low-pass of the slope passed on to the controller (its own noise would stir "
        "the motion it measures; chosen on the generator's development seeds 0-39, within "
        "every target: 0.2 s 32 of 40, 0.3 s 32, 0.5 s 32, 0.8 s 33, 1.6 s 32; the shorter, "
        "the smaller the normal's lag and the larger the force's noise)",
        lo=0.0,
        hi=10.0,
    )
    local_estimate_tau: float = setting(
        0.0,
        "s",
        "local: low-pass of the slope in the estimate itself (the normal reported and "
        "scored; 0: the filter's own, already weighed against its noise). The generator's "
        "development seeds 0-49 at 0 / 0.1 s: 45 / 45 within every target, normal mean "
        "0.396 / 0.397 deg; its bumps and dents among seeds 100-399 (17 with 37 and 42): "
        "11 / 10, 0.728 / 0.946 deg (a low-pass on the filter's output only adds lag)",
        lo=0.0,
        hi=10.0,
    )
    force_noise: float = setting(
        0.1,
        "N",
        "the sensor's force noise per sample until measured from the samples (local)",
        lo=1e-5,
        hi=100.0,
    )
    torque: bool = setting(
        True,
        "",
        "the contact force across the probe from the torque reading too (its moment over "
        "the lever to the contact point), fused with the force channels' by their measured "
        "noises (services/estimator/torque.py)",
    )
    torque_noise: float = setting(
        0.01,
        "N m",
        "the sensor's torque noise per sample until measured from the samples (torque)",
        lo=1e-7,
        hi=10.0,
    )
    window: int = setting(
        500, "samples", "number of past mu_k in the moving average (eq. 32)", lo=1, hi=100000
    )
    weights: str = setting(
        "uniform",
        "",
        "moving-average weights (linear: newest weighs most)",
        choices=("uniform", "linear"),
    )
    v_eps: float = setting(0.002, "m/s", "velocity threshold of Algorithm 1", non_negative=True)
    v_eps_share: float = setting(
        0.25,
        "",
        "the velocity threshold is at most this share of path.speed: a trace planned slower "
        "than v_eps still slides (at 2.1 mm/s with v_eps 2 mm/s the friction compensation "
        "was off most of the time: the raw normal 7 deg off along the path; 0: v_eps alone)",
        lo=0.0,
        hi=1.0,
    )
    mu0: float = setting(0.0, "", "initial mu estimate filling the window", lo=0.0, hi=2.0)
    mu_max: float = setting(1.5, "", "mu_k clipped to [0, mu_max]", lo=0.0, hi=5.0)
    f_min: float = setting(0.5, "N", "no update below this contact force", non_negative=True)
    max_step_deg: float = setting(
        20.0,
        "deg",
        "a raw normal further than this from the estimate is dropped",
        lo=0.1,
        hi=90.0,
    )
    filter_tau: float = setting(
        0.04, "s", "first-order low-pass on the normal direction", lo=0.0, hi=1.0
    )
    filter: str = setting(
        "single",
        "",
        "single (first order) or double (no lag on a steady turn)",
        choices=("double", "single"),
    )
    warmup: float = setting(
        0.2, "s", "of moving mu samples before the normal is first updated", lo=0.0, hi=10.0
    )
    velocity: str = setting(
        "measured",
        "",
        "v_hat: the commanded slip of the contact point, the controller's "
        "v_des, or the measured one",
        choices=("contact", "v_des", "measured"),
    )
    inertia: bool = setting(
        True,
        "",
        "remove the tool's inertial force m a (from the joint angles' kinematics), "
        "not only its weight",
    )

    def __post_init__(self) -> None:
        check_keys(self, "estimator.")


@dataclass(frozen=True)
class RunConfig:
    dt: float = setting(
        0.001,
        "s",
        "the robot's servo period: physics, sensor samples, motion generator",
        lo=1e-4,
        hi=0.01,
    )
    control_rate: float = setting(
        200.0,
        "Hz",
        "the controller's and the estimator's rate: a state (with every sensor "
        "sample since the last) and a command each period; an integer divisor of 1 / dt "
        "(the default: the highest that keeps its real-time targets with the dashboard on "
        "a 2-vCPU VM; at 250 Hz p99 State->Command was 46-52 % of the period, docs/results.md)",
        lo=10.0,
        hi=10000.0,
    )
    max_time: float = setting(
        0.0,
        "s",
        "simulated time before the run is cut; 0: 60 s for the approach, tare, "
        "seek, press and retract plus the trace's own limit (1.2 x its planned duration + "
        "controller.trace_time_margin)",
        zero_ok=True,
        lo=0.001,
        hi=86400.0,
    )
    lockstep_timeout: float = setting(
        10.0, "s", "of wall time a lockstep peer may stay silent", lo=0.1, hi=600.0
    )
    estimate_lag: int = setting(
        2,
        "periods",
        "lockstep: the controller's command(k) takes the estimate of the state this many "
        "control periods before (1: the last one, which the estimator must then finish "
        "within the period the command waits for; 2: the estimator has a whole period "
        "more, off the per-period chain: ~14 % faster distributed on a 2-vCPU VM, the "
        "median of nine pairs, docs/results.md); in real time the controller takes the "
        "newest estimate",
        integer=True,
        lo=1,
        hi=4,
    )
    spin_wait: float = setting(
        0.002,
        "s",
        "lockstep: the per-tick chain's receivers poll (yielding the CPU) this "
        "long before they block (0: block at once)",
        lo=0.0,
        hi=0.1,
    )

    def __post_init__(self) -> None:
        check_keys(self, "run.")
        ratio = 1.0 / (self.dt * self.control_rate)
        _check(
            "run.control_rate", ratio >= 1.0 - 1e-9 and abs(ratio - round(ratio)) < 1e-6,
            f"must divide the servo rate 1 / run.dt = {1.0 / self.dt:g} Hz by an integer "
            f"(e.g. {1.0 / self.dt:g}, {0.5 / self.dt:g}, {0.25 / self.dt:g}), got "
            f"{self.control_rate:g}",
        )  # fmt: skip

    @property
    def control_ticks(self) -> int:
        """Servo ticks per control period (1 / (dt control_rate))."""
        return int(round(1.0 / (self.dt * self.control_rate)))

    @property
    def control_dt(self) -> float:
        """The control period [s]."""
        return self.control_ticks * self.dt


@dataclass(frozen=True)
class Scenario:
    name: str = setting("dome_arc", "", "the scenario's name (run folders are named after it)",
                        allowed="not empty")  # fmt: skip
    mode: str = setting(
        "lockstep", "", "lockstep: every tick waits for its command (deterministic); realtime: "
        "the robot's wall clock", choices=MODES,
    )  # fmt: skip
    seed: int = setting(0, "", "seeds the sensor's noise, drift and the robot's faults",
                        lo=0, hi=2**32 - 1)  # fmt: skip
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
        check_keys(self, "")
        self.world.apply(self.workpiece)  # a bad merged part is refused when loading
        period = self.run.control_dt
        _check(
            "robot.command_timeout", self.robot.command_timeout > period * (1.0 + 1e-9),
            f"{self.robot.command_timeout:g} s is not longer than the control period "
            f"{period:g} s (run.control_rate {self.run.control_rate:g} Hz): every command would "
            f"go stale before the next and the arm stop each period; above {period:g} s, e.g. "
            f"{1.5 * period:g}",
        )  # fmt: skip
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
