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
