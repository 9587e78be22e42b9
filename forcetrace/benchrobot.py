"""``forcetrace bench-robot SCENARIO``: a test bench that is real on both wires.

franky-sim (a MuJoCo FR3 behind the libfranka network protocol) with the scenario's real
part (``[world]``: its pose, friction and shape) and the probe on the flange added to its
scene, and the probe's load on its wrist sensor served from the same physics as an ATI Net
F/T RDT stream (with the scenario's sensor noise, bias and drift). Then

    forcetrace run SCENARIO --robot franka --robot-address 127.0.0.1 --ft netft://127.0.0.1

runs planner, estimator, controller and dashboard unchanged against it through the franka
driver. The bench's ground truth (the contact point, normal and force, for the run's
metrics only) goes to a driver that asks for it on ``--truth HOST:PORT`` (UDP).

franky-sim estimates no external wrench; the bench fills the arm's ``O_F_ext_hat_K`` (the
wrench the part exerts on the probe, about the flange, in the base frame) from the same
contacts, with what a real arm's estimate has on top: offsets of up to ~1.5 N and 0.5 N m
that change with the pose, and 0.1 N of noise (docs/realism.md). The driver's force reflex
and ``sensor.source = "robot"`` read it.

The hand's bodies stay in franky-sim's FR3 (its server drives the finger joints) but touch
nothing and are hidden; the contact model is robot_sim's (elliptic cones, impratio, solref,
the ball's explicit pairs with the part, their friction damping set after each step from
the ball's speed as robot_sim sets it: docs/design.md).
"""

from __future__ import annotations

import logging
import signal
import socket
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.config import Scenario
from common.errors import ConfigError
from common.kinematics import arm_description, build_model
from common.messages import GroundTruth
from common.netft import PORT, NetFTStreamer
from common.surfaces import Surface, make_shape
from common.surfaces.base import fmt
from services.robot_sim.core import contact_truth, probe_contacts
from services.robot_sim.devices import FTSensorModel
from services.robot_sim.model import (
    IMPRATIO,
    SOLIMP,
    SOLREF,
    PairFrictionDamping,
    contact_pairs,
    tool_mjcf,
)

log = logging.getLogger(__name__)

TRUTH_PORT = PORT + 1
# the arm's estimate of the external wrench (a real arm's, from its joint torques): offsets
# that change with the pose [N, N m] (1-2 N and ~0.5 N m seen on Franka arms at rest), noise
EXT_OFFSET_N = 1.5
EXT_OFFSET_NM = 0.5
EXT_NOISE_N = 0.1
EXT_NOISE_NM = 0.01
HAND_BODIES = ("hand", "left_finger", "right_finger")


@dataclass
class BenchInfo:
    host: str
    netft_port: int
    truth_port: int


def _fragment(lines: list[str] | str) -> ET.Element:
    text = lines if isinstance(lines, str) else "\n".join(lines)
    return ET.fromstring(text)


def _soft_contact(el: ET.Element) -> None:
    for g in el.iter("geom"):
        if g.get("contype", "1") != "0" or g.get("conaffinity", "1") != "0":
            g.set("solref", fmt(SOLREF))
            g.set("solimp", fmt(SOLIMP))


class Bench:
    """franky-sim with the part, the probe, the sensor stream and the truth stream."""

    def __init__(
        self,
        sc: Scenario,
        host: str = "127.0.0.1",
        netft_port: int = PORT,
        truth_port: int = TRUTH_PORT,
        keep_log: bool = False,
    ) -> None:
        if sc.robot.model != "fr3":
            raise ConfigError("robot.model", "franky-sim simulates an FR3: set robot.model = fr3")
        from franky_sim import RobotParameters  # noqa: PLC0415 (the franka extra)
        from franky_sim.mujoco_simulator import MujocoSimulator  # noqa: PLC0415

        world = sc.world_workpiece
        self.sc = sc
        self.surface = Surface(world)
        shape = make_shape(world)
        if shape.has_proxy:
            raise ConfigError(
                "workpiece.kind",
                f"the bench cannot simulate {world.kind!r} parts "
                "(a contact proxy placed each step): plane, dome, cylinder ...",
            )
        probe = sc.probe
        params = RobotParameters(ee_mass=0.73 + probe.mass + probe.ball_mass)
        self.sim = MujocoSimulator()
        self.robot = self.sim.add_robot(initial_q=tuple(sc.robot.q0), robot_parameters=params)
        self.o_f_ext = (0.0,) * 6  # the arm's estimated external wrench, O_F_ext_hat_K
        self._estimating(self.robot)
        scene = self.sim.scene
        option = scene.find("option")
        if option is None:
            option = ET.SubElement(scene, "option")
        option.set("cone", "elliptic")
        option.set("impratio", str(IMPRATIO))
        option.set("solver", "Newton")
        option.set("iterations", "50")
        option.set("tolerance", "1e-10")
        option.set("integrator", "implicitfast")
        for body in self.sim.worldbody.iter("body"):
            name = body.get("name", "")
            if any(name.endswith(h) for h in HAND_BODIES):
                for g in body.findall("geom"):
                    g.set("contype", "0")
                    g.set("conaffinity", "0")
                    g.set("rgba", "0 0 0 0")
        link7 = next(
            b for b in self.sim.worldbody.iter("body") if b.get("name", "").endswith("link7")
        )
        model = build_model(probe, "fr3")
        tool = _fragment(tool_mjcf(model, probe, arm_description("fr3").flange))
        _soft_contact(tool)
        link7.append(tool)
        attrs = (
            f'contype="1" conaffinity="2" condim="3" friction="{world.friction:.17g} 0 0" '
            'rgba="0.75 0.7 0.6 1"'
        )
        from common.geometry import matrix_to_quat_wxyz, rpy_to_matrix  # noqa: PLC0415

        wp = ET.SubElement(
            self.sim.worldbody,
            "body",
            name="workpiece",
            pos=fmt(world.position),
            quat=fmt(matrix_to_quat_wxyz(rpy_to_matrix(world.rpy))),
        )
        part_geoms = shape.mjcf_geoms(attrs)
        part_bodies = shape.mjcf_world_bodies(attrs)
        for g in part_geoms:
            el = _fragment(g)
            _soft_contact(el)
            wp.append(el)
        for b in part_bodies:
            el = _fragment(b)
            _soft_contact(el)
            self.sim.worldbody.append(el)
        # the ball meets the part through explicit pairs, as in robot_sim (its own geom
        # collides with nothing by itself); their friction damping follows the ball's speed
        contact = scene.find("contact")
        if contact is None:
            contact = ET.SubElement(scene, "contact")
        for pair in contact_pairs(world, "\n".join([*part_geoms, *part_bodies])):
            contact.append(_fragment(pair))
        asset = scene.find("asset")
        for a in shape.mjcf_assets():
            asset.append(_fragment(a))  # type: ignore[union-attr]
        sensor = ET.SubElement(scene, "sensor")
        ET.SubElement(sensor, "force", name="ft_force", site="ft_site")
        ET.SubElement(sensor, "torque", name="ft_torque", site="ft_site")
        self.host = host
        self.netft = NetFTStreamer(
            host, netft_port, sc.sensor.counts_per_force, sc.sensor.counts_per_torque
        )
        self.truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.truth_sock.bind((host, truth_port))
        self.truth_sock.setblocking(False)
        self.truth_client: tuple[str, int] | None = None
        self.ft_model = FTSensorModel(sc.sensor, 0.001, sc.seed)
        self.steps = 0
        self._f6 = np.zeros(6)
        # per step (``keep_log``, --log): the robot's time [ms], the wall clock (monotonic,
        # s), the fastest joint's speed as a share of its limit, the contact's normal force [N]
        self.keep_log = keep_log
        self.motion_log: list[tuple[int, float, float, float]] = []
        self._dq_limit = model.velocityLimit.copy()
        self.info = BenchInfo(host, self.netft.port, int(self.truth_sock.getsockname()[1]))

    def _estimating(self, robot: Any) -> None:
        """franky-sim's robot made to report ``self.o_f_ext`` as its estimated external
        wrench (the state the server sends each millisecond)."""
        base = type(robot)
        bench = self

        class EstimatingRobot(base):  # type: ignore[misc, valid-type]
            @property
            def state(self) -> Any:
                return base.state.fget(self).replace(O_F_ext_hat_K=bench.o_f_ext)  # type: ignore[attr-defined]

        robot.__class__ = EstimatingRobot
        self._ext_rng = np.random.default_rng([self.sc.seed, 0xE57])
        # each axis's offset a sine of a mix of the joint angles (over the workspace it
        # spans its whole range; over a trace of a few centimetres it changes by tenths)
        self._ext_phase = self._ext_rng.uniform(0.0, 2.0 * np.pi, 6)
        self._ext_mix = self._ext_rng.uniform(-1.0, 1.0, (6, 7)) / 3.0

    def external_wrench(self) -> np.ndarray:
        """The arm's estimate of the part's wrench on the probe [N, N m]: about the flange,
        base frame, with the pose-dependent offsets and the noise a real arm's has."""
        d = self.d
        contacts = probe_contacts(self.m, d, self.ball_geom, {self.wp_body}, self._f6)
        flange = d.site_xpos[self.ft_site]
        w = np.zeros(6)
        for point, _, force in contacts:
            w[:3] += force
            w[3:] += np.cross(point - flange, force)
        q = d.qpos[self._qadr]
        shape = np.sin(self._ext_mix @ q + self._ext_phase)
        scale = np.array([EXT_OFFSET_N] * 3 + [EXT_OFFSET_NM] * 3)
        noise = np.array([EXT_NOISE_N] * 3 + [EXT_NOISE_NM] * 3)
        return w + scale * shape + noise * self._ext_rng.standard_normal(6)

    # ---------------------------------------------------------------------------------------
    def _ids(self) -> None:
        m = self.sim.model
        self.m, self.d = m, self.sim.data
        self.ball_geom = m.geom("ball").id
        self.wp_body = m.body("workpiece").id
        self.ft_site = m.site("ft_site").id
        self.tip_site = m.site("tip_nominal").id
        self.ball_site = m.site("ball_center").id
        self.slide = m.jnt_qposadr[m.joint("tip_slide").id]
        self.f_adr = m.sensor_adr[m.sensor("ft_force").id]
        self.t_adr = m.sensor_adr[m.sensor("ft_torque").id]
        self._friction = PairFrictionDamping(
            m.pair_solreffriction, self.d.site_xpos[self.ball_site], float(m.opt.timestep)
        )
        joints = [m.joint(f"robot0_fr3_joint{i}").id for i in range(1, 8)]
        self._dof = np.array([m.jnt_dofadr[j] for j in joints])
        self._qadr = np.array([m.jnt_qposadr[j] for j in joints])

    def _after_step(self, _sim: Any) -> None:
        # the robot's time as the driver sees it: the id of the state sent after this step
        # (franky-sim counts from the client's connection; a private field, read only)
        self.steps = int(getattr(self._server, "_FrankaServer__message_id", self.steps + 1))
        self._friction.update(bool(self.d.ncon))  # for the next step, as robot_sim's
        sd = self.d.sensordata
        true_s = -np.concatenate([sd[self.f_adr : self.f_adr + 3], sd[self.t_adr : self.t_adr + 3]])
        self.ft_model.advance()
        self.netft.send(self.ft_model.read(true_s, self.steps * 1e-3))
        self.o_f_ext = tuple(float(v) for v in self.external_wrench())
        if self.truth_client is None and not self.keep_log:
            return  # nobody reads the truth: not computed
        truth = self.truth()
        if self.keep_log:
            share = float(np.max(np.abs(self.d.qvel[self._dof]) / self._dq_limit))
            self.motion_log.append((self.steps, time.monotonic(), share, truth.f_n))
        if self.truth_client is not None:
            try:
                self.truth_sock.sendto(truth.encode(), self.truth_client)
            except OSError:
                self.truth_client = None

    def truth(self) -> GroundTruth:
        """The contact as it is (robot_sim's truth, from the same functions), stamped with
        the robot's time [ms] as ``tick``."""
        d = self.d
        contacts = probe_contacts(self.m, d, self.ball_geom, {self.wp_body}, self._f6)
        return contact_truth(
            contacts, self.surface, d.site_xpos[self.ball_site].copy(),
            -float(d.qpos[self.slide]), d.site_xmat[self.tip_site].reshape(3, 3)[:, 2],
            self.steps, self.steps * 1e-3, 1, int(bool(contacts)),
        )  # fmt: skip

    def _poll_truth(self) -> None:
        try:
            data, sender = self.truth_sock.recvfrom(64)
        except (BlockingIOError, OSError):
            return
        if data == b"truth":
            self.truth_client = sender

    def serve(self, stop: threading.Event, ready: threading.Event | None = None) -> None:
        """Run the server loop (1 kHz by the wall clock) until ``stop``."""
        import franky_sim  # noqa: PLC0415

        with (
            self.sim,
            franky_sim.SimulationServer(self.sim, hostname_candidates=[self.host]) as srv,
        ):
            self._ids()
            self._server = srv.robot_servers[0]
            self.sim.register_post_step_callback(self._after_step)
            log.info(
                "bench: FR3 at %s, Net F/T at netft://%s:%d, truth at %s:%d",
                self.host,
                self.host,
                self.info.netft_port,
                self.host,
                self.info.truth_port,
            )
            if ready is not None:
                ready.set()
            while not stop.is_set():
                self.netft.poll()
                self._poll_truth()
                srv.run_once(True)
        self.netft.close()
        self.truth_sock.close()

    def save_log(self, path: str) -> None:
        a = np.array(self.motion_log) if self.motion_log else np.zeros((0, 4))
        np.savez(path, robot_ms=a[:, 0], wall_s=a[:, 1], speed_share=a[:, 2], f_n=a[:, 3])


@dataclass(frozen=True)
class Stop:
    """How the bench's arm came to rest after ``t_kill`` (a ``time.monotonic()`` instant),
    from the motion log :meth:`Bench.save_log` writes."""

    robot_ms: float  # the last tick with a joint at or above the share, in the robot's ticks
    wall_s: float  # the same step by the wall clock (the bench's lag included)
    peak_force_n: float  # the contact force's peak after the instant


def stop_after(log: Any, t_kill: float, share: float = 0.01) -> Stop:
    """The stop after ``t_kill`` in a motion log (``np.load`` of the npz): the last step
    with a joint at or above ``share`` of its speed limit, counted in the robot's own 1 ms
    servo ticks from the last step before the instant (a real arm's clock does not stall
    with the host's load; franky-sim's steps bunch by tens of ms on a busy machine) and by
    the wall clock; 0 where nothing moved after it. ValueError where the log holds no step
    before the instant or none after it (nothing to measure a stop from)."""
    after = log["wall_s"] >= t_kill
    if after.all() or not after.any():
        raise ValueError(
            f"the motion log has {int((~after).sum())} steps before the instant and "
            f"{int(after.sum())} after it: a stop needs both"
        )
    moving = after & (log["speed_share"] >= share)
    if not moving.any():
        return Stop(0.0, 0.0, float(log["f_n"][after].max()))
    return Stop(
        robot_ms=float(log["robot_ms"][moving].max() - log["robot_ms"][~after].max()),
        wall_s=float(log["wall_s"][moving].max() - t_kill),
        peak_force_n=float(log["f_n"][after].max()),
    )


def main(sc: Scenario, host: str = "127.0.0.1", log_file: str = "") -> int:
    """Serve until SIGINT/SIGTERM; ``log_file``: the per-step motion log (npz) at exit."""
    bench = Bench(sc, host, keep_log=bool(log_file))
    stop = threading.Event()

    def on_signal(_signum: int, _frame: object) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    bench.serve(stop)
    if log_file:
        bench.save_log(log_file)
    return 0
