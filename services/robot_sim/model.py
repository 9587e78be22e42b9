"""Build the MuJoCo model (MJCF text) of arm + F/T sensor + compliant probe + workpiece.

The arm's bodies, joint placements, axes, limits and inertias are copied from the Pinocchio
model of :mod:`common.kinematics`, so MuJoCo and Pinocchio share one kinematic description.

Contact model (docs/design.md, simulation): elliptic friction cones with a high
``impratio`` (a sliding contact is Coulomb's, |f_t| = mu |f_n|), a stiff contact, and a
compliant probe tip: a light ball on a slide joint along
the probe axis with a spring and damper, like a real surface-finishing tool.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from common.config import ProbeConfig, RobotConfig, WorkpieceConfig
from common.geometry import matrix_to_quat_wxyz, rpy_to_matrix
from common.kinematics import arm_description, build_model
from common.surfaces import make_shape
from common.surfaces.base import fmt
from common.surfaces.sine import MAX_FACET_LENGTH, Facet, sine_facets  # noqa: F401 (re-exported)

# Contact tuning, measured (tests/test_robot_sim_core.py, benchmarks/bench_friction.py):
# - friction as set: elliptic cones with impratio 300 make the friction constraint hard
#   enough that a sliding contact is Coulomb's: |f_t|/|f_n| within 0.5 % of mu over mu
#   0.1-0.8, 1-20 N and 2-50 mm/s. MuJoCo's friction is soft (a regularised constraint), so
#   below that the friction force is capped by the slip speed, not by mu |f_n|: impratio 1
#   gave 0.27 for mu 0.5 at 5 N, 0.083 for any mu >= 0.1 at 20 N; 30 still capped mu 0.8 at
#   0.37 at 20 N and 5 mm/s, 100 at 0.47 at 2 mm/s;
# - a contact time constant of 10 ms: with the harder friction, 6 ms let the ball sliding
#   at 100 mm/s with mu 0.5 under pure position control lose contact for 18-19 ticks over
#   60 mm (a friction-driven limit cycle), 10 ms for none (mu 0.8: 15);
# - a harder solimp (0.99) made the 10 g ball chatter at 100 Hz while sliding, and a time
#   constant of 2 ms let it hop across the sine surface's facets (several contacts at once
#   stiffen the contact). The series compliance is the probe tip's 2000 N/m either way.
# - the friction's direction as Coulomb's, the slip's reverse, also while the arm's motion
#   jitters: MuJoCo's saturated friction points against the reference acceleration of its
#   rows (-b v, b the rows' reference damping) plus the solver's unconstrained acceleration,
#   so where b v is small beside the latter, the direction follows the arm's jitter, not the
#   slip. With the contact's own b (solref's, ~210 1/s), in a closed-loop trace at 2 mm/s
#   (the slip jittering by 0.6 mm/s at 10-50 Hz: the force loop's response to the sensor's
#   noise, through the arm) it lay 12-15 deg off the slip tick by tick and 1.7-3.4 deg off
#   on average. So b v is held at FRICTION_SLIP_ACC (b within [FRICTION_DAMPING_MIN,
#   FRICTION_DAMPING_MAX]: constant from 4 to 150 mm/s);
# - the same reference acceleration lifts the normal force: the solver raises f_n above
#   what the penetration alone gives so that the cone admits more of the friction its rows
#   ask for, 0.1-0.15 N per m/s^2 at mu 0.8 (benchmarks/bench_friction.py's f_n at a held
#   depth). With b at solref's own above 9.5 mm/s, b v grew with the speed: at 1 N and
#   mu 0.8 the held depth's force was 1.20 / 1.31 / 2.08 N at 5 / 15 / 50 mm/s, so the ball
#   rose out of the part as it sped up (0.34 mm on a cylinder at 4.5 N between 5 and 40
#   mm/s: a false slope and a force step at every speed change), and the growing pull drove
#   the hops at 100 mm/s (mu 0.8 on the plate: 15 ticks without contact; the sine's chord
#   facets at 50 mm/s: 26). With b v held at 3 m/s^2 the force at a held depth is 1.32 N
#   from 5 to 50 mm/s (within 0.2 %), 0 ticks lost in both, and the direction at 50 mm/s
#   within 0.11 deg of the slip (0.02 with the growing pull; 2 m/s^2: 0.16, the generator's
#   normals 0-12 % worse). A solreffriction needs an explicit pair: the ball meets the
#   part's geoms only through the pairs build_mjcf adds, and SimCore sets the pairs' damping
#   every tick from the ball's speed (docs/design.md, simulation).
IMPRATIO = 300.0
SOLREF = (0.01, 1.0)
SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
FRICTION_SLIP_ACC = 3.0  # m/s^2: the friction rows' reference acceleration b v
FRICTION_DAMPING_MAX = 750.0  # 1/s
FRICTION_DAMPING_MIN = 20.0  # 1/s
CONTACT_DAMPING = 2.0 / (SOLIMP[1] * SOLREF[0])  # 1/s: solref's own (MuJoCo's b = 2 / (dmax tc))


def friction_damping(slip_speed: float) -> float:
    """The friction rows' reference damping [1/s] of a contact slipping at ``slip_speed``
    [m/s]: FRICTION_SLIP_ACC / slip_speed within [FRICTION_DAMPING_MIN, FRICTION_DAMPING_MAX]."""
    if slip_speed * FRICTION_DAMPING_MAX <= FRICTION_SLIP_ACC:
        return FRICTION_DAMPING_MAX
    return max(FRICTION_SLIP_ACC / slip_speed, FRICTION_DAMPING_MIN)


class PairFrictionDamping:
    """Sets the ball's contact pairs' friction damping (``pair_solreffriction``, a view of
    the compiled model's) each tick from the ball centre's speed over the last tick
    (``ball_pos``, a view of its site's position; the part stands still, so it is the
    slip's): friction_damping while the ball touches, the contact's own otherwise. Written
    only when it changes; 0 stands for solref's own."""

    def __init__(self, pair_solreffriction: np.ndarray, ball_pos: np.ndarray, dt: float) -> None:
        self._sref = pair_solreffriction
        self._pos = ball_pos
        self._prev = ball_pos.copy()
        self._dt = dt
        self.b = CONTACT_DAMPING  # 1/s, as the pairs are built (solreffriction "0 0")

    def restart(self) -> None:
        """The ball at rest where it is now (after a teleport)."""
        self._prev[:] = self._pos

    def update(self, touching: bool) -> None:
        p, q = self._pos, self._prev
        dx, dy, dz = float(p[0] - q[0]), float(p[1] - q[1]), float(p[2] - q[2])
        q[:] = p
        if not touching:
            b = CONTACT_DAMPING
        else:
            b = friction_damping(math.sqrt(dx * dx + dy * dy + dz * dz) / self._dt)
        if b != self.b:
            self.b = b
            self._sref[:, 1] = 0.0 if b == CONTACT_DAMPING else -b


TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # N m, Panda and FR3 datasheets


def _contact_attrs(cfg: WorkpieceConfig) -> str:
    return (
        f'contype="1" conaffinity="2" condim="3" friction="{cfg.friction:.17g} 0 0" '
        'rgba="0.75 0.7 0.6 1"'
    )


def workpiece_geoms(cfg: WorkpieceConfig) -> list[str]:
    """MJCF ``<geom>`` elements of the workpiece in its own frame (the kind's own, see
    ``common/surfaces``)."""
    return make_shape(cfg).mjcf_geoms(_contact_attrs(cfg))


def _arm_and_tool(model: Any, probe: ProbeConfig, robot: RobotConfig) -> str:
    """The arm's chain of bodies (joint i's body at jointPlacements[i] in its parent's
    frame) with the tool on the flange: sensor site, shaft, and the ball on its slide."""
    lines: list[str] = []
    indent = 2
    joints = arm_description(robot.model).joints

    def emit(text: str) -> None:
        lines.append("  " * indent + text)

    for name in joints:
        jid = model.getJointId(name)
        placement = model.jointPlacements[jid]
        inertia = model.inertias[jid]
        body_name = name.replace("joint", "link")
        emit(
            f'<body name="{body_name}" pos="{fmt(placement.translation)}" '
            f'quat="{fmt(matrix_to_quat_wxyz(placement.rotation))}" gravcomp="1">'
        )
        indent += 1
        I = inertia.inertia
        emit(
            f'<inertial pos="{fmt(inertia.lever)}" mass="{inertia.mass:.17g}" '
            f'fullinertia="{fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>'
        )
        lo, hi = model.lowerPositionLimit[jid - 1], model.upperPositionLimit[jid - 1]
        emit(
            f'<joint name="{name}" type="hinge" axis="0 0 1" range="{lo:.17g} {hi:.17g}" '
            f'armature="{robot.armature}" damping="0.5"/>'
        )
        emit(
            '<geom type="capsule" fromto="0 0 0 0 0 -0.05" size="0.04" contype="0" '
            'conaffinity="0" rgba="0.9 0.9 0.9 0.3" group="1" mass="0"/>'
        )
    for text in tool_mjcf(model, probe, arm_description(robot.model).flange):
        lines.append("  " * indent + text)
    for _ in joints:
        indent -= 1
        emit("</body>")
    return "\n".join(lines)


def tool_mjcf(model: Any, probe: ProbeConfig, flange_frame: str) -> list[str]:
    """The flange's tool (MJCF lines for the last link's body, indented relative to it):
    the sensor site, the shaft and the ball on its sprung slide. Every joint property is
    explicit, so a scene's default class (franky-sim's FR3 gives each joint 0.195 kg m^2 of
    armature and 1.1 N m of friction) cannot stiffen the probe's tip."""
    flange = model.frames[model.getFrameId(flange_frame)].placement
    sensor_pos = flange.translation + flange.rotation @ np.array([0, 0, probe.sensor_offset])
    L, r = probe.length, probe.radius
    return [
        f'<body name="probe" pos="{fmt(sensor_pos)}" '
        f'quat="{fmt(matrix_to_quat_wxyz(flange.rotation))}">',
        f'  <inertial pos="0 0 {L / 2}" mass="{probe.mass}" diaginertia="1e-4 1e-4 2e-5"/>',
        '  <site name="ft_site" pos="0 0 0" size="0.01"/>',
        f'  <site name="tip_nominal" pos="0 0 {L}" size="0.002"/>',
        f'  <geom type="cylinder" fromto="0 0 0 0 0 {L - r}" size="0.004" '
        'contype="0" conaffinity="0" mass="0" rgba="0.3 0.3 0.35 1"/>',
        f'  <body name="ball" pos="0 0 {L}">',
        f'    <joint name="tip_slide" type="slide" axis="0 0 1" range="-0.01 0.002" '
        f'stiffness="{probe.stiffness}" damping="{probe.damping}" armature="0" '
        'frictionloss="0"/>',
        f'    <geom name="ball" type="sphere" size="{r}" mass="{probe.ball_mass}" '
        'contype="0" conaffinity="0" condim="3" friction="0 0 0" rgba="0.8 0.2 0.2 1"/>',
        '    <site name="ball_center" pos="0 0 0" size="0.001"/>',
        "  </body>",
        "</body>",
    ]


def contact_pairs(cfg: WorkpieceConfig, part_mjcf: str) -> list[str]:
    """The ball's contact pair with each of the part's geoms in ``part_mjcf`` (the geoms
    carrying the part's contact attributes): Coulomb's friction ``cfg.friction``, the
    contact's solref and solimp; the friction rows' reference damping (solreffriction) is
    solref's until SimCore sets it from the slip."""
    names = re.findall(r'<geom name="([^"]+)"[^>]*contype="1" conaffinity="2"', part_mjcf)
    if not names:
        raise ValueError("the part's MJCF names no contact geom")
    mu = f"{cfg.friction:.17g}"
    return [
        f'<pair geom1="ball" geom2="{name}" condim="3" friction="{mu} {mu} 0 0 0" '
        f'solref="{fmt(SOLREF)}" solimp="{fmt(SOLIMP)}" solreffriction="0 0"/>'
        for name in names
    ]


def build_mjcf(
    workpiece: WorkpieceConfig, probe: ProbeConfig, robot: RobotConfig, dt: float = 0.001
) -> str:
    """The whole MJCF document."""
    arm = _arm_and_tool(build_model(probe, robot.model), probe, robot)

    wp_rot = rpy_to_matrix(workpiece.rpy)
    wp_pose = f'pos="{fmt(workpiece.position)}" quat="{fmt(matrix_to_quat_wxyz(wp_rot))}"'
    shape = make_shape(workpiece)
    wp = "\n      ".join(shape.mjcf_geoms(_contact_attrs(workpiece)))
    extra = "\n    ".join(shape.mjcf_world_bodies(_contact_attrs(workpiece)))
    assets = "\n    ".join(shape.mjcf_assets())
    pairs = "\n    ".join(contact_pairs(workpiece, wp + extra))
    actuators = "\n    ".join(
        f'<general name="servo{i}" joint="{name}" biastype="affine" gainprm="{robot.servo_kp}" '
        f'biasprm="0 {-robot.servo_kp} {-robot.servo_kd}" forcerange="{-tl} {tl}" '
        f'ctrlrange="-10 10"/>'
        for i, (name, tl) in enumerate(zip(arm_description(robot.model).joints, TORQUE_LIMITS))
    )
    return f"""<mujoco model="forcetrace">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="{IMPRATIO}"
          gravity="0 0 -9.81" solver="Newton" iterations="50" tolerance="1e-10"/>
  <default>
    <geom solref="{fmt(SOLREF)}" solimp="{fmt(SOLIMP)}"/>
  </default>
  <asset>
    {assets}
  </asset>
  <worldbody>
    <body name="workpiece" {wp_pose}>
      {wp}
    </body>
    {extra}
{arm}
  </worldbody>
  <contact>
    {pairs}
  </contact>
  <actuator>
    {actuators}
  </actuator>
  <sensor>
    <force name="ft_force" site="ft_site"/>
    <torque name="ft_torque" site="ft_site"/>
  </sensor>
</mujoco>
"""
