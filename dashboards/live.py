"""Live Rerun dashboard: a Zenoh subscriber like any other service.

It reads the decimated telemetry topics (``<ns>/telemetry/*``, every 20th tick: the 1 kHz
stream is recorded in full by the run folder, not by Rerun), so it never loads the loop, and
it can start late or die without harm: the path comes from the planner's queryable.

Entity tree (times are the simulation time of each message, timeline ``sim_time``):
    world/robot/link0..7    the Panda's meshes (example-robot-data STL) moving with q
    world/workpiece         the nominal workpiece surface
    world/path              the desired path (static)
    world/trace             the true contact trace, growing
    world/normal/true, world/normal/estimated, world/force    arrows at the contact
    plots/path_error_mm, plots/force/{f_n,f_des}, plots/normal_error_deg, plots/mu_hat,
    plots/latency_ms        (state publish -> controller status of the same tick)
"""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.blueprint as rrb

from common.config import Scenario
from common.geometry import Surface, angle_between_deg
from common.kinematics import ArmKinematics, panda_description_dir
from common.messages import ControllerStatus, Estimate, GroundTruth, PathMsg, RobotState
from common.runfolder import point_to_polyline

log = logging.getLogger(__name__)

TRACE_EVERY = 5  # telemetry samples between re-logs of the growing trace


def blueprint(look_at: tuple[float, float, float] = (0.55, 0.0, 0.1)) -> rrb.Blueprint:
    x, y, z = look_at
    eye = rrb.EyeControls3D(
        position=[x + 0.35, y - 0.55, z + 0.35], look_target=[x, y, z], eye_up=[0.0, 0.0, 1.0]
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="cell", origin="world", eye_controls=eye),
            rrb.Vertical(
                rrb.TimeSeriesView(name="path error [mm]", origin="plots/path_error_mm"),
                rrb.TimeSeriesView(name="normal force [N]", origin="plots/force"),
                rrb.TimeSeriesView(name="normal error [deg]", origin="plots/normal_error_deg"),
                rrb.TimeSeriesView(name="mu_hat", origin="plots/mu_hat"),
                rrb.TimeSeriesView(name="tick latency [ms]", origin="plots/latency_ms"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def workpiece_mesh(surface: Surface, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (base frame) and triangles of the nominal surface."""
    c = surface.cfg
    if c.kind in ("plane", "sine"):
        xs = np.linspace(-c.size[0] / 2, c.size[0] / 2, n)
        ys = np.linspace(-c.size[1] / 2, c.size[1] / 2, max(n // 3, 2))
    elif c.kind == "dome":
        rho = math.sqrt(c.radius**2 - (c.radius - c.height) ** 2)
        xs = ys = np.linspace(-rho, rho, n)
    else:
        xs = np.linspace(-c.radius * 0.98, c.radius * 0.98, n)
        ys = np.linspace(-c.length / 2, c.length / 2, max(n // 3, 2))
    grid = []
    for y in ys:
        for x in xs:
            inside = surface.contains_xy(x, y)
            z = surface.height(x, y) if inside else np.nan
            grid.append((x, y, z))
    pts = np.array(grid)
    nx = len(xs)
    tris = []
    for j in range(len(ys) - 1):
        for i in range(nx - 1):
            a, b, c2, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
            for tri in ((a, b, d), (a, d, c2)):
                if not np.isnan(pts[list(tri), 2]).any():
                    tris.append(tri)
    pts[np.isnan(pts[:, 2]), 2] = 0.0
    verts = pts @ surface.R_base_wp.T + surface.p_base_wp
    return verts, np.array(tris, dtype=np.uint32)


class DashboardCore:
    """Turns forcetrace messages into Rerun logs (no Zenoh here)."""

    def __init__(self, scenario: Scenario, rec: rr.RecordingStream) -> None:
        self.sc = scenario
        self.rec = rec
        self.kin = ArmKinematics(scenario.probe)
        self.surface = Surface(scenario.workpiece)
        self.path: np.ndarray | None = None
        self.trace: list[np.ndarray] = []
        self.counts: dict[str, int] = {}
        self._state_wall: dict[int, int] = {}
        self._n_true: dict[int, np.ndarray] = {}
        self._log_static()

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _log_static(self) -> None:
        rec = self.rec
        rec.send_blueprint(blueprint(tuple(self.sc.workpiece.position)))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        verts, tris = workpiece_mesh(self.surface)
        rec.log(
            "world/workpiece",
            rr.Mesh3D(
                vertex_positions=verts, triangle_indices=tris, albedo_factor=[190, 180, 150, 255]
            ),
            static=True,
        )
        meshes = panda_description_dir() / "meshes" / "collision"
        for i in range(8):
            f = meshes / f"link{i}.stl"
            if f.is_file():
                rec.log(
                    f"world/robot/link{i}/mesh",
                    rr.Asset3D(path=f, albedo_factor=[230, 230, 235, 255]),
                    static=True,
                )
        r = self.sc.probe
        rec.log(
            "world/robot/link7/probe",
            rr.Capsules3D(
                lengths=[r.sensor_offset + r.length],
                radii=[0.004],
                translations=[[0.0, 0.0, 0.107]],
                colors=[[80, 80, 90]],
            ),
            static=True,
        )
        rec.log(
            "plots/force/f_des", rr.SeriesLines(colors=[[0, 0, 0]], names=["f_des"]), static=True
        )
        rec.log(
            "plots/force/f_n",
            rr.SeriesLines(colors=[[30, 120, 220]], names=["f_n true"]),
            static=True,
        )

    def _time(self, stamp: float) -> None:
        self.rec.set_time("sim_time", duration=stamp)

    def on_path(self, msg: PathMsg) -> None:
        self.path = msg.points
        self.rec.log(
            "world/path",
            rr.LineStrips3D([msg.points], colors=[[20, 20, 20]], radii=[0.0005]),
            static=True,
        )
        self._count("path")

    def on_state(self, msg: RobotState) -> None:
        self._time(msg.stamp)
        model, data = self.kin.model, self.kin.data
        pin.forwardKinematics(model, data, msg.q)
        for i in range(1, 8):
            M = data.oMi[i]
            self.rec.log(
                f"world/robot/link{i}", rr.Transform3D(translation=M.translation, mat3x3=M.rotation)
            )
        self._state_wall[msg.tick] = msg.wall_ns
        self._count("state")

    def on_truth(self, msg: GroundTruth) -> None:
        self._time(msg.stamp)
        if not msg.in_contact:
            return
        p = msg.contact_pos_w
        self._n_true[msg.tick] = msg.normal_w
        self.rec.log(
            "world/normal/true",
            rr.Arrows3D(
                origins=[p], vectors=[msg.normal_w * 0.02], colors=[[40, 110, 230]], radii=[0.0006]
            ),
        )
        f = msg.force_w
        self.rec.log(
            "world/force",
            rr.Arrows3D(origins=[p], vectors=[f * 0.005], colors=[[230, 140, 20]], radii=[0.0006]),
        )
        self.rec.log("plots/force/f_n", rr.Scalars(msg.f_n))
        self.trace.append(p)
        if self.path is not None:
            d = float(point_to_polyline(p[None, :], self.path)[0])
            self.rec.log("plots/path_error_mm", rr.Scalars(d * 1e3))
        if len(self.trace) % TRACE_EVERY == 1:
            self.rec.log(
                "world/trace",
                rr.LineStrips3D([np.array(self.trace)], colors=[[30, 170, 60]], radii=[0.0007]),
            )
        self._count("truth")

    def on_estimate(self, msg: Estimate) -> None:
        self._time(msg.stamp)
        self.rec.log("plots/mu_hat", rr.Scalars(msg.mu_bar))
        self._count("estimate")

    def on_status(self, msg: ControllerStatus) -> None:
        self._time(msg.stamp)
        self.rec.log("plots/force/f_des", rr.Scalars(msg.f_des))
        if self.trace:
            self.rec.log(
                "world/normal/estimated",
                rr.Arrows3D(
                    origins=[self.trace[-1]],
                    vectors=[msg.n_used * 0.02],
                    colors=[[220, 40, 40]],
                    radii=[0.0006],
                ),
            )
        n_true = self._n_true.pop(msg.tick, None)
        if n_true is not None:
            self.rec.log(
                "plots/normal_error_deg", rr.Scalars(angle_between_deg(n_true, msg.n_used))
            )
        wall = self._state_wall.pop(msg.tick, None)
        if wall is not None:
            self.rec.log("plots/latency_ms", rr.Scalars((msg.wall_ns - wall) / 1e6))
        for store in (self._state_wall, self._n_true):
            for k in [k for k in store if k < msg.tick - 200]:
                del store[k]
        self._count("status")


def load_run_scenario(run_dir: Path) -> Scenario:
    from common.config import scenario_from_dict

    return scenario_from_dict(tomllib.loads((run_dir / "scenario.toml").read_text()))
