"""kind = "mesh": loading, the smoothed normal against the surface a mesh approximates, the
contact proxy in real MuJoCo, and whole runs on the example CAD parts (lockstep, in-process).

Measured on the commit that added them (bounds ~3x): a dome tessellated at 0.5 mm has the
analytic dome's normal to 0.0005 deg over xy and 0.0044 deg at closest points; runs below.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common import parts
from common.config import Scenario, SensorConfig, WorkpieceConfig, load_scenario
from common.errors import ConfigError
from common.geometry import angle_between_deg
from common.surfaces import Surface, make_shape
from common.surfaces.mesh import MeshData
from tests.helpers import Presser


def _dome(path: str, **kw) -> WorkpieceConfig:  # type: ignore[no-untyped-def]
    return WorkpieceConfig.make(kind="mesh", file=path, **kw)


def test_tessellated_dome_has_the_analytic_domes_heights_and_normals(tessellated_dome) -> None:
    mesh = make_shape(_dome(tessellated_dome(0.0005)))
    dome = make_shape(WorkpieceConfig(kind="dome"))
    rng = np.random.default_rng(0)
    worst_h = worst_n = worst_c = 0.0
    for x, y in rng.uniform(-0.07, 0.07, (400, 2)):
        worst_h = max(worst_h, abs(mesh.height(x, y) - dome.height(x, y)))
        worst_n = max(worst_n, angle_between_deg(mesh.normal_wp(x, y), dome.normal_wp(x, y)))
        # the probe's ball centre 5 mm out along the normal: the closest point and its normal
        p = np.array([x, y, dome.height(x, y)]) + 0.005 * dome.normal_wp(x, y)
        q, n = mesh.closest_point_normal_wp(p)
        qa, na = dome.closest_point_normal_wp(p)
        worst_c = max(worst_c, angle_between_deg(n, na))
        assert np.linalg.norm(q - qa) < 1.5e-6  # m (measured 0.4 um)
    assert worst_h < 3e-6  # m (chord sag 0.2 um, measured 0.8 um)
    assert worst_n < 0.002  # deg (the bound: 0.2 deg)
    assert worst_c < 0.015  # deg


def test_units_relative_files_and_refusals(tmp_path: Path) -> None:
    V, F = parts.tessellated_dome(0.15, 0.05, 0.004)
    parts.write(tmp_path / "dome_mm.stl", V * 1000.0, F)
    (tmp_path / "s.toml").write_text(
        '[workpiece]\nkind = "mesh"\nfile = "dome_mm.stl"\nunit = "mm"\n'
        "[path]\nstart = [-0.02, 0.0]\nend = [0.02, 0.0]\n"
    )
    sc = load_scenario(str(tmp_path / "s.toml"))
    assert Path(sc.workpiece.params.file).is_absolute()
    s = Surface(sc.workpiece)
    assert s.height(0.03, 0.0) == pytest.approx(math.sqrt(0.15**2 - 0.03**2) - 0.15, abs=3e-5)
    with pytest.raises(ConfigError, match="workpiece.file"):
        load_scenario(str(tmp_path / "s.toml"), ["workpiece.file=nope.stl"])
    with pytest.raises(ConfigError, match="world.file"):
        load_scenario(str(tmp_path / "s.toml"), ["world.file=nope.stl"])
    with pytest.raises(ConfigError, match="workpiece.unit"):
        load_scenario(str(tmp_path / "s.toml"), ["workpiece.unit=inch"])
    with pytest.raises(ConfigError, match="needs a file"):
        WorkpieceConfig(kind="mesh")
    # a mesh whose faces all point down has no traced side
    parts.write(tmp_path / "down.stl", V, F[:, ::-1])
    with pytest.raises(ConfigError, match=r"\+z"):
        make_shape(_dome(str(tmp_path / "down.stl")))
    (tmp_path / "junk.stl").write_text("not a mesh")
    with pytest.raises(ConfigError, match="workpiece.file"):
        make_shape(_dome(str(tmp_path / "junk.stl")))
    # the CLI refuses it before anything starts: exit 2, the key named
    r = subprocess.run(
        [sys.executable, "-m", "forcetrace", "run", str(tmp_path / "s.toml"), "--inprocess",
         "--set", "workpiece.file=nope.stl", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "workpiece.file" in r.stderr, r.stderr


def test_a_world_scale_makes_the_real_mesh_another_shape_than_its_cad(tmp_path: Path) -> None:
    """``scale`` stretches the file's mesh about the part frame's origin (in [world]: the
    real part is another shape than its CAD): heights and normals of the scaled dome are
    the stretched sphere's; a factor out of range is refused naming the key."""
    V, F = parts.tessellated_dome(0.15, 0.05, 0.002)
    parts.write(tmp_path / "dome.ply", V, F)
    sx, sy, sz = 1.02, 0.98, 1.1
    cad = Surface(_dome(str(tmp_path / "dome.ply")))
    real = Surface(_dome(str(tmp_path / "dome.ply"), scale=[sx, sy, sz]))
    for x, y in [(0.0, 0.0), (0.03, -0.02), (-0.05, 0.04)]:
        assert real.height(x, y) == pytest.approx(sz * cad.height(x / sx, y / sy), abs=2e-5)
        n_cad = cad.normal_wp(x / sx, y / sy)
        n = np.array([n_cad[0] / sx, n_cad[1] / sy, n_cad[2] / sz])  # normals: inverse scale
        assert angle_between_deg(real.normal_wp(x, y), n / np.linalg.norm(n)) < 0.05
    with pytest.raises(ConfigError, match="workpiece.scale"):
        _dome(str(tmp_path / "dome.ply"), scale=[1.0, 1.0, 0.0])


def test_closed_parts_trace_their_top_and_open_ones_their_sheet() -> None:
    panel = make_shape(load_scenario("panel_raster").workpiece)
    blade = make_shape(load_scenario("blade_line").workpiece)
    # the panel is a closed 3 mm slab: only its top is kept, so the height is the top's
    assert panel.height(0.0, 0.0) == pytest.approx(0.0, abs=1e-9)
    assert panel.height(0.06, 0.0) == pytest.approx(math.sqrt(0.25 - 0.06**2) - 0.5, abs=2e-6)
    assert panel.mesh.face_normals[:, 2].min() > 0
    # the blade's normal turns with its twist (+-15 deg over its length)
    roll = [math.degrees(math.atan2(-blade.normal_wp(x, 0.0)[1], blade.normal_wp(x, 0.0)[2]))
            for x in (-0.08, 0.0, 0.08)]  # fmt: skip
    assert roll[0] == pytest.approx(-12.0, abs=0.1) and roll[2] == pytest.approx(12.0, abs=0.1)
    assert abs(roll[1]) < 0.01
    # off the part
    assert not blade.contains_xy(0.0, 0.05) and math.isnan(blade.height(0.0, 0.05))


def test_fillet_profile_and_its_normal_turn() -> None:
    f = make_shape(load_scenario("fillet_cross").workpiece)
    for x in (-0.03, 0.005, 0.01, 0.02, 0.04):
        assert f.height(x, 0.01) == pytest.approx(parts.fillet_height(x), abs=2e-6)
    n = f.normal_wp(0.03, 0.0)
    assert math.degrees(math.atan2(-n[0], n[2])) == pytest.approx(30.0, abs=0.01)


def test_the_contact_proxy_gives_mujoco_the_smoothed_normal(tessellated_dome) -> None:
    """Pressed on a tessellated dome, MuJoCo's contact normal is the analytic dome's and the
    reported contact point lies on it (the proxy is the tangent plane of the smoothed mesh)."""
    wp = _dome(tessellated_dome(0.001), rpy=(0.1, -0.15, 0.4))
    sc = Scenario(workpiece=wp, sensor=SensorConfig(noise=0.0, torque_noise=0.0))
    pr = Presser(sc)
    dome = Surface(wp.replace(kind="dome"))
    worst = worst_mj = 0.0
    for xy in [(0.0, 0.0), (0.04, 0.02), (-0.05, -0.03)]:
        point, normal = pr.surface_point(*xy)
        pr.hold(pr.place(point, normal), normal, 250)
        t = pr.sim.truth()
        assert t.in_contact and t.n_contacts == 1 and 0.5 < t.f_n < 4.0
        analytic = dome.normal_base_at(t.contact_pos_w)
        worst = max(worst, angle_between_deg(t.normal_w, analytic))
        worst_mj = max(worst_mj, angle_between_deg(pr.sim.mujoco_contact_normal(), analytic))
        p_wp = dome.to_wp(t.contact_pos_w)
        assert abs(p_wp[2] - dome.height(p_wp[0], p_wp[1])) < 5e-6
        f_sensor = pr.sim.surface_force_from_sensor(pr.sim.state().wrench_s)
        assert np.linalg.norm(f_sensor - t.force_w) < 0.02 * np.linalg.norm(t.force_w)
    assert worst < 0.02 and worst_mj < 0.02  # deg


def test_facets_collision_builds_one_prism_per_triangle(tessellated_dome) -> None:
    import mujoco

    from services.robot_sim.model import build_mjcf

    sc = Scenario(workpiece=_dome(tessellated_dome(0.008), collision="facets"))
    m = mujoco.MjModel.from_xml_string(build_mjcf(sc.workpiece, sc.probe, sc.robot))
    n = make_shape(sc.workpiece).mesh.n_faces
    assert m.nmesh == n and sum(m.geom_bodyid == m.body("workpiece").id) == n
    # a ray straight down meets the prisms at the mesh's height
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    geomid = np.zeros(1, dtype=np.int32)
    top = np.array(sc.workpiece.position) + np.array([0.02, 0.01, 0.5])
    dist = mujoco.mj_ray(m, d, top, np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
    h = make_shape(sc.workpiece).height(0.02, 0.01) + sc.workpiece.position[2]
    assert top[2] - dist == pytest.approx(h, abs=1e-9)


def test_mesh_data_rejects_degenerate_faces_and_keeps_the_upward_ones() -> None:
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [0, 0, 1.0]])
    F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 1], [0, 1, 4]])  # up, degenerate, down, wall
    m = MeshData(V * 0.01, F)
    assert m.n_faces == 1 and np.allclose(m.face_normals[0], [0, 0, 1])


def test_the_report_draws_the_part_around_the_path() -> None:
    from common.config import scenario_to_dict
    from dashboards.report import part_patch

    sc = load_scenario("fillet_cross")
    data = scenario_to_dict(sc)
    lo = np.array(sc.workpiece.position) + np.array([-0.04, -0.001, 0.0])
    hi = np.array(sc.workpiece.position) + np.array([0.04, 0.001, 0.03])
    verts, tris = part_patch(data, lo, hi)
    used = verts[np.unique(tris)]
    assert len(tris) > 100
    assert np.all(used[:, 0] >= lo[0] - 0.0101) and np.all(used[:, 0] <= hi[0] + 0.0101)
    # the part's surface, in the base frame: the fillet's ramp rises to the right
    assert used[:, 2].max() - used[:, 2].min() == pytest.approx(
        parts.fillet_height(0.05), abs=0.002
    )
    data["workpiece"]["file"] = "/nonexistent/part.stl"  # a run folder from another machine
    assert part_patch(data, lo, hi) is None
