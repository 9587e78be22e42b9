"""A part given as a triangle mesh (STL, OBJ, PLY; read with trimesh).

The mesh's own coordinates are the part frame. Only its traced side is kept: the faces whose
normal points to the part frame's +z (the top of a closed part, the whole of an open one,
oriented upwards). Heights come from casting rays along -z; normals are the mesh's *smoothed*
normal (angle-weighted vertex normals, interpolated over each face), so a finely tessellated
smooth part has the normal of the smooth surface it approximates, not the facets'.

Contact in MuJoCo (``workpiece.collision``):

- ``"proxy"`` (default): MuJoCo convexifies a mesh geom, so a non-convex part cannot be one
  geom. Each tick the simulator puts a tangent box (a mocap body) at the point of the mesh
  closest to the probe's ball centre, its face normal the smoothed normal there: the ball
  meets the part where and how the smoothed surface says, whatever the part's shape, and
  the cost does not grow with the triangle count. A sphere on a smooth surface touches it at
  one point, so one tangent plane is the exact local contact geometry as long as concave
  radii exceed the ball's (a ball cannot follow a tighter concave corner anyway).
- ``"facets"``: one convex prism per triangle (exact polyhedral contact). It is what MuJoCo
  itself can do with a non-convex mesh, and slow: every prism is a geom of the broad phase
  (``benchmarks/bench_sim.py`` measures both).
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.surfaces.base import COLLISIONS, PROXY_REACH, Shape, fmt, quat_z_to
from common.validate import PartConfig, PartParams, _check, check_keys, setting

MESH_UNITS = ("m", "mm")

UP_MIN_NZ = 0.02  # a face belongs to the traced side when its normal's z exceeds this
CACHE_SLACK = (0.0003, 0.001)  # m the query may move before the local face set is rebuilt:
# half a median edge within these bounds (a set of about a hundred faces)
MAX_LOCALS = 4  # local face blocks kept per shape
FACET_THICKNESS = 0.004  # m, depth of the "facets" prisms


class MeshData:
    """The traced side of a mesh in the part frame [m], with the indexes the queries use."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, source: str = "") -> None:
        V = np.asarray(vertices, dtype=float)
        F = np.asarray(faces, dtype=np.int64)
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        cr = np.cross(b - a, c - a)
        area2 = np.linalg.norm(cr, axis=1)
        keep = area2 > 1e-18
        fn = np.zeros_like(cr)
        fn[keep] = cr[keep] / area2[keep, None]
        keep &= fn[:, 2] > UP_MIN_NZ
        if not keep.any():
            raise ConfigError(
                "workpiece.file",
                f"{source or 'the mesh'} has no face whose normal points to the part's +z "
                "(the traced side must face up in the mesh's own coordinates)",
            )
        F = F[keep]
        used, F = np.unique(F, return_inverse=True)
        F = F.reshape(-1, 3)
        self.V = V[used]
        self.F = F
        self.face_normals = fn[keep]
        self.vertex_normals = _angle_weighted_normals(self.V, self.F, self.face_normals)
        # per face, its corners' positions and smoothed normals: bary @ corners[f] gives the
        # point and the (unnormalised) normal at once
        self.corners = np.ascontiguousarray(
            np.concatenate([self.V[self.F], self.vertex_normals[self.F]], axis=2)
        )
        self.A = self.V[F[:, 0]]
        self.B = self.V[F[:, 1]]
        self.C = self.V[F[:, 2]]
        self.centroids = (self.A + self.B + self.C) / 3.0
        self.face_radius = np.max(
            np.linalg.norm(np.stack([self.A, self.B, self.C]) - self.centroids, axis=2), axis=0
        )
        self.lo = self.V.min(axis=0)
        self.hi = self.V.max(axis=0)
        edges = np.concatenate([self.B - self.A, self.C - self.B, self.A - self.C])
        self.edge_median = float(np.median(np.linalg.norm(edges, axis=1)))
        self._build_grid()

    @property
    def n_faces(self) -> int:
        return len(self.F)

    # --- a uniform grid over xy: which faces may lie above/below a point -------------------
    def _build_grid(self) -> None:
        span = self.hi[:2] - self.lo[:2]
        cell = max(2.0 * self.edge_median, float(max(span.max(), 1e-6)) / 2048)
        self.cell = cell
        self.nx = int(span[0] / cell) + 1
        self.ny = int(span[1] / cell) + 1
        tri = np.stack([self.A[:, :2], self.B[:, :2], self.C[:, :2]])
        lo = np.floor((tri.min(axis=0) - self.lo[:2]) / cell).astype(np.int64)
        hi = np.floor((tri.max(axis=0) - self.lo[:2]) / cell).astype(np.int64)
        lo = np.clip(lo, 0, [self.nx - 1, self.ny - 1])
        hi = np.clip(hi, 0, [self.nx - 1, self.ny - 1])
        cells, owners = [], []
        sx, sy = hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1]
        for dx in range(int(sx.max()) + 1):
            for dy in range(int(sy.max()) + 1):
                m = (sx >= dx) & (sy >= dy)
                idx = np.flatnonzero(m)
                cells.append((lo[idx, 0] + dx) * self.ny + lo[idx, 1] + dy)
                owners.append(idx)
        cell_ids = np.concatenate(cells)
        face_ids = np.concatenate(owners)
        order = np.argsort(cell_ids, kind="stable")
        self._cell_faces = face_ids[order]
        counts = np.bincount(cell_ids, minlength=self.nx * self.ny)
        self._cell_start = np.concatenate([[0], np.cumsum(counts)])

    def faces_at_xy(self, x: float, y: float) -> np.ndarray:
        ix = int(math.floor((x - self.lo[0]) / self.cell))
        iy = int(math.floor((y - self.lo[1]) / self.cell))
        if ix < 0 or iy < 0 or ix >= self.nx or iy >= self.ny:
            return self._cell_faces[:0]
        k = ix * self.ny + iy
        return self._cell_faces[self._cell_start[k] : self._cell_start[k + 1]]

    def ray_down(self, x: float, y: float) -> tuple[int, np.ndarray] | None:
        """The top face over (x, y) and the barycentric coordinates of the point on it."""
        idx = self.faces_at_xy(x, y)
        if len(idx) == 0:
            return None
        a, b, c = self.A[idx], self.B[idx], self.C[idx]
        # barycentric coordinates in the xy projection
        v0x, v0y = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        v1x, v1y = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
        px, py = x - a[:, 0], y - a[:, 1]
        den = v0x * v1y - v1x * v0y
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (px * v1y - v1x * py) / den
            l2 = (v0x * py - px * v0y) / den
        l0 = 1.0 - l1 - l2
        eps = -1e-9
        hit = (l0 >= eps) & (l1 >= eps) & (l2 >= eps) & (np.abs(den) > 1e-24)
        if not hit.any():
            return None
        z = l0 * a[:, 2] + l1 * b[:, 2] + l2 * c[:, 2]
        z = np.where(hit, z, -np.inf)
        j = int(np.argmax(z))
        return int(idx[j]), np.array([l0[j], l1[j], l2[j]])

    def point_normal(self, face: int, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The point and the smoothed (unit) normal at barycentric ``bary`` of ``face``."""
        qn = bary @ self.corners[face]
        n = qn[3:]
        return qn[:3], n / math.sqrt(float(n @ n))

    # --- closest point in 3-D ---------------------------------------------------------------
    def faces_near(self, p: np.ndarray, reach: float) -> np.ndarray:
        """Faces that may hold a point within ``reach`` of ``p`` (by bounding sphere): those
        of the grid cells the xy disc of that radius overlaps, filtered."""
        x0 = int(math.floor((p[0] - reach - self.lo[0]) / self.cell))
        x1 = int(math.floor((p[0] + reach - self.lo[0]) / self.cell))
        y0 = int(math.floor((p[1] - reach - self.lo[1]) / self.cell))
        y1 = int(math.floor((p[1] + reach - self.lo[1]) / self.cell))
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.nx - 1), min(y1, self.ny - 1)
        if x1 < x0 or y1 < y0:
            return self._cell_faces[:0]
        if (x1 - x0 + 1) * (y1 - y0 + 1) > 4096:  # a query far above a fine mesh: all
            cand = np.arange(len(self.F))
        else:
            st = self._cell_start
            parts = [
                self._cell_faces[st[ix * self.ny + y0] : st[ix * self.ny + y1 + 1]]
                for ix in range(x0, x1 + 1)
            ]
            cand = np.unique(np.concatenate(parts))
        d = self.centroids[cand] - p
        r = reach + self.face_radius[cand]
        return cand[np.einsum("ij,ij->i", d, d) <= r * r]


def _angle_weighted_normals(V: np.ndarray, F: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """Vertex normals weighted by each face's corner angle (independent of how a smooth
    surface was split into triangles)."""
    out = np.zeros_like(V)
    for k in range(3):
        p0 = V[F[:, k]]
        e1 = V[F[:, (k + 1) % 3]] - p0
        e2 = V[F[:, (k + 2) % 3]] - p0
        cosang = np.einsum("ij,ij->i", e1, e2) / (
            np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) + 1e-300
        )
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        np.add.at(out, F[:, k], fn * ang[:, None])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


@functools.lru_cache(maxsize=8)
def _load(
    path: str, unit: str, mtime_ns: int, factors: tuple[float, float, float] = (1.0, 1.0, 1.0)
) -> MeshData:
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds for a bad file
        raise ConfigError("workpiece.file", f"cannot read mesh {path}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ConfigError("workpiece.file", f"{path} holds no triangles")
    scale = {"m": 1.0, "mm": 1e-3}[unit] * np.asarray(factors, dtype=float)
    return MeshData(np.asarray(mesh.vertices) * scale, np.asarray(mesh.faces), source=path)


@dataclass(frozen=True)
class MeshParams(PartParams):
    file: str = setting(
        "", "", "mesh: STL, OBJ or PLY (relative: to the scenario file) in the part's frame",
        allowed="required (mesh)",
    )  # fmt: skip
    unit: str = setting("m", "", "mesh: the file's length unit", choices=MESH_UNITS)
    scale: tuple[float, float, float] = setting(
        (1.0, 1.0, 1.0), "", "mesh: factors on the file's x, y, z about the part frame's "
        "origin (a [world] scale other than the CAD's: a real part of another shape)",
        lo=0.1, hi=10.0,
    )  # fmt: skip
    collision: str = setting(
        "proxy", "", "sine, mesh: MuJoCo contact by a tangent box placed each tick (proxy) "
        "or by the surface's own chords or prisms (facets)", choices=COLLISIONS,
    )  # fmt: skip

    def __post_init__(self) -> None:
        _check("workpiece.file", bool(self.file), "kind 'mesh' needs a file (STL, OBJ, PLY)")
        check_keys(self, "workpiece.")


def load_mesh(cfg: MeshParams) -> MeshData:
    """The mesh of ``cfg.file`` (cached per file, unit and modification time)."""
    path = cfg.file
    if not path:
        raise ConfigError("workpiece.file", "kind 'mesh' needs workpiece.file (STL, OBJ or PLY)")
    if not os.path.isfile(path):
        raise ConfigError("workpiece.file", f"no such mesh file: {path}")
    return _load(str(Path(path).resolve()), cfg.unit, os.stat(path).st_mtime_ns, cfg.scale)


class _Local:
    """The faces near where it was made (the probe moves < 0.1 mm a tick), gathered with
    what the closest-point test needs, so a query is a few numpy operations on small
    contiguous arrays."""

    def __init__(self, mesh: MeshData, centre: np.ndarray, reach: float, faces: np.ndarray):
        self.centre, self.reach, self.faces = centre, reach, faces
        self.last_q: np.ndarray | None = None  # the last answer from this block (on the mesh)
        A, B, C = mesh.A[faces], mesh.B[faces], mesh.C[faces]
        self.A = A
        E0, E1, E2 = B - A, C - A, C - B
        g00 = np.einsum("ij,ij->i", E0, E0)
        g11 = np.einsum("ij,ij->i", E1, E1)
        g22 = np.einsum("ij,ij->i", E2, E2)
        g01 = np.einsum("ij,ij->i", E0, E1)
        det = g00 * g11 - g01 * g01
        # barycentric (v, w) of the projection: rows of the 2x3 pseudo-inverse of [E0 E1]
        M0 = (g11[:, None] * E0 - g01[:, None] * E1) / det[:, None]
        M1 = (g00[:, None] * E1 - g01[:, None] * E0) / det[:, None]
        # one batched product gives every dot product a query needs: with d = p - A,
        # G d = (v, w, d.n, d.E0, d.E1, d.E2)
        self.G = np.ascontiguousarray(np.stack([M0, M1, mesh.face_normals[faces], E0, E1, E2], 1))
        self.g00 = g00
        self.gm = np.stack([g00, g11, g22])  # squared edge lengths: a->b, a->c, b->c
        self.inv = 1.0 / self.gm
        # d_b . E2 = d . E2 - E0 . E2 (d_b = p - B): the third edge's offset
        self.off = np.stack([np.zeros_like(g00), np.zeros_like(g00), np.einsum("ij,ij->i", E0, E2)])

    def closest(self, p: np.ndarray) -> tuple[int, np.ndarray, float]:
        """(face, barycentric coordinates, distance) of the point closest to ``p``: the
        projection where it falls inside a face, else the nearest point of its edges."""
        d = p - self.A
        r = np.einsum("kij,kj->ik", self.G, d)
        v, w, dn = r[0], r[1], r[2]
        inside = (v >= 0.0) & (w >= 0.0) & (v + w <= 1.0)
        # each edge's nearest point at t in [0, 1] along it, and the squared distance to it
        de = r[3:] - self.off
        t = np.minimum(np.maximum(de * self.inv, 0.0), 1.0)
        dd = np.einsum("ij,ij->i", d, d)
        e = dd - t * (2.0 * de - t * self.gm)
        e[2] += self.g00 - 2.0 * r[3]  # the third edge starts at B: |d_b|^2 = |d|^2 - ...
        d2 = np.where(inside, dn * dn, e.min(axis=0))
        j = int(np.argmin(d2))
        if inside[j]:
            bary = np.array([1.0 - v[j] - w[j], v[j], w[j]])
        else:
            k = int(np.argmin(e[:, j]))
            tj = float(t[k, j])
            bary = (
                np.array([1.0 - tj, tj, 0.0]),
                np.array([1.0 - tj, 0.0, tj]),
                np.array([0.0, 1.0 - tj, tj]),
            )[k]
        return int(self.faces[j]), bary, math.sqrt(max(float(d2[j]), 0.0))


class Mesh(Shape):
    """``kind = "mesh"``: the part of ``workpiece.file``."""

    Params = MeshParams
    p: MeshParams

    def __init__(self, cfg: PartConfig) -> None:
        super().__init__(cfg)
        self.mesh = load_mesh(self.p)
        self._locals: list[_Local] = []  # most recent first
        self._miss: tuple[np.ndarray, float] | None = None
        lo, hi = CACHE_SLACK
        self._slack = min(max(0.5 * self.mesh.edge_median, lo), hi)
        self._last: tuple[tuple[float, float, float], np.ndarray, np.ndarray, float] | None = None

    # --- over the part frame's xy ----------------------------------------------------------
    def contains_xy(self, x: float, y: float) -> bool:
        return self.mesh.ray_down(x, y) is not None

    def height(self, x: float, y: float) -> float:
        hit = self.mesh.ray_down(x, y)
        if hit is None:
            return float("nan")
        return float(self.mesh.point_normal(*hit)[0][2])

    def normal_wp(self, x: float, y: float) -> np.ndarray:
        hit = self.mesh.ray_down(x, y)
        if hit is None:
            return np.array([0.0, 0.0, 1.0])
        return self.mesh.point_normal(*hit)[1]

    # --- in 3-D -----------------------------------------------------------------------------
    def closest(self, p_wp: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(point, smoothed normal, distance) of the mesh closest to ``p_wp``; a distance of
        inf when no face lies within ``reach`` [m].

        The faces that can hold the closest point lie within d of p, d the distance to the
        nearest of the last answers (an upper bound); the faces within d + 2 s of where a
        block was made serve every query within s of there whose bound grew by less than s
        (s: ``CACHE_SLACK``; the probe moves < 0.1 mm a tick). A query outside the mesh's
        box by more than ``reach``, or near one that found nothing, is answered at once.
        """
        p = np.asarray(p_wp, dtype=float)
        key = (float(p[0]), float(p[1]), float(p[2]))
        last = self._last
        if last is not None and last[3] <= reach and last[0] == key:
            return last[1], last[2], last[3]
        miss = self._miss  # nothing within miss[1] of miss[0]
        if miss is not None:
            dm = p - miss[0]
            if math.sqrt(float(dm @ dm)) + reach < miss[1]:
                return np.full(3, np.nan), np.array([0.0, 0.0, 1.0]), math.inf
        m = self.mesh
        outside = np.maximum(np.maximum(m.lo - p, p - m.hi), 0.0)  # to the mesh's box
        gap = math.sqrt(float(outside @ outside))
        if gap > reach:
            self._miss = (p.copy(), gap)
            return np.full(3, np.nan), np.array([0.0, 0.0, 1.0]), math.inf
        bound = reach  # any point of the mesh bounds the distance: the blocks' last answers
        for cand in self._locals:
            if cand.last_q is not None:
                dq = p - cand.last_q
                bound = min(bound, math.sqrt(float(dq @ dq)))
        loc = None
        for cand in self._locals:  # callers alternate between a few places (the ball
            # centre, points on the surface): one block each
            dc = p - cand.centre
            if (
                float(dc @ dc) <= self._slack**2
                and bound <= cand.reach + self._slack
                and cand.reach <= 2.0 * bound + self._slack  # not a far query's large block
            ):
                loc = cand
                break
        if loc is None:
            faces = m.faces_near(p, bound + 2 * self._slack)
            if len(faces) == 0:  # nothing within that: nor, for a while, near here
                self._miss = (p.copy(), bound + 2 * self._slack)
                return np.full(3, np.nan), np.array([0.0, 0.0, 1.0]), math.inf
            loc = _Local(m, p.copy(), bound, faces)
            self._locals = [loc, *self._locals[: MAX_LOCALS - 1]]
        face, bary, dist = loc.closest(p)
        if dist > reach:
            self._miss = (p.copy(), dist)
            return np.full(3, np.nan), np.array([0.0, 0.0, 1.0]), math.inf
        qf, n = m.point_normal(face, bary)
        # the foot of p on the plane through that point normal to the smoothed normal: a
        # sphere centred at p touches the smooth surface there (the facet's own closest point
        # lies up to the square root of the facet sag aside: ~10 um on a 0.5 mm
        # tessellation), and it is where the contact proxy, that plane, touches the ball
        dn = float((p - qf) @ n)
        q = p - dn * n
        loc.last_q = qf
        self._last = (key, q, n, dist)
        return q, n, dist

    def closest_point_normal_wp(self, p_wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        reach = 0.05
        while True:
            q, n, dist = self.closest(p_wp, reach)
            if math.isfinite(dist):
                return q, n
            if reach > 4.0 * float(np.linalg.norm(self.mesh.hi - self.mesh.lo)) + 1.0:
                raise ValueError("closest point query on an empty mesh")  # pragma: no cover
            reach *= 4.0

    def contact_proxy(
        self, ball_wp: np.ndarray, ball_radius: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, quaternion w x y z), part frame, of the tangent box under the ball (its
        z axis the smoothed normal at the closest point), or None (park it)."""
        q, n, dist = self.closest(ball_wp, ball_radius + PROXY_REACH)  # (a miss is kept)
        if not math.isfinite(dist):
            return None
        return q, quat_z_to(n)

    def half_extent(self) -> float:
        m = self.mesh
        return float(max(np.abs(m.lo[:2]).max(), np.abs(m.hi[:2]).max()))

    def mjcf_assets(self) -> list[str]:
        if self.p.collision != "facets":
            return []
        m, out = self.mesh, []
        for i in range(m.n_faces):
            top = np.stack([m.A[i], m.B[i], m.C[i]])
            prism = np.concatenate([top, top - m.face_normals[i] * FACET_THICKNESS])
            out.append(f'<mesh name="wpf{i}" vertex="{fmt(prism.ravel())}"/>')
        return out

    def mjcf_geoms(self, attrs: str) -> list[str]:
        if self.p.collision != "facets":
            return []
        return [
            f'<geom name="wp{i}" type="mesh" mesh="wpf{i}" {attrs}/>'
            for i in range(self.mesh.n_faces)
        ]

    def mesh_axes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        m = self.mesh
        return np.linspace(m.lo[0], m.hi[0], n), np.linspace(m.lo[1], m.hi[1], n)

    def display_mesh(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return self.mesh.V.copy(), self.mesh.F.astype(np.uint32)
