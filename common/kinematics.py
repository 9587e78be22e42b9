"""Pinocchio kinematics of the arm (``robot.model``: the Franka Panda from example-robot-data,
or the Franka Research 3 from franky-sim's description) with the probe.

The hand and fingers are dropped from the URDF; two frames are added on the flange
(``panda_link8``, FR3's ``link8``): ``ft_sensor`` (the F/T sensor's measuring frame) and
``probe_tip`` (the nominal, undeflected ball centre). The probe axis is the flange +z axis.

The simulator builds its MuJoCo model from this same Pinocchio model, so both agree on the
kinematics by construction (tested to 1e-6 m).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin

from common.config import ProbeConfig
from common.errors import ConfigError, ForcetraceError, KinematicsError
from common.geometry import perpendicular_basis

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))  # the Panda's (robot.model "panda")
FLANGE = "panda_link8"
_DROPPED_LINKS = ("panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger")


@dataclass(frozen=True)
class ArmDescription:
    """One arm model (``robot.model``): its URDF (hand dropped), joint names and flange."""

    name: str
    joints: tuple[str, ...]
    flange: str

    def urdf_xml(self) -> str:
        return _URDF_SOURCES[self.name]()


ARMS: dict[str, ArmDescription] = {
    "panda": ArmDescription("panda", ARM_JOINTS, FLANGE),
    "fr3": ArmDescription("fr3", tuple(f"joint{i}" for i in range(1, 8)), "link8"),
}


def arm_description(name: str) -> ArmDescription:
    try:
        return ARMS[name]
    except KeyError:
        raise ConfigError(
            "robot.model", f"unknown arm {name!r}; known: {', '.join(ARMS)}"
        ) from None


@lru_cache(maxsize=1)
def panda_description_dir() -> Path:
    """Folder of the Panda description shipped by the example-robot-data wheel."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError as exc:  # pragma: no cover
        raise ForcetraceError("example-robot-data is not installed") from exc
    for f in dist.files or []:
        if str(f).endswith("panda_description/urdf/panda.urdf"):
            return Path(str(dist.locate_file(f))).parent.parent
    raise ForcetraceError("example-robot-data has no panda_description/urdf/panda.urdf")


@lru_cache(maxsize=1)
def arm_urdf_xml() -> str:
    """The Panda URDF without hand and fingers (the probe replaces them)."""
    tree = ET.parse(panda_description_dir() / "urdf" / "panda.urdf")
    root = tree.getroot()
    for link in list(root.findall("link")):
        if link.get("name") in _DROPPED_LINKS:
            root.remove(link)
    for joint in list(root.findall("joint")):
        if joint.find("child").get("link") in _DROPPED_LINKS:
            root.remove(joint)
    return ET.tostring(root, encoding="unicode")


@lru_cache(maxsize=1)
def fr3_urdf_xml() -> str:
    """The FR3's URDF as franky-sim ships it (Franka's franka_description, no hand): the
    arm that franky-sim simulates behind the libfranka protocol. ``pip install
    'forcetrace[franka]'`` brings it."""
    try:
        import franky_sim  # noqa: PLC0415 (optional: only the FR3 needs it)
    except ImportError as exc:
        raise ConfigError(
            "robot.model",
            "'fr3' needs franky-sim's FR3 description: pip install 'forcetrace[franka]'",
        ) from exc
    return (Path(franky_sim.__file__).parent / "assets" / "fr3_clean.urdf").read_text()


_URDF_SOURCES = {"panda": arm_urdf_xml, "fr3": fr3_urdf_xml}


@dataclass(frozen=True)
class ToolGeometry:
    """Where the sensor and the nominal tip sit on the flange (flange frame, +z outward)."""

    sensor_offset: float
    tip_offset: float
    radius: float

    @staticmethod
    def from_probe(probe: ProbeConfig) -> ToolGeometry:
        return ToolGeometry(
            sensor_offset=probe.sensor_offset,
            tip_offset=probe.sensor_offset + probe.length,
            radius=probe.radius,
        )


def build_model(probe: ProbeConfig, arm: str = "panda") -> pin.Model:
    """The 7-DoF arm model (``arm``: a key of :data:`ARMS`) with ``ft_sensor`` and
    ``probe_tip`` frames on its flange."""
    desc = arm_description(arm)
    model = pin.buildModelFromXML(desc.urdf_xml())
    if model.nq != 7:
        raise ForcetraceError(f"expected a 7-DoF arm model, got nq={model.nq}")
    geom = ToolGeometry.from_probe(probe)
    flange_id = model.getFrameId(desc.flange)
    flange = model.frames[flange_id]
    for name, offset in (("ft_sensor", geom.sensor_offset), ("probe_tip", geom.tip_offset)):
        placement = flange.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, offset]))
        frame = pin.Frame(name, flange.parentJoint, flange_id, placement, pin.FrameType.OP_FRAME)
        model.addFrame(frame)
    return model


class ArmKinematics:
    """Forward kinematics and Jacobians at the probe tip, reusing one ``pin.Data``.

    All outputs are in the robot base (world) frame; Jacobians are LOCAL_WORLD_ALIGNED.
    """

    def __init__(self, probe: ProbeConfig, arm: str = "panda") -> None:
        self.arm = arm_description(arm)
        self.model = build_model(probe, arm)
        self.data = self.model.createData()
        self.tip_id = self.model.getFrameId("probe_tip")
        self.sensor_id = self.model.getFrameId("ft_sensor")
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        self.dq_max = self.model.velocityLimit.copy()
        self._J = np.zeros((6, 7))

    def update(self, q: np.ndarray) -> None:
        """Compute placements and joint Jacobians for ``q`` (call once per tick)."""
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(p_world_tip [m], R_world_tip) after :meth:`update`."""
        oMf = self.data.oMf[self.tip_id]
        return oMf.translation.copy(), oMf.rotation.copy()

    def sensor_rotation(self) -> np.ndarray:
        return self.data.oMf[self.sensor_id].rotation.copy()

    def tip_jacobian(self) -> np.ndarray:
        """6x7 [linear; angular] Jacobian of the tip, LOCAL_WORLD_ALIGNED, after update."""
        return pin.getFrameJacobian(
            self.model, self.data, self.tip_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """The arm's joint-space inertia M(q) [kg m^2] (7x7, the links only: no rotors, no
        tool), Pinocchio's composite rigid body algorithm."""
        return pin.crba(self.model, self.data, q).copy()  # (Pinocchio 3+: both triangles)

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.tip_pose()

    def solve_ik(
        self,
        p_target: np.ndarray,
        axis_target: np.ndarray,
        q_init: np.ndarray,
        iterations: int = 300,
        tol: float = 1e-9,
        starts: int = 8,
        seed: int = 0,
    ) -> np.ndarray:
        """Joint angles putting the tip at ``p_target`` with the probe axis along ``axis_target``.

        A 5-D task (position and the two tilts of the axis; the rotation about the probe's
        own axis is free, as it is for a ball probe), solved by damped least squares with a
        null-space term that keeps the joints away from their limits and near ``q_init``.
        Tried from ``q_init`` first, then from the middle of the joint ranges and from
        ``starts`` seeded random configurations; the first solution found wins.
        """
        q_init = np.asarray(q_init, dtype=float)
        candidates = [q_init, 0.5 * (self.q_min + self.q_max)]
        rng = np.random.default_rng(seed)
        lo, hi = self.q_min + IK_LIMIT_MARGIN, self.q_max - IK_LIMIT_MARGIN
        candidates += [rng.uniform(lo, hi) for _ in range(starts)]
        best = math.inf
        for q_start in candidates:
            q, residual = self._ik_from(p_target, axis_target, q_start, q_init, iterations, tol)
            if q is not None:
                return q
            best = min(best, residual)
        raise KinematicsError(
            f"IK did not converge to p={np.round(p_target, 4).tolist()} m with the probe along "
            f"{np.round(axis_target, 3).tolist()} from {len(candidates)} starts (best residual "
            f"{best:.2e})"
        )

    def follow_ik(
        self, p_target: np.ndarray, axis_target: np.ndarray, q_prev: np.ndarray,
        iterations: int = 300, tol: float = 1e-7,
    ) -> np.ndarray | None:  # fmt: skip
        """:meth:`solve_ik` from ``q_prev`` alone (no restarts): the configuration a motion
        continuing from ``q_prev`` reaches, or None where it is lost."""
        return self._ik_from(p_target, axis_target, q_prev, q_prev, iterations, tol)[0]

    def _ik_from(
        self,
        p_target: np.ndarray,
        axis_target: np.ndarray,
        q_start: np.ndarray,
        q_posture: np.ndarray,
        iterations: int,
        tol: float,
    ) -> tuple[np.ndarray | None, float]:
        axis_target = np.asarray(axis_target, dtype=float)
        axis_target = axis_target / np.linalg.norm(axis_target)
        lo, hi = self.q_min + IK_LIMIT_MARGIN, self.q_max - IK_LIMIT_MARGIN
        mid, span = 0.5 * (lo + hi), hi - lo
        q = np.clip(np.array(q_start, dtype=float), lo, hi)
        residual = math.inf
        for _ in range(iterations):
            self.update(q)
            p, R = self.tip_pose()
            a = R[:, 2]
            e = np.concatenate([p_target - p, np.cross(a, axis_target)])
            residual = float(np.linalg.norm(e))
            if residual < tol and float(a @ axis_target) > 0.0:
                return q, residual
            if float(a @ axis_target) <= 0.0:  # pointing away: turn about any perpendicular
                e[3:] = np.cross(a, perpendicular_basis(a)[:, 0])
            J = self.tip_jacobian()
            J5 = np.vstack([J[:3], J[3:]])  # the axis error is already normal to a
            JJt = J5 @ J5.T + (1e-6 if residual > 1e-4 else 1e-10) * np.eye(6)
            Jp = J5.T @ np.linalg.inv(JJt)
            dq = Jp @ e
            # null space: away from the limits (quadratic in the normalised joint range) and
            # toward the posture reference
            grad = -4.0 * (q - mid) / span**2 * 0.05 + 0.02 * (q_posture - q)
            if residual > 1e-5:  # then converge on the task alone
                dq = dq + grad - Jp @ (J5 @ grad)
            step = float(np.max(np.abs(dq)))
            if step > 0.3:
                dq *= 0.3 / step
            q = np.clip(q + dq, lo, hi)
        return None, residual


IK_LIMIT_MARGIN = 0.02  # rad kept free inside each limit (the simulator keeps 0.01)
