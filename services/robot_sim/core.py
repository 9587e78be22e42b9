"""Pure simulation core: MuJoCo arm + F/T sensor + compliant probe + workpiece (no I/O).

The command interface is joint velocity, as on a real Panda: each command is clamped to the
joint velocity limits and, near a joint limit, to what keeps the joint inside it; the clamped
command is integrated into a joint reference tracked by a stiff joint servo (with payload
gravity compensation, as the Panda's own controller does for a configured tool).
"""

from __future__ import annotations

import logging
from collections import deque

import mujoco
import numpy as np

from common.config import Scenario
from common.errors import ConfigError
from common.geometry import matrix_to_quat_wxyz
from common.guard import ActuatorGuard
from common.kinematics import ArmKinematics
from common.messages import GroundTruth, RobotState, now_ns
from common.surfaces import Surface
from common.tool import GRAVITY_W
from services.robot_sim.devices import (
    PANDA_DDDQ_MAX,
    PANDA_DDQ_MAX,
    CommandPath,
    FTSensorModel,
    MotionGenerator,
)
from services.robot_sim.model import PairFrictionDamping, build_mjcf

log = logging.getLogger(__name__)

START_PENETRATION = 1e-4  # m: a ball deeper than this in the part at the start is warned of
LIMIT_MARGIN = 0.01  # rad kept free inside each joint limit
MAX_TRACKING_ERROR = 0.05  # rad, the joint reference never runs further ahead than this


RETRACT_SPEED = 0.02  # m/s, the robot's own retract after a limit
RETRACT_DISTANCE = 0.005  # m


class SimCore:
    """One simulated robot cell. ``step(dq_cmd)`` advances one tick of ``run.dt``."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.dt = scenario.run.dt
        # the part as it really is ([world] over [workpiece]): only the simulator sees it
        self.world = scenario.world_workpiece
        self.world_surface = Surface(self.world)
        self.mjcf = build_mjcf(self.world, scenario.probe, scenario.robot, self.dt)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._kin = ArmKinematics(
            scenario.probe, scenario.robot.model
        )  # limits come from the same URDF
        self.q_min = self._kin.q_min + LIMIT_MARGIN
        self.q_max = self._kin.q_max - LIMIT_MARGIN
        self.dq_max = self._kin.dq_max.copy()
        self._probe_body = m.body("probe").id
        self._ball_geom = m.geom("ball").id
        self._wp_body = m.body("workpiece").id
        # kinds whose contact is a proxy the simulator places each tick (common/surfaces)
        self._shape = self.world_surface.shape
        self._proxy_mocap = -1
        self._wp_bodies = {self._wp_body}
        if self._shape.has_proxy:
            body = m.body(self._shape.PROXY_BODY).id
            self._proxy_mocap = int(m.body_mocapid[body])
            self._wp_quat = matrix_to_quat_wxyz(self.world_surface.R_base_wp)
            self._proxy_quat = np.zeros(4)
            self._wp_bodies.add(body)
        self._wp_geoms = {g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in self._wp_bodies}
        self._ball_radius = scenario.probe.radius
        self._ft_site = m.site("ft_site").id
        self._tip_site = m.site("tip_nominal").id
        self._ball_site = m.site("ball_center").id
        self._slide_qpos = m.jnt_qposadr[m.joint("tip_slide").id]
        self._ft_force_adr = m.sensor_adr[m.sensor("ft_force").id]
        self._ft_torque_adr = m.sensor_adr[m.sensor("ft_torque").id]
        self._tool_mass = float(m.body_subtreemass[self._probe_body])
        self._tool_weight_w = self._tool_mass * GRAVITY_W  # N: the probe's weight
        self._tool_lift_w = -self._tool_weight_w  # N: what the payload compensation holds
        self._kp = scenario.robot.servo_kp
        self._kd = scenario.robot.servo_kd
        self.sensor = FTSensorModel(scenario.sensor, self.dt, scenario.seed)
        self.command_path = CommandPath(scenario.robot, self.dt, scenario.seed)
        self.motion = MotionGenerator(self.dt, PANDA_DDQ_MAX, PANDA_DDDQ_MAX)
        self.control_ticks = scenario.run.control_ticks
        # every servo tick's (reading, in the world frame, tip position, tip rotation)
        self._samples: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque(
            maxlen=self.control_ticks
        )
        self._touching: deque[bool] = deque(maxlen=self.control_ticks)  # per tick: contact
        self._jacp = np.zeros((3, m.nv))
        self._jacp_arm_T = self._jacp[:, :7].T  # (a view: mj_jacSubtreeCom fills _jacp)
        self._f6 = np.zeros(6)
        self._kd_over_kp = self._kd / self._kp
        self._neg_dq_max = -self.dq_max
        # views into MjData, made once (MuJoCo's buffers do not move; each attribute access
        # makes a new array object, a few microseconds a servo tick)
        d = self.data
        self._qpos_arm = d.qpos[:7]
        self._ctrl = d.ctrl
        self._qfrc_arm = d.qfrc_applied[:7]
        self._R_ws = d.site_xmat[self._ft_site].reshape(3, 3)
        self._tip_pos = d.site_xpos[self._tip_site]
        # the ball's contact pairs' friction damping from its speed (the state before each step)
        self._friction = PairFrictionDamping(
            m.pair_solreffriction, d.site_xpos[self._ball_site], self.dt
        )
        self._R_wtip = d.site_xmat[self._tip_site].reshape(3, 3)
        sd = d.sensordata
        fa, ta = int(self._ft_force_adr), int(self._ft_torque_adr)
        self._ft_sensordata = sd[fa : fa + 6] if ta == fa + 3 else None
        self.tick = 0
        self.clamped_count = 0
        q0 = np.asarray(scenario.robot.q0, dtype=float)
        if np.any(q0 < self.q_min) or np.any(q0 > self.q_max):
            raise ConfigError("robot.q0", f"must lie inside the joint limits, got {q0.tolist()}")
        self.data.qpos[:7] = q0
        self.q_ref = q0.copy()
        self.dq_applied = np.zeros(7)
        self.dq_target = np.zeros(7)  # what the motion generator moves toward
        self.last_clamped = False
        self.last_stale = False
        mujoco.mj_forward(m, self.data)
        self._place_proxy()
        mujoco.mj_forward(m, self.data)
        self.start_penetration = 0.0  # m: how deep the ball starts in the part (0: clear)
        self._check_start_clear()
        self.guard = ActuatorGuard(scenario, self.data.site_xpos[self._tip_site].copy())
        self.fault = ""  # why the robot stopped itself ("" while it has not)
        self._retract_ticks = 0
        self._retract_v = np.zeros(3)
        self._record_sample()

    def _check_start_clear(self) -> None:
        """A warning if the ball starts inside the simulated part (an arm left resting on
        its part: the tip's spring takes the load and the approach lifts off; a start
        deeper than the spring allows trips the force limit at once, named so)."""
        m, d = self.model, self.data
        for i in range(d.ncon):
            c = d.contact[i]
            if self._ball_geom not in (c.geom1, c.geom2):
                continue
            other = c.geom2 if c.geom1 == self._ball_geom else c.geom1
            if int(m.geom_bodyid[other]) in self._wp_bodies and c.dist < -START_PENETRATION:
                self.start_penetration = max(self.start_penetration, -float(c.dist))
        if self.start_penetration > 0.0:
            log.warning(
                "the probe's ball starts %.1f mm inside the simulated part ([world]); the "
                "tip's spring takes %.1f N until the approach lifts it (robot.q0)",
                self.start_penetration * 1e3,
                self.start_penetration * self.scenario.probe.stiffness,
            )

    # ---------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self.tick * self.dt

    def clamp_command(self, dq_cmd: np.ndarray) -> tuple[np.ndarray, bool]:
        """The command clamped to velocity limits and to what keeps q_ref within the limits."""
        dq = np.minimum(np.maximum(dq_cmd, self._neg_dq_max), self.dq_max)
        q_next = self.q_ref + dq * self.dt
        over = q_next > self.q_max
        under = q_next < self.q_min
        # (count_nonzero: a fraction of .any()'s cost on 7 joints, 4 servo ticks a period)
        if np.count_nonzero(over) or np.count_nonzero(under):
            dq = np.where(over, (self.q_max - self.q_ref) / self.dt, dq)
            dq = np.where(under, (self.q_min - self.q_ref) / self.dt, dq)
            dq = np.clip(dq, -self.dq_max, self.dq_max)
        clamped = bool(np.count_nonzero(dq != dq_cmd))
        return dq, clamped

    def step(self, dq_cmd: np.ndarray | None, stale: bool = False) -> None:
        """Apply ``dq_cmd`` [rad/s] for one tick (``stale``: it is the zero fallback).

        The command goes through the robot's command path first (``robot.delay``, lost
        commands held: ``robot.packet_loss``); None means no command arrived for this tick.
        A stale (watchdog) stop bypasses it: zero velocity at once, nothing queued replayed.
        """
        if dq_cmd is not None:
            dq_cmd = np.asarray(dq_cmd, dtype=float)
            if dq_cmd.shape != (7,) or not np.isfinite(dq_cmd).all():
                dq_cmd = np.zeros(7)
                stale = True
        d = self.data
        q = self._qpos_arm
        if not self.fault:
            self._check_limits()
        if self.fault:  # the robot's own stop: commands are ignored from now on
            dq_cmd, stale = self._retract_command(q), False
            self.command_path.reset()
        if stale:
            self.command_path.reset()
            dq_cmd = np.zeros(7)
        elif not self.fault:
            dq_cmd = self.command_path.push(dq_cmd)
        # the motion generator: toward the command within the acceleration and jerk limits
        self.dq_target = dq_cmd.copy()
        dq_gen = self.motion.step(dq_cmd)
        dq, clamped = self.clamp_command(dq_gen)
        if clamped:
            self.motion.follow(dq, dq != dq_gen)  # the clamped joints go on from their limit
        self.q_ref = np.minimum(  # (np.clip's own cost is twice this)
            np.maximum(self.q_ref + dq * self.dt, q - MAX_TRACKING_ERROR), q + MAX_TRACKING_ERROR
        )
        self.dq_applied = dq
        self.last_clamped = clamped
        self.last_stale = stale or bool(self.fault)  # not executing commands either way
        if clamped:
            self.clamped_count += 1
        # servo: tau = kp (q_ref - q) + kd (dq - dq_meas) == kp * ctrl - kp q - kd dq_meas
        self._ctrl[:] = self.q_ref + self._kd_over_kp * dq
        # payload (probe) gravity compensation on the arm joints, like a configured tool load
        mujoco.mj_jacSubtreeCom(self.model, d, self._jacp, self._probe_body)
        self._qfrc_arm[:] = self._jacp_arm_T @ self._tool_lift_w
        self._place_proxy()
        self._friction.update(bool(d.ncon))
        mujoco.mj_step(self.model, d)
        self.tick += 1
        self.sensor.advance()
        self._record_sample()

    def step_period(self, dq_cmd: np.ndarray | None, stale: bool = False) -> None:
        """One control period: ``dq_cmd`` [rad/s] is the target of its servo ticks (the
        first takes it through the link, the rest hold it; ``stale``: the zero-velocity stop
        on each); it ends early at the tick the robot stopped itself at a limit."""
        for i in range(self.control_ticks):
            if stale:
                self.step(np.zeros(7), stale=True)
            else:
                self.step(dq_cmd if i == 0 else None)
            if self.stopped:
                return

    def _record_sample(self) -> None:
        """This tick's sensor reading and tip pose, for the next state's samples, and
        whether the probe touches the part (the truth counts contact per servo tick)."""
        self._touching.append(self._ball_touches())
        R_ws = self._R_ws
        wrench_s = self.reading()  # a new array each tick (the sensor model's copy)
        wrench_w = np.concatenate([R_ws @ wrench_s[:3], R_ws @ wrench_s[3:]])
        self._samples.append((wrench_s, wrench_w, self._tip_pos.copy(), self._R_wtip.copy()))

    def _place_proxy(self) -> None:
        """Put the part's contact proxy (if its kind has one) under the ball where it is now:
        the collision of this step is computed at the current positions."""
        if self._proxy_mocap < 0:
            return
        srf, d = self.world_surface, self.data
        ball_wp = srf.to_wp(d.site_xpos[self._ball_site])
        pose = self._shape.contact_proxy(ball_wp, self._ball_radius)
        if pose is None:  # out of reach: park it well below the part
            d.mocap_pos[self._proxy_mocap] = srf.to_base(np.array([0.0, 0.0, -1.0]))
            return
        d.mocap_pos[self._proxy_mocap] = srf.to_base(pose[0])
        mujoco.mju_mulQuat(self._proxy_quat, self._wp_quat, pose[1])
        d.mocap_quat[self._proxy_mocap] = self._proxy_quat

    # --- the robot's own limits (what a driver for a real arm does at its boundary) --------
    def _check_limits(self) -> None:
        """Force and workspace limits on what the robot itself measures: the F/T reading
        minus the tool's weight (low-passed over 5 ms), and the tip position."""
        d = self.data
        f_w = self._R_ws @ self.reading()[:3] - self._tool_weight_w
        tip = self._tip_pos
        reason = self.guard.check(f_w, tip)
        if reason:
            self.fault = f"robot: {reason} at tick {self.tick}: stopped and retracted"
            log.error("%s", self.fault)
            f = float(np.linalg.norm(f_w))
            # away from what pushes the probe (a force fault), else stay where it is
            if "force" in reason and f > 0:
                # back off the tip spring's deflection at this force and RETRACT_DISTANCE more
                dist = f / self.scenario.probe.stiffness + RETRACT_DISTANCE
                self._retract_v = (f_w / f) * RETRACT_SPEED
                self._retract_ticks = int(dist / RETRACT_SPEED / self.dt)
            else:  # out of the workspace: stop where it is
                self._retract_v = np.zeros(3)
                self._retract_ticks = 0
            self.q_ref = d.qpos[:7].copy()

    def _retract_command(self, q: np.ndarray) -> np.ndarray:
        """The robot's own retract after a limit: the tip along ``_retract_v`` for
        RETRACT_DISTANCE (damped least squares on the tip Jacobian), then at rest."""
        if self._retract_ticks <= 0 or not np.any(self._retract_v):
            return np.zeros(7)
        self._retract_ticks -= 1
        self._kin.update(q)
        Jv = self._kin.tip_jacobian()[:3]
        return Jv.T @ np.linalg.solve(Jv @ Jv.T + 1e-4 * np.eye(3), self._retract_v)

    @property
    def stopped(self) -> bool:
        """The robot stopped itself after a limit: its retract is over and the arm at rest."""
        return bool(self.fault) and self._retract_ticks <= 0 and not self.motion.v.any()

    # ---------------------------------------------------------------------------------------
    def true_wrench_s(self) -> np.ndarray:
        """Noise-free load of the probe on the sensor [N, N m], sensor frame.

        MuJoCo's force/torque sensors give the force of the parent (flange) on the child
        (probe); the load the probe puts on the sensor is its negative.
        """
        if self._ft_sensordata is not None:  # force and torque side by side: one slice
            return -self._ft_sensordata
        sd = self.data.sensordata
        return -np.concatenate(
            [
                sd[self._ft_force_adr : self._ft_force_adr + 3],
                sd[self._ft_torque_adr : self._ft_torque_adr + 3],
            ]
        )

    def reading(self) -> np.ndarray:
        """This tick's F/T reading [N, N m], sensor frame: the one the state reports and the
        robot's own force limit checks (made once per tick)."""
        if self._reading_tick != self.tick:
            self._reading = self.sensor.read(self.true_wrench_s(), self.time)
            self._reading_tick = self.tick
        return self._reading

    _reading_tick = -1
    _reading = np.zeros(6)

    def state(
        self, late_ticks: int = 0, dropped: int = 0, command_latency_us: float = -1.0,
        late_commands: int = 0,
    ) -> RobotState:  # fmt: skip
        d = self.data
        wrench_s, wrench_w, tip_pos, tip_rot = self._samples[-1]  # this tick's, recorded
        return RobotState.unchecked(
            tick=self.tick,
            stamp=self.time,
            wall_ns=now_ns(),
            q=d.qpos[:7].copy(),
            dq=d.qvel[:7].copy(),
            dq_applied=self.dq_applied.copy(),
            dq_target=self.dq_target.copy(),
            wrench_s=wrench_s.copy(),
            wrench_w=wrench_w.copy(),
            tip_pos_w=tip_pos.copy(),
            tip_rot_w=tip_rot.copy(),
            stale=self.last_stale,
            clamped=self.last_clamped,
            late_ticks=late_ticks,
            dropped=dropped,
            command_latency_us=float(command_latency_us),
            late_commands=late_commands,
            samples_wrench_s=np.array([x[0] for x in self._samples]),
            samples_wrench_w=np.array([x[1] for x in self._samples]),
            samples_tip_pos_w=np.array([x[2] for x in self._samples]),
            samples_tip_rot_w=np.array([x[3] for x in self._samples]),
            robot_mode="sim",
            robot_errors=self.fault,
        )

    def _ball_touches(self) -> bool:
        d = self.data
        if not d.ncon:
            return False
        ball, part = self._ball_geom, self._wp_geoms
        for g1, g2 in d.contact.geom.tolist():
            if (g1 == ball and g2 in part) or (g2 == ball and g1 in part):
                return True
        return False

    def contact_forces(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(surface point, outward normal, force on the probe) of each probe/workpiece contact."""
        return probe_contacts(self.model, self.data, self._ball_geom, self._wp_bodies, self._f6)

    def truth(self) -> GroundTruth:
        d = self.data
        return contact_truth(
            self.contact_forces(), self.world_surface, d.site_xpos[self._ball_site].copy(),
            -float(d.qpos[self._slide_qpos]), d.site_xmat[self._tip_site].reshape(3, 3)[:, 2],
            self.tick, self.time, len(self._touching), sum(self._touching),
        )  # fmt: skip

    @property
    def tool_mass(self) -> float:
        """Mass below the sensor [kg] (probe + ball), for gravity compensation checks."""
        return self._tool_mass

    def mujoco_contact_normal(self) -> np.ndarray | None:
        """The force-weighted MuJoCo contact normal (tests: compares with the analytic one)."""
        contacts = self.contact_forces()
        if not contacts:
            return None
        w = np.array([max(float(c[2] @ c[1]), 0.0) for c in contacts]) + 1e-12
        n = sum(wi * c[1] for wi, c in zip(w, contacts))
        return n / np.linalg.norm(n)

    def surface_force_from_sensor(self, wrench_s: np.ndarray) -> np.ndarray:
        """Force of the surface on the probe [N, world] from a sensor reading (quasi-static)."""
        R_ws = self.data.site_xmat[self._ft_site].reshape(3, 3)
        return R_ws @ wrench_s[:3] - self._tool_mass * GRAVITY_W

    def set_configuration(self, q: np.ndarray) -> None:
        """Teleport the arm (tests and set-up only): q and q_ref, zero velocity."""
        self.data.qpos[:7] = q
        self.data.qvel[:] = 0.0
        self.q_ref = np.asarray(q, dtype=float).copy()
        mujoco.mj_forward(self.model, self.data)
        self._friction.restart()  # at rest here
        self.motion.reset()  # at rest, and the next state's samples are of this pose
        self._samples.clear()
        self._touching.clear()
        self._record_sample()


def probe_contacts(
    m: mujoco.MjModel, d: mujoco.MjData, ball_geom: int, wp_bodies: set[int], f6: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(surface point, outward normal, force on the probe) of each contact of the probe's
    ball with the part's bodies (``f6``: a 6-vector to work in)."""
    out = []
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = c.geom1, c.geom2
        if ball_geom not in (g1, g2):
            continue
        other = g2 if g1 == ball_geom else g1
        if m.geom_bodyid[other] not in wp_bodies:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        frame = c.frame.reshape(3, 3)
        # frame[0] points from geom1 to geom2; the force of geom1 on geom2 is +f along it.
        f_on_g2 = frame.T @ f6[:3]
        if g2 == ball_geom:
            normal, force = frame[0].copy(), f_on_g2
        else:
            normal, force = -frame[0], -f_on_g2
        # c.pos lies mid-way into the (soft) penetration; the point of the workpiece's
        # undeformed surface is half the penetration further out along the normal.
        out.append((c.pos - normal * (0.5 * c.dist), normal, force))
    return out


def contact_truth(
    contacts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], surface: Surface,
    ball_w: np.ndarray, deflection: float, axis_w: np.ndarray, tick: int, stamp: float,
    period_ticks: int, contact_ticks: int,
) -> GroundTruth:  # fmt: skip
    """The ground truth of the probe's contact: the force summed over ``contacts``, the
    point and normal of the part's analytic surface nearest the ball's centre ``ball_w``
    (a sphere touches where its centre is nearest), so the truth does not carry the
    facets of a tessellated model (up to 1.6 deg off on the sine surface)."""
    axis = np.asarray(axis_w, dtype=float).copy()
    if not contacts:
        nan3 = np.full(3, np.nan)
        return GroundTruth.unchecked(
            tick=tick, stamp=stamp, wall_ns=now_ns(), in_contact=False, contact_pos_w=nan3,
            normal_w=nan3.copy(), force_w=np.zeros(3), f_n=0.0, f_t=0.0, ball_pos_w=ball_w,
            deflection=deflection, n_contacts=0, probe_axis_w=axis, period_ticks=period_ticks,
            contact_ticks=contact_ticks,
        )  # fmt: skip
    force = contacts[0][2].copy()
    for c in contacts[1:]:
        force += c[2]
    pos_wp, n_wp = surface.closest_point_normal_wp(surface.to_wp(ball_w))
    normal = surface.R_base_wp @ n_wp
    f_n = float(force @ normal)
    f_t = float(np.linalg.norm(force - f_n * normal))
    return GroundTruth.unchecked(
        tick=tick, stamp=stamp, wall_ns=now_ns(), in_contact=True,
        contact_pos_w=surface.to_base(pos_wp), normal_w=normal, force_w=force, f_n=f_n,
        f_t=f_t, ball_pos_w=ball_w, deflection=deflection, n_contacts=len(contacts),
        probe_axis_w=axis, period_ticks=period_ticks, contact_ticks=contact_ticks,
    )  # fmt: skip
