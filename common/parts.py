"""The example CAD parts the built-in scenarios trace, made reproducibly (numpy + trimesh).

``python -m common.parts [DIR]`` writes them (default: ``common/scenarios/parts``):

- ``panel.stl``: a doubly curved panel (a car-door skin), a closed 3 mm slab, binary STL;
- ``blade.obj``: a twisted, cambered strip (a blade's pressure side), an open sheet, OBJ;
- ``fillet.ply``: a floor rising through a concave 25 mm fillet into a 30 deg ramp, a
  closed block, binary PLY;
- :func:`tessellated_dome` (not written by default): a spherical cap as triangles of a given
  edge length, for checking the mesh pipeline against the analytic dome.

Every part's own frame is its part frame: the traced side faces +z, the top near z = 0.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

PARTS_DIR = Path(__file__).parent / "scenarios" / "parts"


def grid_faces(nu: int, nv: int, flip: bool = False) -> np.ndarray:
    """Two triangles per cell of an nu x nv vertex grid (index i * nv + j), counter-clockwise
    seen from +z when u runs along x and v along y."""
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return faces[:, ::-1] if flip else faces


def _solid(top: np.ndarray, bottom: np.ndarray, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed solid: the top grid surface, the bottom grid (facing down) and the four side
    walls between their boundaries."""
    n = nu * nv
    V = np.concatenate([top, bottom])
    faces = [grid_faces(nu, nv), grid_faces(nu, nv, flip=True) + n]
    idx = np.arange(n).reshape(nu, nv)
    # the boundary loop, counter-clockwise seen from +z
    loop = np.concatenate([idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]])
    for i0, i1 in zip(loop, np.roll(loop, -1)):
        faces.append(np.array([[i0, i0 + n, i1], [i1, i0 + n, i1 + n]]))
    return V, np.concatenate(faces)


def panel(step: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """240 x 180 mm, radii 0.5 m along x and 0.9 m along y, a 3 mm slab (closed)."""
    lx, ly, rx, ry = 0.24, 0.18, 0.5, 0.9
    us = np.linspace(-lx / 2, lx / 2, int(round(lx / step)) + 1)
    vs = np.linspace(-ly / 2, ly / 2, int(round(ly / step)) + 1)
    U, Vv = np.meshgrid(us, vs, indexing="ij")
    Z = (np.sqrt(rx**2 - U**2) - rx) + (np.sqrt(ry**2 - Vv**2) - ry)
    top = np.stack([U.ravel(), Vv.ravel(), Z.ravel()], 1)
    return _solid(top, top - np.array([0.0, 0.0, 0.003]), len(us), len(vs))


def blade(step_u: float = 0.002, step_v: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """200 mm long (x), 50 mm chord (y), twisted by +-15 deg about x along its length and
    cambered across the chord (radius 0.1 m): an open sheet."""
    length, chord, twist, radius = 0.20, 0.05, math.radians(15.0), 0.10
    us = np.linspace(-length / 2, length / 2, int(round(length / step_u)) + 1)
    vs = np.linspace(-chord / 2, chord / 2, int(round(chord / step_v)) + 1)
    U, Vv = np.meshgrid(us, vs, indexing="ij")
    th = twist * U / (length / 2)
    zl = np.sqrt(radius**2 - Vv**2) - radius
    Y = Vv * np.cos(th) - zl * np.sin(th)
    Z = Vv * np.sin(th) + zl * np.cos(th)
    V = np.stack([U.ravel(), Y.ravel(), Z.ravel()], 1)
    return V, grid_faces(len(us), len(vs))


FILLET_RADIUS = 0.025  # m
FILLET_RAMP_DEG = 30.0


def fillet_profile(step_flat: float = 0.002, step_arc: float = 0.00025) -> np.ndarray:
    """(x, z) of the top profile: floor (x <= 0), concave arc, straight ramp."""
    r, ang = FILLET_RADIUS, math.radians(FILLET_RAMP_DEG)
    floor = np.linspace(-0.07, 0.0, int(round(0.07 / step_flat)) + 1)[:-1]
    phi = np.linspace(0.0, ang, int(round(r * ang / step_arc)) + 1)
    arc_x, arc_z = r * np.sin(phi), r - r * np.cos(phi)
    ramp_len = 0.05
    s = np.linspace(0.0, ramp_len, int(round(ramp_len / step_flat)) + 1)[1:]
    ramp_x = arc_x[-1] + s * math.cos(ang)
    ramp_z = arc_z[-1] + s * math.sin(ang)
    x = np.concatenate([floor, arc_x, ramp_x])
    z = np.concatenate([np.zeros_like(floor), arc_z, ramp_z])
    return np.stack([x, z], 1)


def fillet_height(x: float) -> float:
    """The analytic top profile (tests)."""
    r, ang = FILLET_RADIUS, math.radians(FILLET_RAMP_DEG)
    if x <= 0:
        return 0.0
    x_end = r * math.sin(ang)
    if x <= x_end:
        return r - math.sqrt(r * r - x * x)
    return r - r * math.cos(ang) + (x - x_end) * math.tan(ang)


def fillet(step_y: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """The profile extruded 80 mm along y on a block down to z = -20 mm (closed)."""
    prof = fillet_profile()
    width, depth = 0.08, -0.02
    ys = np.linspace(-width / 2, width / 2, int(round(width / step_y)) + 1)
    nu, nv = len(prof), len(ys)
    X = np.repeat(prof[:, 0], nv)
    Z = np.repeat(prof[:, 1], nv)
    Y = np.tile(ys, nu)
    top = np.stack([X, Y, Z], 1)
    bottom = np.stack([X, Y, np.full_like(X, depth)], 1)
    return _solid(top, bottom, nu, nv)


def tessellated_dome(
    radius: float = 0.15, height: float = 0.05, edge: float = 0.0005
) -> tuple[np.ndarray, np.ndarray]:
    """A spherical cap (apex at the origin) as a triangulated grid in xy projected onto the
    sphere, cells of ``edge`` [m]; triangles outside the cap's rim are left out."""
    rho = math.sqrt(radius**2 - (radius - height) ** 2)
    n = int(math.ceil(2 * rho / edge))
    xs = np.linspace(-rho, rho, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    R2 = np.minimum(X**2 + Y**2, rho**2)
    Z = np.sqrt(radius**2 - R2) - radius
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    F = grid_faces(n + 1, n + 1)
    inside = (X**2 + Y**2 <= rho**2).ravel()
    F = F[inside[F].all(axis=1)]
    return V, F


def write(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    import trimesh

    mesh = trimesh.Trimesh(vertices=V, faces=F, process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    log.info("%s: %d triangles, watertight %s", path, len(F), mesh.is_watertight)


PARTS = {"panel.stl": panel, "blade.obj": blade, "fillet.ply": fillet}


def main(out: Path = PARTS_DIR) -> None:
    for name, make in PARTS.items():
        write(out / name, *make())


if __name__ == "__main__":  # pragma: no cover
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="?", type=Path, default=PARTS_DIR)
    main(ap.parse_args().out)
