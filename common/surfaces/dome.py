"""A spherical cap: a sphere of ``radius`` cut ``height`` below its apex (the origin)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.surfaces.base import Shape
from common.validate import PartParams, _check, check_keys, setting


@dataclass(frozen=True)
class DomeParams(PartParams):
    radius: float = setting(0.15, "m", "dome: the sphere's; cylinder: the cylinder's",
                            positive=True)  # fmt: skip
    height: float = setting(0.05, "m", "dome: the cap's height below its apex", positive=True,
                            allowed="> 0, <= radius")  # fmt: skip

    def __post_init__(self) -> None:
        check_keys(self, "workpiece.")
        _check(
            "workpiece.height",
            self.height <= self.radius,
            f"must be <= workpiece.radius ({self.radius}), got {self.height}",
        )


class Dome(Shape):
    Params = DomeParams
    p: DomeParams

    def contains_xy(self, x: float, y: float) -> bool:
        c = self.p
        r2 = x * x + y * y
        return r2 < c.radius**2 and math.sqrt(c.radius**2 - r2) - c.radius >= -c.height

    def height(self, x: float, y: float) -> float:
        c = self.p
        return math.sqrt(max(c.radius**2 - x * x - y * y, 0.0)) - c.radius

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        n = np.array([x, y, self.height(x, y) + self.p.radius])
        return n / np.linalg.norm(n)

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.p.radius
        x, y, z = (float(v) for v in p_wp)
        d = np.array([x, y, z + r])
        n = d / np.linalg.norm(d)
        return n * r - np.array([0, 0, r]), n

    def half_extent(self) -> float:
        return self.p.radius

    def mjcf_geoms(self, attrs: str) -> list[str]:
        r = self.p.radius
        return [f'<geom name="wp0" type="sphere" size="{r}" pos="0 0 {-r}" {attrs}/>']

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.p
        rho = math.sqrt(c.radius**2 - (c.radius - c.height) ** 2)
        xs = np.linspace(-rho, rho, n)
        return xs, xs
