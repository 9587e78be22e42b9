"""The controller's phases, one class each in a registry, each owning its own state.

A phase's :meth:`Phase.run` gives this tick's motion (a joint-space command, or the task
point's velocity for the solver) and moves the controller on by ``ctl.enter(name)`` or
``ctl.fail(reason)``; each has a limit, so none can hang:

- ``approach``: a joint-space move to the stand-off configuration (limit-aware IK of the
  first path point plus the stand-off d along the nominal normal, eqs. 5-8; via a clearance
  point when the straight joint path would pass near the part), then a short Cartesian
  fine approach.
- ``tare``: held still in the air; the sensor offset is measured with the tool's weight
  removed for the current orientation (:class:`common.tool.Tare`); the readings' spread
  gives the sensor noise the thresholds below use.
- ``seek``: admittance along -N until the (lightly filtered) normal force exceeds the contact
  threshold, within ``seek_distance`` beyond the nominal surface.
- ``press``: hold the point until the low-passed normal force stays within the tolerance for
  ``settle_time``.
- ``survey`` (the first touch only; ``controller.survey_radius``): once round a small circle
  through the path's first point under the force loop, so the estimator measures the part's
  slope and mu there before the trace starts.
- ``trace``: hybrid force-motion along the path (:mod:`.law`), until the planner says done;
  at each of the path's planned re-tare points (``controller.retare_interval``) it goes to
- ``lift``: up along the normal by ``approach_offset``, the trace's clock held; then tare,
  seek and press again at the same path point, and the trace resumes.
- ``retract``: along the normal, then ``done`` (or ``failed`` after a fault).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

from common.approach import JointMove, min_jerk, plan_approach
from common.config import ControllerConfig
from common.errors import KinematicsError
from common.geometry import angle_between_deg, capped, norm3, perpendicular_basis
from common.kinematics import ArmKinematics
from common.messages import Setpoint
from common.surfaces import Surface
from common.tool import Tare, ToolModel, TrackedTare
from services.controller.law import HybridLaw, LawTerms, LowPass, surface_feedforward
from services.controller.reference import TraceReference
from services.controller.state import ControllerState, TickData

JOINT_TRACK_GAIN = 10.0  # 1/s, joint-space moves: feedback on the reference
CONTACT_FILTER_TAU = 0.01  # s, low-pass of the normal force for the contact test
SEEK_TARE_LAG = 0.1  # s: readings this old enter the seek's tracked offset
RETRACT_TOLERANCE = 5e-4  # m
# m: the contact point this near the path's end, along the surface, when the trace's clock ends
TRACE_END_TOLERANCE = 2e-3
ZERO3 = np.zeros(3)


class Motion(NamedTuple):
    """A phase's output: ``dq_joint`` [rad/s] (a joint-space command) or None (the solver
    turns ``v_total`` into one); ``v_des`` [m/s] as Algorithm 1 reads it."""

    dq_joint: np.ndarray | None
    v_des: np.ndarray
    v_total: np.ndarray


class Host(Protocol):
    """What a phase reads and calls of the controller that runs it."""

    cfg: ControllerConfig
    dt: float
    dt_c: float
    st: ControllerState
    law: HybridLaw
    reference: TraceReference
    kin: ArmKinematics
    tool: ToolModel
    surface: Surface
    x_standoff: np.ndarray
    workspace_margin: float
    path_targets: list[tuple[np.ndarray, np.ndarray]] | None
    n0: np.ndarray
    radius: float
    k_probe: float  # N/m, the tip's spring
    f_des: float
    normal_source: str
    trace_limit: float | None
    f_contact: LowPass
    f_settle: LowPass

    @property
    def phase(self) -> str: ...
    @property
    def current(self) -> Phase: ...
    def phase_object(self, name: str) -> Phase: ...
    def enter(self, phase: str, tick: int) -> None: ...
    def fail(self, tick: int, reason: str, x_ee: np.ndarray, n: np.ndarray) -> None: ...
    def elapsed(self, tick: int) -> float: ...
    def joint_at_limit(self, q: np.ndarray) -> str: ...
    def filtered_threshold(self, tau: float) -> float: ...


PHASES: dict[str, type[Phase]] = {}


def register(cls: type[Phase]) -> type[Phase]:
    PHASES[cls.name] = cls
    return cls


class Phase:
    name: ClassVar[str] = ""
    in_contact: ClassVar[bool] = False  # the probe may touch the part (a fault retracts)

    def run(self, ctl: Host, s: TickData) -> Motion:
        return Motion(None, np.zeros(3), np.zeros(3))

    def normal(self, ctl: Host, est_n: np.ndarray | None, sp: Setpoint | None) -> Any:
        """The normal N of eq. 13 in this phase (``est_n``: the estimate brought to now):
        the one the probe touches down along (the path's start normal, or where a lift
        left the trace)."""
        return ctl.st.touch_normal

    def after_command(self, ctl: Host, s: TickData, f_settle: float) -> None:
        """A contact phase's checks once this tick's command is known."""


@register
class Approach(Phase):
    name = "approach"

    def __init__(self) -> None:
        self.move: JointMove | None = None
        self.plan_error = ""

    def prepare(self, ctl: Host, q: np.ndarray) -> None:
        """Plan the joint-space move from ``q`` [rad] (seconds of IK; once)."""
        if self.move is not None or self.plan_error:
            return
        try:
            move = plan_approach(
                ctl.kin, ctl.surface, np.asarray(q, dtype=float), ctl.x_standoff, ctl.n0,
                ctl.radius, ctl.cfg.approach_offset, ctl.cfg.approach_speed,
                ctl.workspace_margin, ctl.path_targets,
            )  # fmt: skip
        except KinematicsError as exc:
            self.plan_error = str(exc)
            return
        ctl.st.q_posture = move.waypoints[-1].copy()  # the posture the trace starts from
        self.move = move

    def run(self, ctl: Host, s: TickData) -> Motion:
        cfg, tick, q, x_ee, a = ctl.cfg, s.tick, s.q, s.x_ee, s.J.a
        if self.move is None:
            self.prepare(ctl, q)
        if self.move is None:
            ctl.fail(tick, f"approach: the stand-off pose is unreachable ({self.plan_error})",
                     x_ee, a)  # fmt: skip
            return Motion(np.zeros(7), np.zeros(3), np.zeros(3))
        t = ctl.elapsed(tick)
        e = ctl.x_standoff - x_ee
        if t < self.move.duration:
            q_ref, dq_ref = self.move.at(t + ctl.dt_c)
            return Motion(dq_ref + JOINT_TRACK_GAIN * (q_ref - q), np.zeros(3), np.zeros(3))
        v_des = capped(cfg.k_ee * e, cfg.approach_speed)
        aligned = angle_between_deg(a, -ctl.n0) < 0.5
        if norm3(e) < cfg.approach_tolerance and aligned:
            ctl.st.hold_q = q.copy()
            ctl.enter("tare" if cfg.tare else "seek", tick)
            ctl.st.seek_from = x_ee.copy()
        elif t > max(cfg.approach_time_max, self.move.duration + 5.0):
            ctl.fail(
                tick, f"approach: stopped {norm3(e) * 1e3:.1f} mm from the stand-off point "
                f"after {t:.1f} s ({ctl.joint_at_limit(q)})", x_ee, ctl.n0,
            )  # fmt: skip
        return Motion(None, v_des, v_des)


@register
class TarePhase(Phase):
    """Hold still; average the readings from half ``tare_time`` on, until ``tare_time`` and
    until the offset's standard error is within ``tare_tolerance`` (a noisy or slow sensor
    averages longer), at most until ``tare_time_max``."""

    name = "tare"

    def __init__(self) -> None:
        self.tare: Tare | None = None
        self._entered = -1  # the phase tick this tare began at (a re-tare starts anew)

    def run(self, ctl: Host, s: TickData) -> Motion:
        cfg, tick, state = ctl.cfg, s.tick, s.state
        if self.tare is None or self._entered != ctl.st.phase_tick:
            self.tare = Tare(ctl.tool)
            self._entered = ctl.st.phase_tick
        t = ctl.elapsed(tick)
        n = len(state.samples_wrench_s)  # every sensor sample of the period, oldest first
        for i in range(n):
            if t - (n - 1 - i) * ctl.dt >= 0.5 * cfg.tare_time:
                self.tare.add(state.samples_wrench_s[i], state.samples_tip_rot_w[i])
        if (
            t >= cfg.tare_time
            and self.tare.count > 0
            and (t >= cfg.tare_time_max or self.tare.standard_error <= cfg.tare_tolerance)
        ):
            ctl.st.offset_s = self.tare.offset_s
            ctl.st.force_noise = self.tare.force_noise
            ctl.enter("seek", tick)
        assert ctl.st.hold_q is not None
        return Motion(JOINT_TRACK_GAIN * (ctl.st.hold_q - s.q), np.zeros(3), np.zeros(3))


class ContactPhase(Phase):
    """Seek, press and trace: the hybrid law (:class:`~.law.HybridLaw`)."""

    in_contact = True

    def run(self, ctl: Host, s: TickData) -> Motion:
        law = ctl.law
        law.f_des = self.force_setpoint(ctl, s)
        terms = law.terms(s.n, s.x_des, s.x_cnt_hat, s.v_path, s.f_n)
        f_contact = ctl.f_contact(s.f_n)
        f_settle = ctl.f_settle(s.f_n)
        v_adm = self.admittance(ctl, s, terms, f_contact)
        v_total = law.command(terms, v_adm, s.n)
        v_ff = self.feedforward(ctl, s, terms)
        if v_ff is not None:
            v_total = v_total + v_ff
        # the phase now current: a seek that touched is a press already, a fault a retract
        ctl.current.after_command(ctl, s, f_settle)
        return Motion(None, terms.v_des, v_total)

    def force_setpoint(self, ctl: Host, s: TickData) -> float:
        """The law's normal force set-point [N] this tick: the task's."""
        return ctl.f_des

    def feedforward(self, ctl: Host, s: TickData, terms: LawTerms) -> np.ndarray | None:
        """This phase's velocity [m/s] added along the normal in use (None: none)."""
        return None

    def admittance(self, ctl: Host, s: TickData, terms: LawTerms, f_contact: float) -> Any:
        """This phase's admittance velocity [m/s]; the integrators run (not while the
        robot holds the arm: no wind-up)."""
        if not ctl.st.robot_held:
            ctl.law.integrate(terms)
        return terms.v_adm


@register
class Seek(ContactPhase):
    """Toward the part along the touch normal until the force rises; the tared offset
    follows the sensor meanwhile (``controller.seek_tare_tau``), the probe still in the air."""

    name = "seek"

    def __init__(self) -> None:
        self.tracker: TrackedTare | None = None
        self._entered = -1  # the phase tick this seek began at

    def run(self, ctl: Host, s: TickData) -> Motion:
        tau = ctl.cfg.seek_tare_tau
        if tau > 0.0 and ctl.cfg.tare:
            if self.tracker is None or self._entered != ctl.st.phase_tick:
                self.tracker = TrackedTare(ctl.tool, ctl.st.offset_s, tau, SEEK_TARE_LAG, ctl.dt)
                self._entered = ctl.st.phase_tick
            state = s.state
            for i in range(len(state.samples_wrench_s)):
                self.tracker.add(state.samples_wrench_s[i], state.samples_tip_rot_w[i])
            ctl.st.offset_s = self.tracker.offset_s
        return super().run(ctl, s)

    def admittance(self, ctl: Host, s: TickData, terms: LawTerms, f_contact: float) -> Any:
        cfg, tick, x_ee, n = ctl.cfg, s.tick, s.x_ee, s.n
        v_adm_n = max(min(cfg.k_adm * terms.f_err, cfg.seek_speed), -cfg.seek_speed)
        v_adm = -v_adm_n * n
        threshold = max(cfg.contact_force, 5.0 * ctl.filtered_threshold(CONTACT_FILTER_TAU))
        start = ctl.st.seek_from if ctl.st.seek_from is not None else x_ee
        travel = float(np.dot(start - x_ee, ctl.st.touch_normal))
        seek_time_max = 2.0 * (cfg.approach_offset + cfg.seek_distance) / cfg.seek_speed + 2.0
        if f_contact > min(threshold, 0.5 * ctl.f_des + 0.25):
            ctl.enter("press", tick)
            ctl.law.f_int = 0.0
            press = ctl.phase_object("press")
            press.settled_since = tick  # type: ignore[attr-defined]
            press.f_entry = min(max(f_contact, 0.0), ctl.f_des)  # type: ignore[attr-defined]
        elif travel > cfg.approach_offset + cfg.seek_distance:
            ctl.fail(
                tick, f"seek: no contact within {cfg.seek_distance * 1e3:.0f} mm beyond "
                f"the nominal surface (travelled {travel * 1e3:.1f} mm)", x_ee, n,
            )  # fmt: skip
        elif ctl.elapsed(tick) > seek_time_max:
            ctl.fail(tick, f"seek: no contact after {ctl.elapsed(tick):.1f} s", x_ee, n)
        return v_adm


@register
class Press(ContactPhase):
    name = "press"

    def __init__(self) -> None:
        self.settled_since = -1  # the tick since which the force stayed within tolerance
        self.f_entry = 0.0  # N, the contact force when the seek touched

    def ramp_time(self, ctl: Host) -> float:
        """The set-point's rise [s]: a minimum-jerk curve from the touch's force to the
        press's target (:func:`press_target`) whose steepest rate is ``press_rate`` (0: a
        step)."""
        rate = ctl.cfg.press_rate
        return 1.875 * max(press_target(ctl) - self.f_entry, 0.0) / rate if rate > 0.0 else 0.0

    def ramping(self, ctl: Host, tick: int) -> bool:
        return ctl.elapsed(tick) < self.ramp_time(ctl)

    def force_setpoint(self, ctl: Host, s: TickData) -> float:
        """The set-point rises from the touch's force to the task's along a minimum-jerk
        curve (steepest at ``press_rate``), its rate coming to zero where it reaches the
        task's force (a linear rise with the force integral running overshot by 20-23 %
        on 14 of 38 held-out generator seeds: the integral wound up while the force lagged
        the rise)."""
        T = self.ramp_time(ctl)
        t = ctl.elapsed(s.tick)
        f_target = press_target(ctl)
        if t >= T:
            return f_target
        return self.f_entry + (f_target - self.f_entry) * min_jerk(t / T)[0]

    def admittance(self, ctl: Host, s: TickData, terms: LawTerms, f_contact: float) -> Any:
        """The admittance as in the trace once the set-point is reached; while it rises,
        the integrators hold, the rise's rate is fed forward through the tip's spring
        (the speed into the part that raises the force that fast) and the speed is capped
        at ``seek_speed`` (what the force loop can stop)."""
        if not self.ramping(ctl, s.tick):
            return super().admittance(ctl, s, terms, f_contact)
        T = self.ramp_time(ctl)
        rate = (press_target(ctl) - self.f_entry) / T * min_jerk(ctl.elapsed(s.tick) / T)[1]
        v_adm = terms.v_adm - (rate / ctl.k_probe) * s.n
        speed = float(np.linalg.norm(v_adm))
        cap = ctl.cfg.seek_speed
        return v_adm * (cap / speed) if speed > cap else v_adm

    def after_command(self, ctl: Host, s: TickData, f_settle: float) -> None:
        cfg, tick = ctl.cfg, s.tick
        f_target = press_target(ctl)
        tol = max(cfg.settle_tolerance * f_target, 4.0 * ctl.filtered_threshold(cfg.settle_tau))
        if abs(f_target - f_settle) > tol:
            self.settled_since = tick
        elif (tick - self.settled_since) * ctl.dt >= cfg.settle_time:
            if surveying_next(ctl):
                ctl.enter("survey", tick)  # the first touch: measure the part there first
            elif ctl.st.trace_tick < 0:
                start_trace(ctl, tick)
            else:  # back from a re-tare: the trace's clock resumes where the lift left it
                ctl.enter("trace", tick)
                ctl.reference.resume(tick, ctl.st.trace_tick, tick - ctl.st.lift_tick)
        if ctl.phase == "press" and ctl.elapsed(tick) > cfg.press_time_max:
            ctl.fail(
                tick, f"press: the normal force did not settle within "
                f"{cfg.press_time_max:.1f} s (low-passed {f_settle:.3f} N, wanted "
                f"{f_target:.3f} +- {tol:.3f} N)", s.x_ee, s.n,
            )  # fmt: skip


def press_target(ctl: Host) -> float:
    """The force [N] a press rises to: the task's, but at most ``controller.survey_force``
    before the survey circle when a re-tare follows it (the trace then starts from a press
    of its own): a hard press sinks the ball into the part, and the circle slid through
    that sink measures the sink, not the slope."""
    cfg = ctl.cfg
    if surveying_next(ctl) and cfg.survey_retare and cfg.tare and cfg.survey_force > 0.0:
        return min(ctl.f_des, cfg.survey_force)
    return ctl.f_des


def surveying_next(ctl: Host) -> bool:
    """The next slide is the survey circle's: the first touch, with a survey asked for."""
    return ctl.st.trace_tick < 0 and ctl.cfg.survey_radius > 0.0


def start_trace(ctl: Host, tick: int) -> None:
    """The trace begins at ``tick``: its clock starts there."""
    ctl.enter("trace", tick)
    ctl.st.trace_tick = tick


@register
class Survey(ContactPhase):
    """Once round a circle of ``controller.survey_radius`` through the touch point, in the
    tangent plane of the touch normal, under the force loop as in the trace but holding the
    probe's orientation and force direction (the touch normal), then the trace from the
    same point. Sliding every way, the friction
    turns with the slip while the slope stays: the estimator tells the two apart before the
    trace starts, where from rest it could not (static friction may tilt the force anywhere
    inside its cone) and a straight start confounds them along the motion. The angle
    follows a minimum-jerk curve, 0 to 2 pi, so the slide starts and ends at rest."""

    name = "survey"

    def __init__(self) -> None:
        self._entered = -1
        self._centre = np.zeros(3)
        self._b1 = np.array([1.0, 0.0, 0.0])
        self._b2 = np.array([0.0, 1.0, 0.0])

    def duration(self, ctl: Host) -> float:
        """The circle's time [s]: its circumference at a mean speed of survey_speed /
        1.875 (a minimum-jerk curve's peak over its mean)."""
        cfg = ctl.cfg
        return 1.875 * 2.0 * np.pi * cfg.survey_radius / cfg.survey_speed

    def run(self, ctl: Host, s: TickData) -> Motion:
        st, cfg = ctl.st, ctl.cfg
        if self._entered != st.phase_tick:  # a new survey: the circle from the touch point
            self._entered = st.phase_tick
            B = perpendicular_basis(st.touch_normal)
            self._b1, self._b2 = B[:, 0].copy(), B[:, 1].copy()
            self._centre = st.touch_point + cfg.survey_radius * self._b1
        T = self.duration(ctl)
        u = min(ctl.elapsed(s.tick) / T, 1.0)
        phi, rate = min_jerk(u)
        phi, dphi = 2.0 * np.pi * phi, 2.0 * np.pi * rate / T  # rad, rad/s
        c, sn = float(np.cos(phi)), float(np.sin(phi))
        rho = cfg.survey_radius
        s.x_des = self._centre - rho * (c * self._b1 + sn * self._b2)
        s.v_path = rho * dphi * (sn * self._b1 - c * self._b2)
        return super().run(ctl, s)

    def force_setpoint(self, ctl: Host, s: TickData) -> float:
        """The press's target (:func:`press_target`): the circle's force."""
        return press_target(ctl)

    def normal(self, ctl: Host, est_n: np.ndarray | None, sp: Setpoint | None) -> Any:
        """The touch normal: the probe keeps its orientation and force direction while the
        estimator measures (the estimate it would follow is what the circle is for)."""
        return ctl.st.touch_normal

    def after_command(self, ctl: Host, s: TickData, f_settle: float) -> None:
        if ctl.elapsed(s.tick) < self.duration(ctl):
            return
        start_trace(ctl, s.tick)
        if ctl.cfg.survey_retare and ctl.cfg.tare:
            # the circle took seconds of the sensor's drift: off the part and tared again
            # before the path's first metre (its clock held), down along what was measured
            normal = s.est_n if s.est_n is not None else s.n
            lift_for_retare(ctl, s, ctl.st.touch_point, normal, ctl.st.touch_nominal)


@register
class Trace(ContactPhase):
    name = "trace"

    def feedforward(self, ctl: Host, s: TickData, terms: LawTerms) -> np.ndarray | None:
        """Along the normal in use, the motion that keeps the tangential one on the surface
        the estimate measures (``controller.surface_feedforward``; the estimate's own
        normal, which the normal in use follows low-passed)."""
        if (
            not ctl.cfg.surface_feedforward
            or s.est_n_fast is None
            or ctl.normal_source != "estimate"
        ):
            return None
        return surface_feedforward(s.n, s.est_n_fast, terms.Omega_m @ terms.v_des)

    def normal(self, ctl: Host, est_n: np.ndarray | None, sp: Setpoint | None) -> Any:
        source = ctl.normal_source
        if source == "estimate" and est_n is not None:
            return est_n
        if source == "nominal" and sp is not None:
            return sp.n_nom
        return ctl.n0

    def after_command(self, ctl: Host, s: TickData, f_settle: float) -> None:
        tick, sp, st = s.tick, s.sp, ctl.st
        if (
            sp is not None
            and not sp.done
            and st.retare_next < len(ctl.retare_s)
            and sp.s >= ctl.retare_s[st.retare_next]
        ):
            st.retare_next += 1
            lift_for_retare(ctl, s, sp.x_des, s.n, sp.n_nom)
            return
        if sp is not None and sp.done:
            gap = ctl.reference.end_point - s.x_cnt_hat
            short = float(norm3(gap - float(np.dot(gap, s.n)) * s.n))  # along the surface
            if short > TRACE_END_TOLERANCE:  # the clock ran out with the probe behind
                ctl.fail(
                    tick, f"trace: the probe ended {short * 1e3:.1f} mm short of the path's "
                    f"end ({ctl.joint_at_limit(s.q)})", s.x_ee, s.n,
                )  # fmt: skip
                return
            ctl.st.retract_from = s.x_ee.copy()
            ctl.st.retract_normal = np.asarray(s.n, dtype=float).copy()
            ctl.enter("retract", tick)
        elif ctl.trace_limit is not None:
            # the trace's own time: since it began, less the clock's holds and lifts
            t = (tick - st.trace_tick - ctl.reference.time_debt_ticks) * ctl.dt
            if t > ctl.trace_limit:
                planned = (ctl.trace_limit - ctl.cfg.trace_time_margin) / 1.2
                ctl.fail(
                    tick, f"trace: not done after {t:.1f} s (planned {planned:.1f} s)",
                    s.x_ee, s.n,
                )  # fmt: skip


def lift_for_retare(
    ctl: Host, s: TickData, point: np.ndarray, normal: np.ndarray, nominal: np.ndarray
) -> None:
    """Off the part for a re-tare from this tick (the trace's clock held until the probe
    is back): it rises along ``normal`` and comes down again along it to ``point`` (the
    path point where the trace resumes; ``nominal`` the part's normal there)."""
    st = ctl.st
    st.lift_tick = s.tick
    st.touch_point = np.asarray(point, dtype=float).copy()
    st.touch_normal = np.asarray(normal, dtype=float).copy()
    st.touch_nominal = np.asarray(nominal, dtype=float).copy()
    st.retract_from = s.x_ee.copy()
    st.retract_normal = st.touch_normal
    ctl.enter("lift", s.tick)


def move_off(
    ctl: Host, s: TickData, normal: np.ndarray, distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Off the part: the ball centre's error [m] to the point ``distance`` along ``normal``
    from where it left the part (``retract_from``), and the velocity toward it [m/s]: a
    minimum-jerk move from the phase's start, its peak speed at most ``approach_speed`` and
    its peak acceleration at most ``move_accel``, followed with the position feedback. A
    step to the full speed, fed back alone, rang the joint servo of an outstretched arm:
    the ball rose 17 mm of a 10 mm lift and came down into the part."""
    cfg, st = ctl.cfg, ctl.st
    assert st.retract_from is not None
    T = move_off_time(cfg, distance)
    tau = ctl.elapsed(s.tick) / T if T > 0.0 else 1.0
    pos, rate = min_jerk(tau)
    x_ref = st.retract_from + normal * (distance * pos)
    v_ff = normal * (distance * rate / T) if tau < 1.0 else np.zeros(3)
    v = capped(v_ff + cfg.k_ee * (x_ref - s.x_ee), cfg.approach_speed)
    return st.retract_from + normal * distance - s.x_ee, v


def move_off_time(cfg: ControllerConfig, distance: float) -> float:
    """The duration [s] of a move off the part over ``distance`` [m]: a minimum-jerk
    profile's peak speed is 1.875 and its peak acceleration 5.77 times the mean's."""
    return max(1.875 * distance / cfg.approach_speed, math.sqrt(5.7735 * distance / cfg.move_accel))


@register
class Lift(Phase):
    """Off the part for a re-tare: the ball centre rises ``approach_offset`` along the
    normal from where the trace left off (the trace's clock held), then ``tare`` measures
    the sensor's offset in the air again, ``seek`` and ``press`` touch down at the same path
    point and the trace resumes."""

    name = "lift"
    in_contact = True  # it starts in contact: a fault retracts (its normal: Phase's)

    def run(self, ctl: Host, s: TickData) -> Motion:
        cfg, tick, st = ctl.cfg, s.tick, ctl.st
        e, v_des = move_off(ctl, s, st.touch_normal, cfg.approach_offset)
        if norm3(e) < cfg.approach_tolerance:
            st.hold_q = s.q.copy()
            st.seek_from = s.x_ee.copy()
            # the contact test's filters start again in the air (they held the trace's
            # force: the seek took that for a touch and pressed from 10 mm up, 2x f_des)
            ctl.f_contact.reset()
            ctl.f_settle.reset()
            ctl.enter("tare" if cfg.tare else "seek", tick)
        elif ctl.elapsed(tick) > cfg.retract_time_max:
            ctl.fail(
                tick, f"lift: {norm3(e) * 1e3:.1f} mm short of the re-tare point after "
                f"{ctl.elapsed(tick):.1f} s ({ctl.joint_at_limit(s.q)})", s.x_ee,
                st.touch_normal,
            )  # fmt: skip
        return Motion(None, v_des, v_des)


class Away(Phase):
    """Retract, done, failed: the normal is the one the probe leaves along."""

    def normal(self, ctl: Host, est_n: np.ndarray | None, sp: Setpoint | None) -> Any:
        return ctl.st.retract_normal


@register
class Retract(Away):
    name = "retract"
    in_contact = True

    def run(self, ctl: Host, s: TickData) -> Motion:
        cfg, tick, st = ctl.cfg, s.tick, ctl.st
        e, v_des = move_off(ctl, s, st.retract_normal, cfg.retract_distance)
        if norm3(e) < RETRACT_TOLERANCE:
            ctl.enter("failed" if st.fault else "done", tick)
        elif ctl.elapsed(tick) > cfg.retract_time_max:
            st.fault = (st.fault + "; " if st.fault else "") + (
                f"retract: {norm3(e) * 1e3:.1f} mm short after {cfg.retract_time_max:.1f} s "
                f"({ctl.joint_at_limit(s.q)})"
            )
            ctl.enter("failed", tick)
        return Motion(None, v_des, v_des)


@register
class Done(Away):
    name = "done"


@register
class Failed(Away):
    name = "failed"
