"""Planner core: projection, arc-length resampling, timing and rejections."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from common.config import PathConfig, Scenario, WorkpieceConfig, load_scenario
from common.errors import PathError
from common.trajectory import SpeedProfile
from services.planner.core import PlannerCore

BUILTINS = ["plate_line", "plate_sine_path", "sine_surface", "dome_arc", "cylinder_cross"]


@pytest.mark.parametrize("name", BUILTINS)
def test_paths_lie_on_the_surface_resampled_by_arc_length(name: str) -> None:
    sc = load_scenario(name)
    p = PlannerCore(sc).path
    seg = np.linalg.norm(np.diff(p.points, axis=0), axis=1)
    assert np.allclose(seg, p.resolution, rtol=0.02)
    assert p.resolution <= sc.path.resolution
    for pt, n in zip(p.points[::25], p.normals[::25]):
        w = p.surface.to_wp(pt)
        assert abs(w[2] - p.surface.height(w[0], w[1])) < 1e-9
        assert abs(np.linalg.norm(n) - 1) < 1e-12
    assert np.all(np.abs(np.einsum("ij,ij->i", p.tangents, p.normals)) < 0.02)


def test_dome_arc_length_is_the_arc() -> None:
    p = PlannerCore(load_scenario("dome_arc")).path
    expected = 2 * 0.15 * math.asin(0.06 / 0.15)
    assert p.length == pytest.approx(expected, rel=1e-5)


def test_speed_profile_bounded_acceleration_and_duration() -> None:
    s_grid = np.linspace(0.0, 0.12, 601)
    prof = SpeedProfile.plan(s_grid, np.zeros_like(s_grid), speed=0.015, accel=0.1)
    ts = np.arange(0, prof.duration + 0.01, 1e-3)
    s = np.array([prof.at(t)[0] for t in ts])
    v = np.array([prof.at(t)[1] for t in ts])
    assert s[0] == 0.0 and s[-1] == pytest.approx(0.12)
    assert v.max() == pytest.approx(0.015)
    assert np.abs(np.diff(v) / 1e-3).max() <= 0.1 + 1e-9
    assert prof.duration == pytest.approx(0.12 / 0.015 + 0.015 / 0.1, rel=1e-4)
    short_s = np.linspace(0.0, 1e-3, 6)
    short = SpeedProfile.plan(short_s, np.zeros_like(short_s), speed=0.015, accel=0.1)  # triangular
    assert short.at(short.duration / 2)[1] < 0.015


def test_speed_profile_slows_where_the_path_curves() -> None:
    """On a sine surface the crests bound the speed to sqrt(accel / kappa); a polyline corner
    is passed far slower than the cruise; every acceleration stays within path.accel."""
    sc = load_scenario("sine_surface", ["path.speed=0.1", "path.turn_accel=0", "path.accel=0.1"])
    path = PlannerCore(sc, check_reach=False).path
    assert not path.profile.turn_limited
    p = sc.workpiece.params
    kappa_max = p.amplitude * (2 * math.pi / p.wavelength) ** 2
    v = path.profile.v
    assert path.profile.curvature_limited
    assert v.max() <= 0.1 + 1e-12
    assert v.max() > 0.08  # between the crests it speeds up again
    crest = int(np.argmax(path.curvature))
    assert path.curvature[crest] == pytest.approx(kappa_max, rel=0.05)
    assert v[crest] <= math.sqrt(sc.path.accel / kappa_max) * 1.02
    poly = PlannerCore(
        _with_path(kind="polyline", points=((-0.04, 0.0), (0.0, 0.02), (0.03, 0.02))),
        check_reach=False,
    ).path
    corner = int(np.argmax(poly.curvature))
    assert poly.s[corner] == pytest.approx(math.hypot(0.04, 0.02), abs=5e-4)
    v_corner = poly.profile.v[corner]
    assert v_corner <= math.sqrt(sc.path.accel / poly.curvature[corner]) * (1 + 1e-9)
    assert v_corner < 0.3 * sc.path.speed  # slowed well below the cruise speed
    dv = np.diff(poly.profile.v**2) / (2 * np.diff(poly.s))
    assert np.abs(dv).max() <= sc.path.accel * (1 + 1e-9)


def test_setpoint_timing_follows_the_trace_start() -> None:
    planner = PlannerCore(load_scenario("plate_line"))
    before = planner.setpoint(100, -1)
    assert np.allclose(before.x_des, planner.path.points[0]) and not before.done
    sp = planner.setpoint(1000 + 2000, 1000)  # 2 s into the trace
    s_expected = planner.path.profile.at(2.0)[0]
    assert sp.s == pytest.approx(s_expected)
    assert np.linalg.norm(sp.v_des) == pytest.approx(0.015)
    end = planner.setpoint(1000 + int(planner.path.duration * 1000) + 5, 1000)
    assert end.done and end.s == pytest.approx(planner.path.length)


def _with_path(**path) -> Scenario:
    sc = load_scenario("plate_line")
    return dataclasses.replace(sc, path=dataclasses.replace(sc.path, **path))


def test_rejections() -> None:
    with pytest.raises(PathError, match="off the plane surface"):
        PlannerCore(_with_path(end=(0.3, 0.0)))
    with pytest.raises(PathError, match="degenerate"):
        PlannerCore(_with_path(end=(-0.06, 0.0)))
    far = load_scenario("plate_line")
    far = dataclasses.replace(far, workpiece=far.workpiece.replace(position=(1.2, 0.0, 0.1)))
    # the path's first point itself, not only the stand-off above it, named
    with pytest.raises(PathError, match=r"the path's first point .* out of the arm's reach"):
        PlannerCore(far)
    dome = Scenario(workpiece=WorkpieceConfig(kind="dome"), path=PathConfig(start=(-0.2, 0.0)))
    with pytest.raises(PathError, match="off the dome surface"):
        PlannerCore(dome)


def test_polyline_and_csv_paths(tmp_path: Path) -> None:
    poly = PlannerCore(
        _with_path(kind="polyline", points=((-0.04, 0.0), (0.0, 0.02), (0.03, 0.02)))
    )
    assert poly.path.length == pytest.approx(math.hypot(0.04, 0.02) + 0.03, rel=1e-4)
    pts = [(0.55 + x, 0.01, 0.10) for x in np.linspace(-0.05, 0.05, 5)]
    f = tmp_path / "p.csv"
    f.write_text("x,y,z\n" + "\n".join(f"{x},{y},{z}" for x, y, z in pts) + "\n")
    csvp = PlannerCore(_with_path(kind="csv", file=str(f)))
    assert csvp.path.length == pytest.approx(0.1, rel=1e-6)
    assert np.allclose(csvp.path.points[0], pts[0])
    f.write_text("0.55,0.0,0.2\n0.56,0.0,0.1\n")
    with pytest.raises(PathError, match="off the surface"):
        PlannerCore(_with_path(kind="csv", file=str(f)))


def _raster(**kw: object) -> PathConfig:
    return PathConfig(kind="raster", **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("direction", [0.0, 0.3, math.pi / 2, -1.0])
def test_raster_lines_are_parallel_spaced_alternating_and_inside(direction: float) -> None:
    from common.paths import raster_corners, raster_xy

    region = ((-0.03, -0.02), (0.03, 0.02))
    cfg = _raster(region=region, spacing=0.008, direction=direction)
    c = raster_corners(cfg)
    u = np.array([math.cos(direction), math.sin(direction)])
    w = np.array([-u[1], u[0]])
    lines = c.reshape(-1, 2, 2)
    assert len(lines) >= 3
    for i, (a, b) in enumerate(lines):
        d = (b - a) / np.linalg.norm(b - a)
        assert np.allclose(d, u if i % 2 == 0 else -u, atol=1e-12)  # along u, alternating
    across = np.array([a @ w for a, _ in lines])
    assert np.allclose(np.diff(across), 0.008, atol=1e-12)  # spacing apart
    xy = raster_xy(cfg)
    (x0, y0), (x1, y1) = region
    inside = (xy[:, 0] >= x0 - 1e-12) & (xy[:, 0] <= x1 + 1e-12)
    inside &= (xy[:, 1] >= y0 - 1e-12) & (xy[:, 1] <= y1 + 1e-12)
    assert inside.all()
    # the turns: no kink sharper than a 4 mm (spacing / 2) radius
    seg = np.diff(xy, axis=0)
    ds = np.linalg.norm(seg, axis=1)
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    curvature = np.abs(np.diff(heading)) / (0.5 * (ds[1:] + ds[:-1]))
    assert curvature.max() < 1 / 0.004 * 1.05
    turned = np.sum(np.abs(np.diff(heading)))  # each turn a half circle, left and right
    assert turned == pytest.approx(math.pi * (len(lines) - 1), rel=1e-3)


def test_raster_region_and_spacing_are_validated() -> None:
    from common.errors import ConfigError

    with pytest.raises(ConfigError, match="path.region"):
        _raster(region=((0.03, 0.0), (-0.03, 0.02)))
    with pytest.raises(ConfigError, match="path.spacing"):
        _raster(spacing=0.0)
    from common.paths import raster_corners

    with pytest.raises(PathError, match="narrower"):
        raster_corners(_raster(region=((-0.03, -0.001), (0.03, 0.001)), spacing=0.01))


def test_dome_raster_is_planned_on_the_dome() -> None:
    sc = load_scenario("dome_raster")
    p = PlannerCore(sc).path
    assert p.length > 0.2  # 5 lines of ~5 cm and 4 turns
    for pt in p.points[::50]:
        w = p.surface.to_wp(pt)
        assert abs(w[2] - p.surface.height(w[0], w[1])) < 1e-9


def test_speed_profile_bounds_the_probes_turn_acceleration() -> None:
    """path.turn_accel: where the normal's turn rate changes fastest along the path (a sine's
    inflections) the speed is bounded so that v^2 beta <= turn_accel, beta the change of the
    window-averaged turn per metre; beta matches the analytic sine's; the note says so; a
    dome's arc (constant turn) is not slowed."""
    sc = load_scenario("sine_surface", ["path.speed=0.1", "path.turn_accel=2", "path.accel=0.1"])
    path = PlannerCore(sc, check_reach=False).path
    a, lam = sc.workpiece.params.amplitude, sc.workpiece.params.wavelength
    k = 2 * math.pi / lam
    # analytic: the normal's angle theta(s) = atan(f'(x)); beta = |d^2 theta / ds^2|
    x = np.linspace(-0.06, 0.06, 200001)
    theta = np.arctan(a * k * np.cos(k * x))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(a * np.sin(k * x))))])
    beta_true = np.abs(np.gradient(np.gradient(theta, s), s))
    inner = (path.s > 0.01) & (path.s < path.length - 0.01)  # clear of the path's ends
    beta = path.turn_beta[inner]
    # the 5 mm window averages a 80 mm wavelength: sinc(pi 5/80) = 0.994
    assert beta.max() == pytest.approx(beta_true.max() * 0.994, rel=0.03)
    v = path.profile.v
    assert path.profile.turn_limited
    assert np.all(v**2 * path.turn_beta <= 2.0 * (1 + 1e-9))
    assert v.max() < 0.07  # the cruise never reaches 100 mm/s between the inflections
    assert "path.turn_accel 2 rad/s^2" in path.speed_note
    assert "planned peak" in path.speed_note
    dome = PlannerCore(
        load_scenario("dome_arc", ["path.speed=0.1", "path.accel=0.1"]), check_reach=False
    ).path
    assert not dome.profile.turn_limited
    assert dome.profile.v.max() == pytest.approx(0.1)


def test_re_tares_are_planned_at_the_line_changes_of_a_raster_or_when_due() -> None:
    """controller.retare_interval: on a raster the lifts wait for a line change (the
    sharpest turn within a quarter interval of the due time), on a straight line they come
    when due; none within a quarter interval of the end; 0 (or no tare at all) plans none."""
    sc = load_scenario("panel_raster")  # 19.3 s, its line changes at ~2, 7, 12 and 17 s
    sc = sc.replace(controller=dataclasses.replace(sc.controller, retare_interval=6.0))
    path = PlannerCore(sc).path
    t = np.interp(path.retare_s, path.s, path.profile.t)
    assert len(path.retare_s) == 2
    gaps = np.diff(np.concatenate([[0.0], t]))
    assert np.all(np.abs(gaps - 6.0) <= 1.5 + 1e-9)
    k = np.searchsorted(path.s, path.retare_s)
    assert np.all(path.curvature[k] > 150.0)  # at a turn of the raster (radius 5 mm)
    assert path.duration - t[-1] > 1.5
    msg = path.to_msg()
    assert np.array_equal(msg.retare_s, path.retare_s)

    line = load_scenario("plate_line")
    line = line.replace(controller=dataclasses.replace(line.controller, retare_interval=2.0))
    p = PlannerCore(line).path
    t = np.interp(p.retare_s, p.s, p.profile.t)
    assert np.allclose(np.diff(np.concatenate([[0.0], t])), 2.0, atol=p.resolution / 0.005)
    assert p.duration - t[-1] > 0.5
    off = line.replace(controller=dataclasses.replace(line.controller, retare_interval=0.0))
    assert len(PlannerCore(off).path.retare_s) == 0
    untared = line.replace(controller=dataclasses.replace(line.controller, tare=False))
    assert len(PlannerCore(untared).path.retare_s) == 0  # a sensor never tared: no lift
