"""Every registered kind of surface gets every core test (common/surfaces)."""

from __future__ import annotations

import functools
import math
import tempfile
from pathlib import Path

import mujoco
import numpy as np
import pytest

from common.config import WorkpieceConfig
from common.surfaces import REGISTRY, Surface, make_shape
from dashboards.live import workpiece_mesh
from services.robot_sim.model import workpiece_geoms

KINDS = sorted(REGISTRY)
MESH_EDGE = 0.002  # m: kind "mesh" is the default dome tessellated at this edge length
# a mesh's normal is its smoothed one, not its facets' (the facet angle here: 0.8 deg)
NORMAL_TOL = {"mesh": 0.01}
POINT_TOL = {"mesh": 5e-5}


@functools.cache
def _mesh_file(collision: str = "proxy") -> str:
    from common import parts

    path = Path(tempfile.mkdtemp(prefix="forcetrace-surfaces-")) / "dome.ply"
    edge = MESH_EDGE if collision == "proxy" else 0.006  # facets: one geom per triangle
    parts.write(path, *parts.tessellated_dome(0.15, 0.05, edge))
    return str(path)


def _cfg(kind: str, **kw) -> WorkpieceConfig:  # type: ignore[no-untyped-def]
    if kind == "mesh":
        kw.setdefault("file", _mesh_file(kw.get("collision", "proxy")))
    kw.setdefault("position", (0.5, 0.1, 0.2))
    kw.setdefault("rpy", (0.1, -0.2, 0.3))
    return WorkpieceConfig.make(kind=kind, **kw)


def _samples(surface: Surface, n: int = 15) -> list[tuple[float, float]]:
    h = surface.shape.half_extent()
    return [
        (x, y)
        for x in np.linspace(-0.9 * h, 0.9 * h, n)
        for y in np.linspace(-0.9 * h, 0.9 * h, n)
        if surface.contains_xy(x, y)
    ]


def test_the_registry_is_the_list_of_kinds() -> None:
    """The registry is the one list: the config refuses any other kind, naming them all."""
    with pytest.raises(Exception, match="workpiece.kind") as info:
        WorkpieceConfig(kind="torus")
    assert f"known: {', '.join(REGISTRY)}" in str(info.value)


@pytest.mark.parametrize("kind", KINDS)
def test_normal_is_the_unit_normal_of_the_height_field(kind: str) -> None:
    s = Surface(_cfg(kind))
    pts = _samples(s)
    assert len(pts) > 20
    e = 1e-6
    for x, y in pts:
        n = s.normal_wp(x, y)
        assert abs(np.linalg.norm(n) - 1) < 1e-12 and n[2] > 0
        dzdx = (s.height(x + e, y) - s.height(x - e, y)) / (2 * e)
        dzdy = (s.height(x, y + e) - s.height(x, y - e)) / (2 * e)
        g = np.array([-dzdx, -dzdy, 1.0])
        assert np.allclose(n, g / np.linalg.norm(g), atol=NORMAL_TOL.get(kind, 1e-6))


@pytest.mark.parametrize("kind", KINDS)
def test_closest_point_recovers_a_point_offset_along_the_normal(kind: str) -> None:
    s = Surface(_cfg(kind))
    for x, y in _samples(s, 9):
        p = np.array([x, y, s.height(x, y)])
        n = s.normal_wp(x, y)
        for d in (-0.002, 0.0, 0.003):
            q, nq = s.closest_point_normal_wp(p + d * n)
            assert np.allclose(q, p, atol=POINT_TOL.get(kind, 1e-9))
            assert np.allclose(nq, n, atol=1e-3 if kind == "mesh" else 1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_mujoco_geoms_put_the_surface_where_the_model_says(kind: str) -> None:
    """Rays cast down onto the compiled geoms hit the analytic height (sine: facets within
    its facet tolerance)."""
    facets = {"collision": "facets"} if "collision" in REGISTRY[kind].Params.keys() else {}
    cfg = _cfg(kind, position=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), **facets)
    geoms = "\n".join(workpiece_geoms(cfg))
    assets = "\n".join(make_shape(cfg).mjcf_assets())
    model = mujoco.MjModel.from_xml_string(
        f"<mujoco><asset>{assets}</asset><worldbody>{geoms}</worldbody></mujoco>"
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    s = Surface(cfg)
    geomid = np.zeros(1, dtype=np.int32)
    tol = 1e-9 if kind != "sine" else 2e-5
    for x, y in _samples(s, 7):
        x, y = x + 1.234e-4, y + 0.987e-4  # off the mesh's vertices and edges
        dist = mujoco.mj_ray(
            model, data, np.array([x, y, 0.5]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid
        )
        assert dist > 0, (kind, x, y)
        assert abs((0.5 - dist) - s.height(x, y)) < tol, (kind, x, y)


@pytest.mark.parametrize("kind", KINDS)
def test_dashboard_mesh_and_extent_cover_the_surface(kind: str) -> None:
    s = Surface(_cfg(kind))
    verts, tris = workpiece_mesh(s, n=30)
    assert len(tris) > 50 and tris.max() < len(verts)
    lo, hi = s.extent_base()
    for x, y in _samples(s, 9):
        p = s.to_base(np.array([x, y, s.height(x, y)]))
        assert np.all(p >= lo - 0.02) and np.all(p <= hi + 0.02)
    # mesh vertices lie on the surface (base frame)
    for v in verts[:: max(len(verts) // 40, 1)]:
        w = s.to_wp(v)
        if s.contains_xy(w[0], w[1]):
            assert abs(w[2] - s.height(w[0], w[1])) < 1e-9


BUMP = (0.01, -0.005, 0.0008, 0.02)  # m: x, y, height, radius (a dent: height < 0)


@pytest.mark.parametrize("height", [BUMP[2], -BUMP[2]])
@pytest.mark.parametrize("kind", KINDS)
def test_a_bump_on_any_kind_is_a_smooth_height_field_with_its_closest_points(
    kind: str, height: float
) -> None:
    """``workpiece.bump`` raises (or sinks) any kind's surface by the cosine window: its
    full height at the centre, nothing from its rim on, the normal the bumped height
    field's, closest points recovered along it, and the contact through the proxy."""
    bump = (BUMP[0], BUMP[1], height, BUMP[3])
    plain, bumped = Surface(_cfg(kind)), Surface(_cfg(kind, bump=bump))
    assert bumped.shape.has_proxy
    x0, y0 = BUMP[0], BUMP[1]
    assert bumped.height(x0, y0) - plain.height(x0, y0) == pytest.approx(height, abs=1e-12)
    for ang in np.linspace(0.0, 2 * math.pi, 7):
        x, y = x0 + BUMP[3] * math.cos(ang), y0 + BUMP[3] * math.sin(ang)
        assert bumped.height(x, y) == pytest.approx(plain.height(x, y), abs=1e-12)
    e, tol = 1e-6, NORMAL_TOL.get(kind, 1e-6)
    near = [
        (x0 + r * math.cos(a), y0 + r * math.sin(a))
        for r in (0.0, 0.004, 0.01, 0.016)
        for a in np.linspace(0.3, 2 * math.pi, 5)
    ]
    for x, y in near:
        n = bumped.normal_wp(x, y)
        dzdx = (bumped.height(x + e, y) - bumped.height(x - e, y)) / (2 * e)
        dzdy = (bumped.height(x, y + e) - bumped.height(x, y - e)) / (2 * e)
        g = np.array([-dzdx, -dzdy, 1.0])
        assert np.allclose(n, g / np.linalg.norm(g), atol=tol), (x, y)
        p = np.array([x, y, bumped.height(x, y)])
        for d in (-0.002, 0.003):
            q, nq = bumped.closest_point_normal_wp(p + d * n)
            assert np.allclose(q, p, atol=POINT_TOL.get(kind, 1e-9)), (x, y, d)
            assert np.allclose(nq, n, atol=1e-3 if kind == "mesh" else 1e-8)


def test_a_bump_steeper_than_allowed_is_refused_naming_the_key() -> None:
    with pytest.raises(Exception, match=r"workpiece.bump.*radius / 4"):
        WorkpieceConfig.make(kind="plane", bump=[0.0, 0.0, 0.006, 0.02])
    with pytest.raises(Exception, match="world.bump"):
        from common.config import scenario_from_dict

        scenario_from_dict({"world": {"bump": [0.0, 0.0, 0.001, 0.0]}})


def test_the_simulated_ball_touches_a_bump_where_the_bumped_surface_is() -> None:
    """Pressed on a world dome with a bump, MuJoCo's contact (the proxy) lies on the bumped
    surface with its normal, not on the CAD's sphere (up to 3.6 deg apart there)."""
    from common.config import Scenario, SensorConfig, WorldConfig
    from common.geometry import angle_between_deg
    from tests.helpers import Presser

    wp = WorkpieceConfig.make(kind="dome", rpy=(0.1, -0.15, 0.4))
    bump = list(BUMP)
    sc = Scenario(
        workpiece=wp, world=WorldConfig.make(bump=bump),
        sensor=SensorConfig(noise=0.0, torque_noise=0.0),
    )  # fmt: skip
    pr = Presser(sc)
    real, cad = Surface(sc.world_workpiece), Surface(wp)
    worst = apart = 0.0
    for r, a in [(0.0, 0.0), (0.008, 0.5), (0.012, 2.5)]:
        xy = (BUMP[0] + r * math.cos(a), BUMP[1] + r * math.sin(a))
        p = real.to_base(np.array([xy[0], xy[1], real.height(*xy)]))
        n = real.R_base_wp @ real.normal_wp(*xy)
        pr.hold(pr.place(p, n), n, 250)
        t = pr.sim.truth()
        assert t.in_contact and 0.5 < t.f_n < 4.0
        w = real.to_wp(t.contact_pos_w)
        assert abs(w[2] - real.height(w[0], w[1])) < 5e-6
        worst = max(worst, angle_between_deg(pr.sim.mujoco_contact_normal(), t.normal_w))
        apart = max(apart, angle_between_deg(t.normal_w, cad.normal_base_at(t.contact_pos_w)))
    assert worst < 0.02 and apart > 2.0  # deg


def test_make_shape_refuses_unknown_kinds() -> None:

    cfg = WorkpieceConfig().replace(kind="plane")
    object.__setattr__(cfg, "kind", "torus")  # past validation, as a bad plugin would be
    with pytest.raises(Exception, match="known: plane"):
        make_shape(cfg)
    assert math.isfinite(make_shape(WorkpieceConfig(kind="dome")).height(0.0, 0.0))
