"""A smooth bump or dent on any kind of surface (``workpiece.bump``, mostly a ``[world]`` key:
the real part carries a feature its CAD has not).

The bump raises the surface along the part frame's z by ``height * w(r)`` around its centre
``(x, y)``, with ``w(r) = (1 + cos(pi r / radius)) / 2`` inside ``radius`` and 0 outside: a
raised (``height > 0``) or sunk (``< 0``) patch whose height and slope both blend into the
surface at its rim. Its steepest slope is ``pi |height| / (2 radius)`` and its tightest
radius of curvature ``2 radius^2 / (pi^2 |height|)`` (at the top of a bump, the bottom of a
dent: a ball of a larger radius cannot follow a dent).

Contact in MuJoCo goes through the tangent-box proxy of ``common.surfaces.base`` (the part
has no geoms of its own then, as a sine or mesh part in proxy mode), placed at the closest
point of the bumped surface: a few Gauss-Newton steps on the height field from the kind's
own closest point.
"""

from __future__ import annotations

import math

import numpy as np

from common.surfaces.base import Shape
from common.validate import PartConfig

NEWTON_STEPS = 30
NEWTON_TOL = 1e-11  # m
MIN_NZ = 1e-3  # the kind's normal this near the horizontal: its side, where no bump goes


class Bumped(Shape):
    """``inner`` (a kind's shape) with the bump ``(x, y, height, radius)`` [m] on it."""

    def __init__(self, inner: Shape, bump: tuple[float, float, float, float]) -> None:
        self.inner = inner
        self.cfg: PartConfig = inner.cfg
        self.p = inner.p
        self.cx, self.cy, self.h, self.radius = (float(v) for v in bump)

    # --- the bump alone ----------------------------------------------------------------------
    def bump_height(self, x: float, y: float) -> float:
        r = math.hypot(x - self.cx, y - self.cy)
        if r >= self.radius:
            return 0.0
        return 0.5 * self.h * (1.0 + math.cos(math.pi * r / self.radius))

    def bump_gradient(self, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - self.cx, y - self.cy
        r = math.hypot(dx, dy)
        if r >= self.radius or r == 0.0:
            return 0.0, 0.0
        k = math.pi / self.radius
        dw = -0.5 * self.h * k * math.sin(k * r) / r
        return dw * dx, dw * dy

    # --- the Shape interface -----------------------------------------------------------------
    def contains_xy(self, x: float, y: float) -> bool:
        return self.inner.contains_xy(x, y)

    def height(self, x: float, y: float) -> float:
        return self.inner.height(x, y) + self.bump_height(x, y)

    def _gradient(self, x: float, y: float) -> tuple[float, float]:
        """The surface's slope (dz/dx, dz/dy): the kind's (from its normal) plus the bump's."""
        n = self.inner.normal_wp(x, y)
        bx, by = self.bump_gradient(x, y)
        nz = max(float(n[2]), MIN_NZ)
        return -float(n[0]) / nz + bx, -float(n[1]) / nz + by

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        gx, gy = self._gradient(x, y)
        n = np.array([-gx, -gy, 1.0])
        return n / np.linalg.norm(n)

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(p_wp, dtype=float)
        q0, n0 = self.inner.closest_point_normal_wp(p)
        u, v = float(q0[0]), float(q0[1])
        reach = float(np.linalg.norm(p - q0)) + self.radius
        if math.hypot(u - self.cx, v - self.cy) > reach or float(n0[2]) < MIN_NZ:
            return q0, n0  # the bump is out of the way (or this is the part's side)
        for _ in range(NEWTON_STEPS):  # min over (u, v) of |(u, v, h(u, v)) - p|^2
            z = self.height(u, v)
            gx, gy = self._gradient(u, v)
            r0, r1, r2 = u - p[0], v - p[1], z - p[2]
            # Gauss-Newton: (J^T J) step = -J^T r, J = [[1, 0], [0, 1], [gx, gy]]
            a, b, c = 1.0 + gx * gx, gx * gy, 1.0 + gy * gy
            e, f = r0 + gx * r2, r1 + gy * r2
            det = a * c - b * b
            du, dv = -(c * e - b * f) / det, -(a * f - b * e) / det
            u, v = u + du, v + dv
            if abs(du) + abs(dv) < NEWTON_TOL:
                break
        return np.array([u, v, self.height(u, v)]), self.normal_wp(u, v)

    def half_extent(self) -> float:
        return self.inner.half_extent()

    @property
    def has_proxy(self) -> bool:
        return True

    def mjcf_geoms(self, attrs: str) -> list[str]:
        """None: the proxy carries the contact (as for a sine or mesh part in proxy mode)."""
        return []

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.mesh_axes(n)
