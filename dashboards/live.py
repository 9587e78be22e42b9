"""Live Rerun dashboard: a Zenoh subscriber like any other service.

It reads the decimated telemetry topics (``<ns>/telemetry/*``, every 20th tick, five samples
a put: the 1 kHz stream is recorded in full by the run folder, not by Rerun), so it never
loads the loop, and
it can start late or die without harm: the path comes from the planner's queryable.

Entity tree (times are the simulation time of each message, timeline ``sim_time``):
    world/robot/link0..7    the Panda's meshes (example-robot-data STL) moving with q
    world/workpiece         the nominal workpiece surface
    world/path              the desired path (static)
    world/trace             the true contact trace, growing
    world/normal/true, world/normal/estimated, world/force    arrows at the contact
    plots/path_error_mm, plots/force/{f_n,f_des}, plots/normal_error_deg, plots/mu_hat,
    plots/latency_ms        (State(k) published -> Command(k) received, robot_sim's stamps)
"""

from __future__ import annotations

import logging

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.blueprint as rrb

from common.config import Scenario
from common.geometry import angle_between_deg
from common.kinematics import ArmKinematics, panda_description_dir
from common.messages import ControllerStatus, Estimate, GroundTruth, PathMsg, RobotState
from common.runfolder import lateral_error
from common.surfaces import Surface

log = logging.getLogger(__name__)

FLUSH_EVERY = 25  # robot states (telemetry ticks, 20 ms of sim time each) between flushes
# a batch's lateral errors look at the path's segments this near [m], LATERAL_BATCH points at a
# time (the segments' box grows with the points': 2 ms for 25 points and 260 segments)
LATERAL_MARGIN_M = 0.025
LATERAL_BATCH = 16


def blueprint(look_at: tuple[float, float, float] = (0.55, 0.0, 0.1)) -> rrb.Blueprint:
    x, y, z = look_at
    eye = rrb.EyeControls3D(
        position=[x + 0.35, y - 0.55, z + 0.35], look_target=[x, y, z], eye_up=[0.0, 0.0, 1.0]
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="cell", origin="world", eye_controls=eye),
            rrb.Vertical(
                rrb.TimeSeriesView(name="lateral error [mm]", origin="plots/path_error_mm"),
                rrb.TimeSeriesView(name="normal force [N]", origin="plots/force"),
                rrb.TimeSeriesView(name="normal error [deg]", origin="plots/normal_error_deg"),
                rrb.TimeSeriesView(name="mu_hat", origin="plots/mu_hat"),
                rrb.TimeSeriesView(name="State->Command latency [ms]", origin="plots/latency_ms"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def workpiece_mesh(surface: Surface, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (base frame) and triangles of the nominal surface."""
    pts, tris = surface.shape.display_mesh(n)
    return pts @ surface.R_base_wp.T + surface.p_base_wp, tris


class _Columns:
    """Rows of one entity buffered between flushes: sim times and one list per component."""

    __slots__ = ("archetype", "times", "fields")

    def __init__(self, archetype: type) -> None:
        self.archetype = archetype
        self.times: list[float] = []
        self.fields: dict[str, list[np.ndarray | float]] = {}

    def add(self, t: float, **values: np.ndarray | float) -> None:
        self.times.append(t)
        for k, v in values.items():
            self.fields.setdefault(k, []).append(v)

    def extend(self, times: list[float], **values: np.ndarray) -> None:
        """Several rows at once: ``times`` and, per component, one row of each array each."""
        self.times += times
        for k, v in values.items():
            self.fields.setdefault(k, []).extend(v)


class DashboardCore:
    """Turns forcetrace messages into Rerun logs (no Zenoh here).

    Logging is batched: each message appends rows to per-entity buffers, and every
    ``flush_every`` robot states (and at :meth:`flush`, which the node also calls on its wall
    clock) each entity goes out as one ``send_columns`` call. One ``rr.log`` per entity and
    message cost ~70 us of Python each (14 a telemetry tick, 16 % of a core at 50 Hz,
    measured); batched it is a few per cent. What is computed from a message (the links'
    poses, the lateral error) is computed at the flush for the whole batch at once: the arm's
    kinematics state after state in one loop, the lateral error against the path's segments
    near the batch only (``lateral_error(margin=...)``: the whole path's figure to the bit).
    The live view lags by at most ``flush_every`` robot states (the node flushes sooner, every
    0.5 s of its wall clock: dashboards/node.py).
    """

    def __init__(
        self, scenario: Scenario, rec: rr.RecordingStream, flush_every: int = FLUSH_EVERY
    ) -> None:
        self.sc = scenario
        self.rec = rec
        self.flush_every = flush_every
        self.kin = ArmKinematics(scenario.probe, scenario.robot.model)
        self.surface = Surface(scenario.workpiece)
        self.path: np.ndarray | None = None
        self.trace: list[np.ndarray] = []
        self._trace_logged = 0
        self.counts: dict[str, int] = {}
        self._n_true: dict[int, np.ndarray] = {}
        self._pending = 0
        self._last_t = 0.0
        self._q: list[np.ndarray] = []  # rad, the batch's joint positions (on_state)
        self._q_t: list[float] = []
        # the batch's contact points and true normals (base frame) for the lateral error
        self._lat: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._cols: dict[str, _Columns] = {
            **{f"world/robot/link{i}": _Columns(rr.Transform3D) for i in range(1, 8)},
            "world/normal/true": _Columns(rr.Arrows3D),
            "world/normal/estimated": _Columns(rr.Arrows3D),
            "world/force": _Columns(rr.Arrows3D),
            "plots/force/f_n": _Columns(rr.Scalars),
            "plots/force/f_des": _Columns(rr.Scalars),
            "plots/path_error_mm": _Columns(rr.Scalars),
            "plots/normal_error_deg": _Columns(rr.Scalars),
            "plots/mu_hat": _Columns(rr.Scalars),
            "plots/latency_ms": _Columns(rr.Scalars),
        }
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
        # styles are static; the arrows' origins and vectors come as time columns
        for entity, color in (
            ("world/normal/true", [40, 110, 230]),
            ("world/normal/estimated", [220, 40, 40]),
            ("world/force", [230, 140, 20]),
        ):
            rec.log(entity, rr.Arrows3D.from_fields(colors=[color], radii=[0.0006]), static=True)
        rec.log(
            "plots/force/f_des", rr.SeriesLines(colors=[[0, 0, 0]], names=["f_des"]), static=True
        )
        rec.log(
            "plots/force/f_n",
            rr.SeriesLines(colors=[[30, 120, 220]], names=["f_n true"]),
            static=True,
        )

    def on_path(self, msg: PathMsg) -> None:
        self.path = msg.points
        self.rec.log(
            "world/path",
            rr.LineStrips3D([msg.points], colors=[[20, 20, 20]], radii=[0.0005]),
            static=True,
        )
        self._count("path")

    def on_state(self, msg: RobotState) -> None:
        t = msg.stamp
        self._q_t.append(t)
        self._q.append(msg.q)
        if msg.command_latency_us >= 0 and msg.tick > 1:  # tick 0: the start-up hand-shake
            # the robot's own figure (State(k-1) -> Command(k-1)): metrics.json's latency
            self._cols["plots/latency_ms"].add(t, scalars=msg.command_latency_us / 1e3)
        self._count("state")
        self._last_t = max(self._last_t, t)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def on_truth(self, msg: GroundTruth) -> None:
        if not msg.in_contact:
            return
        t, p = msg.stamp, msg.contact_pos_w
        self._n_true[msg.tick] = msg.normal_w
        self._cols["world/normal/true"].add(t, origins=p, vectors=msg.normal_w * 0.02)
        self._cols["world/force"].add(t, origins=p, vectors=msg.force_w * 0.005)
        self._cols["plots/force/f_n"].add(t, scalars=msg.f_n)
        self.trace.append(p)
        if self.path is not None:
            self._lat.append((t, p, msg.normal_w))
        self._count("truth")

    def _link_rows(self) -> None:
        """The batch's joint positions as the links' poses (T_world_link, xyzw quaternions:
        Rerun converts quaternion columns far faster than 3x3 matrices)."""
        if not self._q:
            return
        model, data = self.kin.model, self.kin.data
        poses = np.empty((7, len(self._q), 7))  # link, row, [x y z qx qy qz qw]
        for j, q in enumerate(self._q):
            pin.forwardKinematics(model, data, q)
            for i in range(1, 8):
                poses[i - 1, j] = pin.SE3ToXYZQUAT(data.oMi[i])
        for i in range(1, 8):
            self._cols[f"world/robot/link{i}"].extend(
                self._q_t, translation=poses[i - 1, :, :3], quaternion=poses[i - 1, :, 3:]
            )
        self._q, self._q_t = [], []

    def _lateral_rows(self) -> None:
        """The batch's lateral errors, in the true tangent plane (metrics.json's)."""
        if not self._lat or self.path is None:
            return
        col = self._cols["plots/path_error_mm"]
        for i in range(0, len(self._lat), LATERAL_BATCH):  # a few points: a small box
            rows = self._lat[i : i + LATERAL_BATCH]
            pts = np.array([p for _, p, _ in rows])
            normals = np.array([n for _, _, n in rows])
            d = lateral_error(pts, normals, self.path, margin=LATERAL_MARGIN_M)
            col.extend([t for t, _, _ in rows], scalars=d * 1e3)
        self._lat = []

    def on_estimate(self, msg: Estimate) -> None:
        t = msg.stamp
        self._cols["plots/mu_hat"].add(t, scalars=msg.mu_bar)
        n_true = self._n_true.pop(msg.tick, None)
        if n_true is not None:  # the estimate's error, as metrics.json's normal error
            self._cols["world/normal/estimated"].add(
                t, origins=self.trace[-1], vectors=msg.n_hat * 0.02
            )
            self._cols["plots/normal_error_deg"].add(
                t, scalars=angle_between_deg(n_true, msg.n_hat)
            )
        self._count("estimate")

    def on_status(self, msg: ControllerStatus) -> None:
        t = msg.stamp
        self._cols["plots/force/f_des"].add(t, scalars=msg.f_des)
        for store in (self._n_true,):
            for k in [k for k in store if k < msg.tick - 200]:
                del store[k]
        self._count("status")

    def flush(self) -> None:
        """Send what is buffered: one ``send_columns`` per entity, the trace once."""
        self._pending = 0
        self._link_rows()
        self._lateral_rows()
        for entity, col in self._cols.items():
            if not col.times:
                continue
            # the rows leave the buffer before they are sent: a stop that interrupts the
            # send (the node's signal) can lose this batch, never send it twice
            times, fields = col.times, col.fields
            col.times, col.fields = [], {}
            columns = col.archetype.columns(**{k: np.asarray(v) for k, v in fields.items()})
            self.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn("sim_time", duration=np.asarray(times))],
                columns=columns,
            )
        if len(self.trace) > self._trace_logged:
            self._trace_logged = len(self.trace)
            self.rec.set_time("sim_time", duration=self._last_t)
            self.rec.log(
                "world/trace",
                rr.LineStrips3D([np.array(self.trace)], colors=[[30, 170, 60]], radii=[0.0007]),
            )
