"""The interface every kind of surface implements (in its own workpiece frame W: z up, the
surface's top at the origin)."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from common.validate import PartConfig, PartParams

COLLISIONS = ("proxy", "facets")  # MuJoCo contact of the kinds that offer both
PROXY_HALF = (0.012, 0.012, 0.004)  # m, the tangent box's half sizes (ball radius <= 30 mm)
PROXY_REACH = 0.012  # m beyond the ball radius: farther than this, the proxy is parked
PARK_DEPTH = 1.0  # m below the part: where a parked proxy waits


def fmt(v: np.ndarray | list[float] | tuple[float, ...]) -> str:
    """Numbers for MJCF attributes, at full precision."""
    return " ".join(f"{float(x):.17g}" for x in v)


class Shape(ABC):
    """One kind of surface: ``cfg`` the whole part, ``p`` its kind's own keys (``Params``)."""

    Params: type[PartParams] = PartParams  # the kind's keys of the [workpiece] table

    def __init__(self, cfg: PartConfig) -> None:
        self.cfg = cfg
        assert isinstance(cfg.params, self.Params), (type(cfg.params), self.Params)
        self.p = cfg.params

    @abstractmethod
    def contains_xy(self, x: float, y: float) -> bool:
        """Whether (x, y) lies on the traceable top surface."""

    @abstractmethod
    def height(self, x: float, y: float) -> float:
        """Surface z [m] at (x, y)."""

    @abstractmethod
    def normal_wp(self, x: float, y: float) -> np.ndarray:
        """Outward unit normal at (x, y, height(x, y))."""

    @abstractmethod
    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface point to ``p_wp`` (near the surface) and its outward normal."""

    @abstractmethod
    def half_extent(self) -> float:
        """Half the side [m] of a square of the xy plane that holds the whole surface."""

    @abstractmethod
    def mjcf_geoms(self, attrs: str) -> list[str]:
        """MuJoCo ``<geom>`` elements of the part in its own frame; ``attrs``: the contact
        attributes every geom carries (contype, friction, rgba)."""

    @abstractmethod
    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Grid lines (xs, ys) the dashboard meshes the surface on (points off the surface
        are dropped)."""

    # --- optional parts of the simulated model ---------------------------------------------
    @property
    def has_proxy(self) -> bool:
        """Whether the simulator places a contact proxy each tick: the kinds with a
        ``collision`` key (sine, mesh) offer it as "proxy", the primitives collide as geoms."""
        return getattr(self.p, "collision", None) == "proxy"

    PROXY_BODY = "wp_proxy"  # the mocap body of the proxy (mjcf_world_bodies names it so)

    def mjcf_assets(self) -> list[str]:
        """MuJoCo ``<asset>`` elements the geoms need (meshes)."""
        return []

    def mjcf_world_bodies(self, attrs: str) -> list[str]:
        """MuJoCo bodies outside the part's own body: the mocap contact proxy (a tangent box,
        its top face at the body's origin) of a kind with ``has_proxy``."""
        if not self.has_proxy:
            return []
        hx, hy, hz = PROXY_HALF
        return [
            f'<body name="{self.PROXY_BODY}" mocap="true" pos="0 0 {-PARK_DEPTH}">'
            f'<geom name="{self.PROXY_BODY}" type="box" size="{hx} {hy} {hz}" pos="0 0 {-hz}" '
            f"{attrs}/></body>"
        ]

    def contact_proxy(
        self, ball_wp: np.ndarray, ball_radius: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, quaternion w x y z), part frame, of the contact proxy for a ball centred
        at ``ball_wp``: the tangent plane at the closest surface point, its normal the
        surface's there; None (park it) beyond the part's edge or out of reach. A sphere on a
        smooth surface touches it at one point, so the tangent plane is the exact local
        contact geometry while concave radii exceed the ball's."""
        q, n = self.closest_point_normal_wp(ball_wp)
        if not self.contains_xy(float(q[0]), float(q[1])):
            return None
        if float(np.linalg.norm(np.asarray(ball_wp) - q)) > ball_radius + PROXY_REACH:
            return None
        return q, quat_z_to(n)

    def display_mesh(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (part frame) and triangles the dashboard and the report draw: the
        surface over the :meth:`mesh_axes` grid (cells off the surface are left out)."""
        xs, ys = self.mesh_axes(n)
        nx = len(xs)
        pts = np.zeros((len(ys) * nx, 3))
        inside = np.zeros(len(pts), dtype=bool)
        for j, y in enumerate(ys):
            for i, x in enumerate(xs):
                k = j * nx + i
                pts[k, :2] = (x, y)
                if self.contains_xy(x, y):
                    inside[k] = True
                    pts[k, 2] = self.height(x, y)
        tris = []
        for j in range(len(ys) - 1):
            for i in range(nx - 1):
                a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
                for tri in ((a, b, d), (a, d, c)):
                    if inside[list(tri)].all():
                        tris.append(tri)
        return pts, np.array(tris, dtype=np.uint32).reshape(-1, 3)


def quat_z_to(n: np.ndarray) -> np.ndarray:
    """The shortest rotation (w, x, y, z) that turns +z onto the unit vector ``n`` (the
    traced side faces up: n_z > 0, far from the antipode)."""
    nx, ny, nz = float(n[0]), float(n[1]), float(n[2])
    w = 1.0 + nz
    s = 1.0 / math.sqrt(w * w + nx * nx + ny * ny)
    return np.array([w * s, -ny * s, nx * s, 0.0])
