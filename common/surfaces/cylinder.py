"""The top half of a cylinder of ``radius`` and ``length``, its axis along y."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_quat_wxyz, rpy_to_matrix
from common.surfaces.base import Shape, fmt
from common.validate import PartParams, check_keys, setting


@dataclass(frozen=True)
class CylinderParams(PartParams):
    radius: float = setting(0.15, "m", "dome: the sphere's; cylinder: the cylinder's",
                            positive=True)  # fmt: skip
    length: float = setting(0.20, "m", "cylinder: along the part frame's y", positive=True)

    def __post_init__(self) -> None:
        check_keys(self, "workpiece.")


def _quat_x90() -> np.ndarray:
    return matrix_to_quat_wxyz(rpy_to_matrix((math.pi / 2, 0, 0)))


class Cylinder(Shape):
    Params = CylinderParams
    p: CylinderParams

    def contains_xy(self, x: float, y: float) -> bool:
        c = self.p
        return abs(x) < c.radius * math.sin(math.radians(80.0)) and abs(y) <= c.length / 2

    def height(self, x: float, y: float) -> float:
        return math.sqrt(max(self.p.radius**2 - x * x, 0.0)) - self.p.radius

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        n = np.array([x, 0.0, self.height(x, y) + self.p.radius])
        return n / np.linalg.norm(n)

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.p.radius
        x, y, z = (float(v) for v in p_wp)
        d = np.array([x, 0.0, z + r])
        n = d / np.linalg.norm(d)
        pt = n * r - np.array([0, 0, r])
        pt[1] = y
        return pt, n

    def half_extent(self) -> float:
        return max(self.p.radius, self.p.length / 2)

    def mjcf_geoms(self, attrs: str) -> list[str]:
        r, half = self.p.radius, self.p.length / 2
        # a cylinder along y, its ends flat at |y| = length/2 (a capsule's caps would reach
        # a radius beyond them: a start beside the part's end was inside the simulated part)
        return [
            f'<geom name="wp0" type="cylinder" size="{r} {half}" pos="0 0 {-r}" '
            f'quat="{fmt(_quat_x90())}" {attrs}/>'
        ]

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.p
        xs = np.linspace(-c.radius * 0.98, c.radius * 0.98, n)
        return xs, np.linspace(-c.length / 2, c.length / 2, max(n // 3, 2))
