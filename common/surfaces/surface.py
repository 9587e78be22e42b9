"""A part's surface placed in the robot's base frame: its kind's shape (``height(x, y)``
and the outward unit normal over the workpiece frame W, z up, the top at the origin) and
the pose of W (``position``, roll-pitch-yaw ``rpy``).

The planner and the controller build it from ``[workpiece]`` (the nominal part); the
simulator and the ground truth from ``[world]`` merged over it (the part as it is).
"""

from __future__ import annotations

import numpy as np

from common.errors import PathError
from common.geometry import rpy_to_matrix
from common.surfaces.registry import make_shape
from common.validate import PartConfig


class Surface:
    """The nominal surface of a workpiece, in the workpiece frame and in the base frame: the
    kind's :class:`~common.surfaces.Shape` (``common/surfaces``) placed by the pose."""

    def __init__(self, cfg: PartConfig) -> None:
        self.cfg = cfg
        self.kind = cfg.kind
        self.shape = make_shape(cfg)
        self.R_base_wp = rpy_to_matrix(cfg.rpy)
        self.p_base_wp = np.asarray(cfg.position, dtype=float)
        # the shape's own methods, bound once (the estimator calls them every tick)
        self.contains_xy = self.shape.contains_xy
        self.height = self.shape.height
        self.normal_wp = self.shape.normal_wp
        self.closest_point_normal_wp = self.shape.closest_point_normal_wp

    # --- workpiece frame -------------------------------------------------------------------
    def extent_base(self, n: int = 25) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) corners [m] of the base-frame box around the top surface, from an
        n x n grid of its points (any kind of surface)."""
        half = self.shape.half_extent()
        pts = [
            self.to_base(np.array([x, y, self.height(x, y)]))
            for x in np.linspace(-half, half, n)
            for y in np.linspace(-half, half, n)
            if self.contains_xy(x, y)
        ]
        arr = np.array(pts) if pts else self.p_base_wp[None, :]
        return arr.min(axis=0), arr.max(axis=0)

    def project_wp(self, x: float, y: float) -> np.ndarray:
        """The surface point above/below (x, y) along the workpiece -z, workpiece frame."""
        if not self.contains_xy(x, y):
            raise PathError(
                f"path point ({x:.4f}, {y:.4f}) m of the workpiece frame is off the "
                f"{self.kind} surface"
            )
        return np.array([x, y, self.height(x, y)])

    # --- base frame ------------------------------------------------------------------------
    def to_base(self, p_wp: np.ndarray) -> np.ndarray:
        return self.p_base_wp + self.R_base_wp @ p_wp

    def to_wp(self, p_base: np.ndarray) -> np.ndarray:
        return self.R_base_wp.T @ (np.asarray(p_base, dtype=float) - self.p_base_wp)

    def normal_base_at(self, p_base: np.ndarray) -> np.ndarray:
        """Outward unit normal [base frame] at the surface point nearest above/below p_base."""
        p = self.to_wp(p_base)
        return self.R_base_wp @ self.normal_wp(p[0], p[1])
