"""The interface every kind of surface implements (in its own workpiece frame W: z up, the
surface's top at the origin)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from common.config import WorkpieceConfig


def fmt(v: np.ndarray | list[float] | tuple[float, ...]) -> str:
    """Numbers for MJCF attributes, at full precision."""
    return " ".join(f"{float(x):.17g}" for x in v)


class Shape(ABC):
    """One kind of surface with its parameters (``cfg``)."""

    def __init__(self, cfg: WorkpieceConfig) -> None:
        self.cfg = cfg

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
    has_proxy: bool = False  # whether the simulator must place a contact proxy each tick
    PROXY_BODY = "wp_proxy"  # the mocap body of the proxy (mjcf_world_bodies names it so)

    def mjcf_assets(self) -> list[str]:
        """MuJoCo ``<asset>`` elements the geoms need (meshes)."""
        return []

    def mjcf_world_bodies(self, attrs: str) -> list[str]:
        """MuJoCo bodies outside the part's own body (a mocap contact proxy)."""
        return []

    def contact_proxy(
        self, ball_wp: np.ndarray, ball_radius: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, quaternion w x y z), part frame, of the contact proxy for a ball centred
        at ``ball_wp``, or None to park it out of reach (kinds with ``has_proxy`` only)."""
        return None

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
