"""The top half of a cylinder of ``radius`` and ``length``, its axis along y."""

from __future__ import annotations

import math

import numpy as np

from common.surfaces.base import Shape, fmt


def _quat_x90() -> np.ndarray:
    from common.geometry import matrix_to_quat_wxyz, rpy_to_matrix

    return matrix_to_quat_wxyz(rpy_to_matrix((math.pi / 2, 0, 0)))


class Cylinder(Shape):
    def contains_xy(self, x: float, y: float) -> bool:
        c = self.cfg
        return abs(x) < c.radius * math.sin(math.radians(80.0)) and abs(y) <= c.length / 2

    def height(self, x: float, y: float) -> float:
        return math.sqrt(max(self.cfg.radius**2 - x * x, 0.0)) - self.cfg.radius

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        n = np.array([x, 0.0, self.height(x, y) + self.cfg.radius])
        return n / np.linalg.norm(n)

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.cfg.radius
        x, y, z = (float(v) for v in p_wp)
        d = np.array([x, 0.0, z + r])
        n = d / np.linalg.norm(d)
        pt = n * r - np.array([0, 0, r])
        pt[1] = y
        return pt, n

    def half_extent(self) -> float:
        return max(self.cfg.radius, self.cfg.length / 2)

    def mjcf_geoms(self, attrs: str) -> list[str]:
        r, half = self.cfg.radius, self.cfg.length / 2
        # a capsule along y: its cylindrical part is exactly the cylinder for |y| <= length/2
        return [
            f'<geom name="wp0" type="capsule" size="{r} {half}" pos="0 0 {-r}" '
            f'quat="{fmt(_quat_x90())}" {attrs}/>'
        ]

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        xs = np.linspace(-c.radius * 0.98, c.radius * 0.98, n)
        return xs, np.linspace(-c.length / 2, c.length / 2, max(n // 3, 2))
