"""A sine-wave surface z = amplitude sin(2 pi x / wavelength) over ``size`` = [lx, ly].

MuJoCo collides spheres with convex shapes only, and a height field chattered
(docs/design.md). Two contact models (``collision``):

- ``"proxy"`` (default): a tangent box (mocap) placed each tick at the analytic surface's
  point closest to the ball, its face normal the analytic normal: the exact local contact
  geometry (the ball radius is far below the crests' radius of curvature).
- ``"facets"``: a row of tangent boxes whose top faces are chords (:func:`sine_facets`).
  At 50 mm/s and above the light ball, crossing two or three short facets at once, lost
  contact for a tick every ~23 ms and then sank half a millimetre into a dozen facets'
  edges (sine_surface at 50 mm/s: 82 ticks without contact, force error RMS 0.68 N).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_quat_wxyz, rpy_to_matrix
from common.surfaces.base import COLLISIONS, Shape, fmt
from common.validate import PartParams, Vec2, check_keys, setting

MAX_FACET_LENGTH = 0.0005  # m: corners on both sides of the contact patch average out


@dataclass(frozen=True)
class Facet:
    """One flat piece of a tessellated surface, in the workpiece frame."""

    center: np.ndarray  # box centre
    quat: np.ndarray  # w x y z
    half: np.ndarray  # half sizes


@dataclass(frozen=True)
class SineParams(PartParams):
    size: Vec2 = setting((0.20, 0.20), "m", "sine: its [lx, ly]", positive=True)
    amplitude: float = setting(0.004, "m", "sine: z = amplitude sin(2 pi x / wavelength)",
                               positive=True)  # fmt: skip
    wavelength: float = setting(0.08, "m", "sine: along the part frame's x", positive=True)
    collision: str = setting(
        "proxy", "", "sine, mesh: MuJoCo contact by a tangent box placed each tick (proxy) "
        "or by the surface's own chords or prisms (facets)", choices=COLLISIONS,
    )  # fmt: skip
    facet_deg: float = setting(0.4, "deg", "sine, facets: max normal turn per facet",
                               lo=0.05, hi=5.0)  # fmt: skip

    def __post_init__(self) -> None:
        check_keys(self, "workpiece.")


def sine_facets(cfg: SineParams, thickness: float = 0.01) -> list[Facet]:
    """Tangent boxes whose top faces are chords of z = A sin(2 pi x / L).

    Breakpoints are placed so that the tangent's direction varies by at most
    ``cfg.facet_deg`` within a facet, and facets are at most ``MAX_FACET_LENGTH`` long; a
    chord's normal then deviates from the analytic normal by at most that much.
    """
    a, lam = cfg.amplitude, cfg.wavelength
    k = 2 * math.pi / lam
    lx, ly = cfg.size
    step = math.radians(cfg.facet_deg)
    xs = [-lx / 2]
    fine = np.linspace(-lx / 2, lx / 2, 200001)
    theta = np.arctan(a * k * np.cos(k * fine))
    lo = hi = theta[0]
    for x, th in zip(fine[1:], theta[1:]):
        lo, hi = min(lo, th), max(hi, th)
        if hi - lo >= step or x - xs[-1] >= MAX_FACET_LENGTH:
            xs.append(float(x))
            lo = hi = th
    if xs[-1] < lx / 2:
        xs.append(lx / 2)
    facets = []
    ext = 5e-5  # overlap so neighbouring faces leave no seam
    for x0, x1 in zip(xs[:-1], xs[1:]):
        z0, z1 = a * math.sin(k * x0), a * math.sin(k * x1)
        ang = math.atan2(z1 - z0, x1 - x0)
        length = math.hypot(x1 - x0, z1 - z0)
        normal = np.array([-math.sin(ang), 0.0, math.cos(ang)])
        mid = np.array([(x0 + x1) / 2, 0.0, (z0 + z1) / 2])
        center = mid - normal * thickness / 2
        rot = rpy_to_matrix((0.0, -ang, 0.0))
        facets.append(
            Facet(
                center,
                matrix_to_quat_wxyz(rot),
                np.array([length / 2 + ext, ly / 2, thickness / 2]),
            )
        )
    return facets


class Sine(Shape):
    Params = SineParams
    p: SineParams

    def contains_xy(self, x: float, y: float) -> bool:
        return abs(x) <= self.p.size[0] / 2 and abs(y) <= self.p.size[1] / 2

    def height(self, x: float, y: float) -> float:
        c = self.p
        return c.amplitude * math.sin(2 * math.pi * x / c.wavelength)

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        c = self.p
        k = 2 * math.pi / c.wavelength
        n = np.array([-c.amplitude * k * math.cos(k * x), 0.0, 1.0])
        return n / np.linalg.norm(n)

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A few Newton steps on the squared distance along x."""
        c = self.p
        x, y, z = (float(v) for v in p_wp)
        k = 2 * math.pi / c.wavelength
        a = c.amplitude
        u = x
        for _ in range(20):
            f = a * math.sin(k * u)
            fp = a * k * math.cos(k * u)
            fpp = -a * k * k * math.sin(k * u)
            g = (u - x) + (f - z) * fp
            gp = 1 + fp * fp + (f - z) * fpp
            step = g / gp
            u -= step
            if abs(step) < 1e-13:
                break
        return np.array([u, y, a * math.sin(k * u)]), self.normal_wp(u, y)

    def half_extent(self) -> float:
        return max(self.p.size[0], self.p.size[1]) / 2

    def mjcf_geoms(self, attrs: str) -> list[str]:
        if self.has_proxy:
            return []
        return [
            f'<geom name="wp{i}" type="box" size="{fmt(f.half)}" pos="{fmt(f.center)}" '
            f'quat="{fmt(f.quat)}" {attrs}/>'
            for i, f in enumerate(sine_facets(self.p))
        ]

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.p
        xs = np.linspace(-c.size[0] / 2, c.size[0] / 2, n)
        return xs, np.linspace(-c.size[1] / 2, c.size[1] / 2, max(n // 3, 2))
