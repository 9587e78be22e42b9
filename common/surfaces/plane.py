"""A flat plate of ``size`` = [lx, ly]."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.surfaces.base import Shape
from common.validate import PartParams, Vec2, check_keys, setting


@dataclass(frozen=True)
class PlaneParams(PartParams):
    size: Vec2 = setting((0.20, 0.20), "m", "plane: its [lx, ly]", positive=True)

    def __post_init__(self) -> None:
        check_keys(self, "workpiece.")


class Plane(Shape):
    Params = PlaneParams
    p: PlaneParams

    def contains_xy(self, x: float, y: float) -> bool:
        return abs(x) <= self.p.size[0] / 2 and abs(y) <= self.p.size[1] / 2

    def height(self, x: float, y: float) -> float:
        return 0.0

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        return np.array([0.0, 0.0, 1.0])

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.array([float(p_wp[0]), float(p_wp[1]), 0.0]), np.array([0.0, 0.0, 1.0])

    def half_extent(self) -> float:
        return max(self.p.size[0], self.p.size[1]) / 2

    def mjcf_geoms(self, attrs: str) -> list[str]:
        lx, ly = self.p.size
        return [
            f'<geom name="wp0" type="box" size="{lx / 2} {ly / 2} 0.01" pos="0 0 -0.01" {attrs}/>'
        ]

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.p
        xs = np.linspace(-c.size[0] / 2, c.size[0] / 2, n)
        return xs, np.linspace(-c.size[1] / 2, c.size[1] / 2, max(n // 3, 2))
