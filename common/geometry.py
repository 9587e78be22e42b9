"""Rotation and small-vector helpers (numpy only): roll-pitch-yaw, quaternions, cross
products and angles at the cost the 1 kHz loop can afford."""

from __future__ import annotations

import math

import numpy as np


def rpy_to_matrix(rpy: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the URDF convention."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_quat_wxyz(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    m = rot
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~10x more on the 1 kHz path)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def perpendicular_basis(a: np.ndarray) -> np.ndarray:
    """3x2: two orthonormal vectors perpendicular to the unit vector ``a`` (the tilts of a
    probe axis, or the tangent plane of a normal)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    if abs(a0) < 0.9:  # b1 = a x e_x
        u0, u1, u2 = 0.0, a2, -a1
    else:  # b1 = a x e_y
        u0, u1, u2 = -a2, 0.0, a0
    s = 1.0 / math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 * s, u1 * s, u2 * s
    v0, v1, v2 = a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0  # a x b1
    return np.array([[u0, v0], [u1, v1], [u2, v2]])


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x: skew(v) @ w == v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def norm3(a: np.ndarray) -> float:
    return math.sqrt(float(a[0]) ** 2 + float(a[1]) ** 2 + float(a[2]) ** 2)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors [deg], robust near 0 and 180."""
    return math.degrees(
        math.atan2(norm3(cross3(a, b)), float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2]))
    )


def matrix_to_rpy(rot: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw [rad] of R = Rz(yaw) Ry(pitch) Rx(roll) (inverse of rpy_to_matrix)."""
    pitch = math.asin(max(min(-float(rot[2, 0]), 1.0), -1.0))
    roll = math.atan2(float(rot[2, 1]), float(rot[2, 2]))
    yaw = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
    return roll, pitch, yaw


def capped(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to the norm ``limit`` if it is longer (direction kept)."""
    speed = norm3(v)
    if speed > limit:
        return v * (limit / speed)
    return v
