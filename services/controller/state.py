"""The controller's state, declared in one place: what persists across ticks and phases
(:class:`ControllerState`) and what one tick derives from its inputs (:class:`TickData`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.messages import RobotState, Setpoint
from services.controller.tasks import Jacobians


@dataclass
class ControllerState:
    """Across ticks; each phase keeps its own state besides (``services.controller.phases``)."""

    retract_normal: np.ndarray  # unit, world: the direction the probe leaves along
    q_posture: np.ndarray  # rad, the posture the null space pulls toward
    phase: str = "approach"
    phase_tick: int = 0  # the tick the phase was entered
    fault: str = ""  # why the run will end in "failed" ("" while none)
    trace_tick: int = -1  # the tick the trace began (-1: not yet)
    offset_s: np.ndarray = field(default_factory=lambda: np.zeros(6))  # N, N m: the tare
    force_noise: float = 0.0  # N, per-axis sensor noise measured at the tare
    hold_q: np.ndarray | None = None  # rad, held during the tare
    seek_from: np.ndarray | None = None  # m, the ball centre where the seek began
    retract_from: np.ndarray | None = None  # m, the ball centre where the retract began
    # the point and normal the next seek touches down at: the path's start, then (after a
    # lift for a re-tare) the path point the trace left off at
    touch_point: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m
    touch_normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    touch_nominal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    lift_tick: int = -1  # the tick the last lift began (-1: none)
    retare_next: int = 0  # the index of the next planned lift
    robot_held: bool = False  # the robot held the arm (a stale-command stop) this tick
    estimate_held: bool = False  # the motion is held for a late estimate this tick


@dataclass(slots=True)
class TickData:
    """One tick's inputs as the controller derived them (world frame)."""

    tick: int
    state: RobotState
    q: np.ndarray  # rad
    J: Jacobians
    f_s: np.ndarray  # N, the contact force (tared, the tool's weight removed)
    x_ee: np.ndarray  # m, the ball centre with the tip's deflection
    est_n: np.ndarray | None  # the estimated normal brought to this tick
    est_n_fast: np.ndarray | None  # the estimate's own normal (n_hat: not low-passed)
    sp: Setpoint | None  # the trajectory's setpoint (trace only)
    n: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the normal in use
    x_cnt_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m, eq. 6
    f_n: float = 0.0  # N, the normal force along n
    in_trace: bool = False
    x_des: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m, desired contact
    v_path: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s, feed-forward
