"""Typed messages exchanged over Zenoh, with explicit msgpack encode/decode.

Every message carries ``tick`` (the control tick it belongs to, >= 0), ``stamp`` (simulation
time of that tick [s]) and ``wall_ns`` (the sender's wall clock when it was made, for latency
measurements only; never used by the control law). Arrays are float64 of fixed shape, sent as
raw little-endian bytes so that a round trip is bit exact.

``decode`` rejects garbage, unknown types or schema versions, missing or extra fields, wrong
types or shapes and NaN/Inf with one exception type, :class:`MessageError`, naming the field.
Fields listed in ``_nan_ok`` may hold NaN (never Inf) where "no value" is meaningful.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from common.errors import MessageError

SCHEMA_VERSION = 2
# "failed": terminal, like "done", after a phase could not complete (the reason goes with it)
PHASES = (
    "approach", "tare", "seek", "press", "survey", "trace", "lift", "retract", "done",
    "failed",
)  # fmt: skip
# in contact and sliding under the force loop: the survey's circle at the path's start, the trace
SLIDING_PHASES = ("survey", "trace")
TERMINAL_PHASES = ("done", "failed")

M = TypeVar("M", bound="Message")
MAX_TICK = 2**40  # 35 years at 1 kHz: a larger tick is garbage, not a tick
_F64 = np.dtype(np.float64)
_F64_LE = np.dtype("<f8")  # the wire's; on a little-endian host the very dtype of float64 arrays


def arr(shape: tuple[int, ...]) -> Any:
    """A float64 array field of fixed ``shape`` (-1: any length along that axis)."""
    return field(metadata={"shape": shape})


def _le_bytes(v: np.ndarray) -> bytes:
    """An array's elements as little-endian float64 bytes, C order: as they are when they
    already are (every checked message's arrays on a little-endian host), else converted."""
    return v.tobytes() if v.dtype is _F64_LE else v.astype(_F64_LE).tobytes()


def now_ns() -> int:
    return time.time_ns()


_REGISTRY: dict[str, type[Message]] = {}


@dataclass(frozen=True, eq=False, kw_only=True)
class Message:
    tick: int
    stamp: float
    wall_ns: int

    _nan_ok: ClassVar[frozenset[str]] = frozenset()
    _choices: ClassVar[dict[str, tuple[str, ...]]] = {}
    _spec: ClassVar[list[tuple[str, Any, tuple[int, ...] | None]]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _REGISTRY[cls.__name__] = cls

    @classmethod
    def _fields_spec(cls) -> list[tuple[str, Any, tuple[int, ...] | None]]:
        spec = cls.__dict__.get("_spec_cache")
        if spec is None:
            import typing

            hints = typing.get_type_hints(cls)
            spec = [
                (f.name, hints[f.name], f.metadata.get("shape")) for f in dataclasses.fields(cls)
            ]
            cls._spec_cache = spec  # type: ignore[attr-defined]
        return spec

    def __post_init__(self) -> None:
        self.validate()
        self.check()

    @classmethod
    def unchecked(cls: type[M], **fields: Any) -> M:
        """Build without validation, for the 1 kHz producers (robot_sim's state and truth,
        the estimate, the controller's status and setpoint): ~10 us a message saved on the
        per-tick path. Safe because every receiver's ``decode`` validates in full; the one
        message an actuator obeys, :class:`JointVelocityCommand`, is always validated."""
        if len(fields) != len(cls._fields_spec()):
            missing = {f for f, _, _ in cls._fields_spec()} - set(fields)
            raise MessageError(
                cls.__name__, sorted(missing or set(fields))[0], "missing or unknown"
            )
        obj = object.__new__(cls)
        obj.__dict__.update(fields)
        return obj

    def check(self) -> None:
        """Checks across fields (lengths, order); MessageError naming the field. A decoder
        runs it too, so a message that decodes is one that could have been constructed."""

    def validate(self) -> None:
        """Check every field; fast path first, the precise error on failure."""
        d = self.__dict__
        for fname, tp, shape in self._fields_spec():
            v = d[fname]
            if shape is not None:
                if (
                    type(v) is not np.ndarray
                    or v.dtype != _F64
                    or (v.shape != shape if -1 not in shape else v.ndim != len(shape))
                ):
                    self._array_error(fname, v, shape)
                if fname in self._nan_ok:
                    if np.isinf(v).any():
                        raise MessageError(type(self).__name__, fname, "must not hold Inf")
                # one numpy call: v.v is finite iff every element is (overflow: check exactly)
                elif not math.isfinite(np.vdot(v, v)) and not np.isfinite(v).all():
                    raise MessageError(type(self).__name__, fname, "must be finite (NaN/Inf found)")
            elif type(v) is not tp:
                if tp is float and type(v) is int:
                    object.__setattr__(self, fname, float(v))
                    continue
                raise MessageError(
                    type(self).__name__, fname, f"must be a {tp.__name__}, got {v!r}"
                )
            elif tp is float:
                if not math.isfinite(v) and not (fname in self._nan_ok and math.isnan(v)):
                    raise MessageError(type(self).__name__, fname, f"must be finite, got {v!r}")
            elif tp is int:
                if fname == "tick" and not 0 <= v < MAX_TICK:
                    raise MessageError(
                        type(self).__name__, fname, f"must be in [0, 2**40), got {v}"
                    )
            elif tp is str:
                choices = self._choices.get(fname)
                if choices and v not in choices:
                    raise MessageError(
                        type(self).__name__, fname, f"must be one of {choices}, got {v!r}"
                    )

    def _array_error(self, fname: str, v: Any, shape: tuple[int, ...]) -> None:
        name = type(self).__name__
        if not isinstance(v, np.ndarray) or v.dtype != _F64:
            raise MessageError(name, fname, f"must be a float64 array, got {type(v).__name__}")
        if v.ndim != len(shape) or any(s != -1 and s != d for s, d in zip(shape, v.shape)):
            raise MessageError(name, fname, f"shape must be {shape}, got {v.shape}")

    def encode(self) -> bytes:
        out: dict[str, Any] = {"_t": type(self).__name__, "_v": SCHEMA_VERSION}
        d = self.__dict__
        for fname, _tp, shape in self._fields_spec():
            v = d[fname]
            out[fname] = [list(v.shape), _le_bytes(v)] if shape is not None else v
        return msgpack.packb(out, use_bin_type=True)

    @classmethod
    def decode(cls: type[M], payload: bytes) -> M:
        name = cls.__name__
        raw = _unpack_map(name, payload)
        spec = cls._fields_spec()
        if len(raw) != len(spec) + 2:
            extra = set(raw) - {f for f, _, _ in spec} - {"_t", "_v"}
            if extra:
                raise MessageError(name, sorted(extra)[0], "unknown field")
        obj = object.__new__(cls)
        setattr_ = object.__setattr__
        arrays: list[tuple[str, list[int], bytes]] = []
        for fname, tp, shape in spec:
            try:
                v = raw[fname]
            except KeyError:
                raise MessageError(name, fname, "missing") from None
            if shape is not None:
                arrays.append((fname, _array_dims(name, fname, v, shape), v[1]))
                continue
            elif tp is float:
                if type(v) is int:
                    v = float(v)
                if type(v) is not float:
                    raise MessageError(name, fname, f"must be a float, got {v!r}")
                if not math.isfinite(v) and not (fname in cls._nan_ok and math.isnan(v)):
                    raise MessageError(name, fname, f"must be finite, got {v!r}")
            elif tp is int:
                if type(v) is not int or (fname == "tick" and not 0 <= v < MAX_TICK):
                    raise MessageError(
                        name, fname, f"must be an int (tick in [0, 2**40)), got {v!r}"
                    )
            elif tp is bool:
                if type(v) is not bool:
                    raise MessageError(name, fname, f"must be a bool, got {v!r}")
            elif tp is str:
                if type(v) is not str:
                    raise MessageError(name, fname, f"must be a str, got {v!r}")
                choices = cls._choices.get(fname)
                if choices and v not in choices:
                    raise MessageError(name, fname, f"must be one of {choices}, got {v!r}")
            setattr_(obj, fname, v)
        _attach_arrays(obj, name, arrays, cls._nan_ok)
        obj.check()
        return obj

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for fname, _tp, shape in self._fields_spec():
            a, b = getattr(self, fname), getattr(other, fname)
            if shape is not None:
                if a.shape != b.shape or not np.array_equal(a, b, equal_nan=True):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _unpack_map(name: str, payload: bytes) -> dict[str, Any]:
    """The payload as a map whose type and schema version are ``name``'s."""
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(name, "<payload>", f"not valid msgpack ({exc})") from None
    if not isinstance(raw, dict):
        raise MessageError(name, "<payload>", f"must be a map, got {type(raw).__name__}")
    if raw.get("_t") != name:
        raise MessageError(name, "_t", f"message type must be {name!r}, got {raw.get('_t')!r}")
    if raw.get("_v") != SCHEMA_VERSION:
        raise MessageError(
            name, "_v", f"schema version must be {SCHEMA_VERSION}, got {raw.get('_v')!r}"
        )
    return raw


def _array_dims(name: str, fname: str, v: Any, shape: tuple[int, ...]) -> list[int]:
    """The dims of an encoded array ``[dims, float64 bytes]``, checked against ``shape``
    (-1: any length)."""
    if type(v) is not list or len(v) != 2 or type(v[0]) is not list or type(v[1]) is not bytes:
        raise MessageError(name, fname, "must be [shape, float64 bytes]")
    dims = v[0]
    if tuple(dims) != shape and (
        len(dims) != len(shape)
        or any(type(d) is not int or d < 0 or (s != -1 and s != d) for s, d in zip(shape, dims))
    ):
        raise MessageError(name, fname, f"shape must be {shape}, got {dims}")
    if len(v[1]) != 8 * math.prod(dims):
        raise MessageError(name, fname, f"{len(v[1])} bytes do not fill shape {dims}")
    return dims


def _attach_arrays(
    obj: object, name: str, arrays: list[tuple[str, list[int], bytes]], nan_ok: Any
) -> None:
    """One buffer for all arrays: a single finiteness check, then views into it."""
    flat = np.frombuffer(b"".join(a[2] for a in arrays), dtype="<f8").astype(np.float64)
    if not math.isfinite(np.vdot(flat, flat)):
        offset = 0
        for fname, _dims, data in arrays:
            part = flat[offset : offset + len(data) // 8]
            offset += len(data) // 8
            if fname in nan_ok:
                if np.isinf(part).any():
                    raise MessageError(name, fname, "must not hold Inf")
            elif not np.isfinite(part).all():
                raise MessageError(name, fname, "must be finite (NaN/Inf found)")
    offset = 0
    for fname, dims, data in arrays:
        n = len(data) // 8
        object.__setattr__(obj, fname, flat[offset : offset + n].reshape(dims))
        offset += n


def decode_any(payload: bytes) -> Message:
    """Decode a message of any registered type."""
    try:
        raw = msgpack.unpackb(payload, raw=False)
        name = raw["_t"]
    except Exception:
        raise MessageError("Message", "_t", "payload has no message type") from None
    cls = _REGISTRY.get(name) if isinstance(name, str) else None
    if cls is None:
        raise MessageError("Message", "_t", f"unknown message type {name!r}")
    return cls.decode(payload)


# --------------------------------------------------------------------------------------------
# The robot interface (published / taken by robot_sim, or by a driver for a real arm)


@dataclass(frozen=True, eq=False, kw_only=True)
class RobotState(Message):
    """The arm's state at ``tick``, after the command of ``tick - 1`` was applied.

    ``wrench_s``: the load the tool (probe) exerts on the F/T sensor, [fx fy fz tx ty tz] in
    [N, N m], sensor frame (contact force + tool weight + tool inertia, plus noise and bias).
    ``wrench_w``: the same wrench turned into the base (world) frame, gravity not removed.
    ``tip_pos_w`` / ``tip_rot_w``: the nominal (undeflected) probe tip pose from the arm's
    kinematics, T_world_tip. ``dq_applied``: the joint velocity applied last (the motion
    generator's, clamped); ``dq_target``: the command it moves toward (the last one through
    the link).

    The robot servos at ``run.dt`` and sends a state each control period: ``samples_*`` are
    every servo tick's sensor reading (sensor frame) and tip pose since the previous state,
    oldest first, the last one this tick's (``tick - len + 1 .. tick``), so the estimator
    sees every sensor sample whatever the control rate.
    """

    q: np.ndarray = arr((7,))  # rad
    dq: np.ndarray = arr((7,))  # rad/s
    dq_applied: np.ndarray = arr((7,))  # rad/s
    dq_target: np.ndarray = arr((7,))  # rad/s
    wrench_s: np.ndarray = arr((6,))
    wrench_w: np.ndarray = arr((6,))
    tip_pos_w: np.ndarray = arr((3,))  # m
    tip_rot_w: np.ndarray = arr((3, 3))
    stale: bool = False  # the last command was missing or too old and zero velocity was applied
    clamped: bool = False  # the last command was clamped to a limit
    late_ticks: int = 0  # real-time mode: ticks that overran the period so far
    dropped: int = 0  # commands that failed to decode so far
    # the robot's view of its link: State(k-1) published -> Command(k-1) received [us]
    # (-1: none arrived in time), and the ticks whose command missed its deadline so far
    command_latency_us: float = -1.0
    late_commands: int = 0
    samples_wrench_s: np.ndarray = arr((-1, 6))  # N, N m, sensor frame
    samples_wrench_w: np.ndarray = arr((-1, 6))  # the same in the world frame
    samples_tip_pos_w: np.ndarray = arr((-1, 3))  # m
    samples_tip_rot_w: np.ndarray = arr((-1, 3, 3))
    # a real arm's own view (services/franka): its mode as the robot reports it (libfranka's
    # RobotMode: "Idle", "Move", "Reflex", ...) and its current errors ("" while none);
    # robot_sim: "sim", ""
    robot_mode: str = ""
    robot_errors: str = ""

    @classmethod
    def single(cls, **fields: Any) -> RobotState:
        """A state whose one sample is its own reading and tip pose (a 1 kHz control rate,
        a log replayed tick by tick, a test)."""
        fields.setdefault("dq_target", fields["dq_applied"])
        for own in ("wrench_s", "wrench_w", "tip_pos_w", "tip_rot_w"):
            fields.setdefault("samples_" + own, np.asarray(fields[own], dtype=float)[None].copy())
        return cls(**fields)

    def check(self) -> None:
        n = len(self.samples_wrench_s)
        lengths = (len(self.samples_wrench_w), len(self.samples_tip_pos_w),
                   len(self.samples_tip_rot_w))  # fmt: skip
        if n < 1 or any(m != n for m in lengths):
            raise MessageError(
                "RobotState", "samples_wrench_s",
                f"samples: {n} wrenches, then {lengths} (one or more each, as many)",
            )  # fmt: skip
        if n > self.tick + 1:
            raise MessageError("RobotState", "samples_wrench_s",
                               f"{n} samples reach before tick 0 (tick {self.tick})")  # fmt: skip


@dataclass(frozen=True, eq=False, kw_only=True)
class JointVelocityCommand(Message):
    """Joint velocity command for ``tick`` (applied between tick and tick + 1) [rad/s]."""

    dq: np.ndarray = arr((7,))


@dataclass(frozen=True, eq=False, kw_only=True)
class GroundTruth(Message):
    """Simulator ground truth, for evaluation only: no controller or estimator reads it.

    With several contacts, points and normals are force-weighted means. Without contact the
    point and normal are NaN and the forces zero.
    """

    _nan_ok: ClassVar[frozenset[str]] = frozenset({"contact_pos_w", "normal_w"})

    in_contact: bool = False
    contact_pos_w: np.ndarray = arr((3,))  # m
    normal_w: np.ndarray = arr((3,))  # outward unit surface normal
    force_w: np.ndarray = arr((3,))  # N, total force of the surface on the probe
    f_n: float = 0.0  # N, normal component magnitude
    f_t: float = 0.0  # N, tangential component magnitude
    ball_pos_w: np.ndarray = arr((3,))  # m, true ball centre (with tip deflection)
    deflection: float = 0.0  # m, tip slide travel (positive: pushed into the probe)
    n_contacts: int = 0
    probe_axis_w: np.ndarray = arr((3,))  # unit probe axis, flange -> tip, of the true pose
    # the servo ticks of the control period ending here, and those of them in contact
    period_ticks: int = 1
    contact_ticks: int = 0


# --------------------------------------------------------------------------------------------
# Estimator, planner and controller


@dataclass(frozen=True, eq=False, kw_only=True)
class Estimate(Message):
    """Output of the estimator for ``tick``: surface normal, mu_bar and normal force."""

    n_hat: np.ndarray = arr((3,))  # filtered estimated outward normal (world)
    # the normal the controller aligns the probe with and presses along (world): n_hat, or
    # n_hat low-passed where the method's own noise would stir the motion it measures
    n_cmd: np.ndarray = arr((3,))
    n_raw: np.ndarray = arr((3,))  # this tick's unfiltered estimate
    f_s_w: np.ndarray = arr((3,))  # N, surface force on the probe, world, gravity removed
    f_n: float = 0.0  # N, friction-compensated normal force magnitude ||f_n_hat||
    mu_bar: float = 0.0
    mu_k: float = 0.0
    valid: bool = False  # the estimate was updated this tick


@dataclass(frozen=True, eq=False, kw_only=True)
class Setpoint(Message):
    """Planner setpoint for ``tick``: desired contact point and its path velocity."""

    x_des: np.ndarray = arr((3,))  # m, desired contact point (on the nominal surface)
    v_des: np.ndarray = arr((3,))  # m/s, path feed-forward velocity
    n_nom: np.ndarray = arr((3,))  # nominal outward normal there (workpiece model)
    s: float = 0.0  # m, arc length reached
    length: float = 0.0  # m, total path length
    done: bool = False  # the path end was reached


@dataclass(frozen=True, eq=False, kw_only=True)
class PathMsg(Message):
    """The whole timed trajectory (base frame): samples every ``resolution`` of arc length,
    each with its nominal normal, the time from the trace start and the planned speed."""

    points: np.ndarray = arr((-1, 3))  # m
    normals: np.ndarray = arr((-1, 3))  # unit outward normals of the nominal part
    s: np.ndarray = arr((-1,))  # m, arc length, increasing from 0
    t: np.ndarray = arr((-1,))  # s, time of each sample after the trace start, from 0
    v: np.ndarray = arr((-1,))  # m/s, planned speed at each sample (>= 0)
    duration: float = 0.0  # s, trace duration at the planned speed profile
    start_normal: np.ndarray = arr((3,))
    # m, arc lengths where the trace lifts off for a re-tare in the air (increasing)
    retare_s: np.ndarray = field(default_factory=lambda: np.zeros(0), metadata={"shape": (-1,)})

    def check(self) -> None:
        n = len(self.s)
        name = type(self).__name__
        if n < 2:
            raise MessageError(name, "s", f"a path needs at least 2 samples, got {n}")
        for fname in ("points", "normals", "t", "v"):
            if len(getattr(self, fname)) != n:
                raise MessageError(
                    name,
                    fname,
                    f"must have one row per sample ({n}), got {len(getattr(self, fname))}",
                )
        if self.s[0] != 0.0 or not np.all(np.diff(self.s) > 0):
            raise MessageError(name, "s", "must start at 0 and increase strictly")
        if self.t[0] != 0.0 or not np.all(np.diff(self.t) > 0):
            raise MessageError(name, "t", "must start at 0 and increase strictly")
        if np.any(self.v < 0):
            raise MessageError(name, "v", "speeds must be >= 0")
        r = self.retare_s
        if len(r) and (np.any(np.diff(r) <= 0) or r[0] <= 0.0 or r[-1] >= self.s[-1]):
            raise MessageError(
                name, "retare_s", "must increase strictly inside the path (0, its length)"
            )
        if np.any(np.abs(np.linalg.norm(self.normals, axis=1) - 1.0) > 1e-6):
            raise MessageError(name, "normals", "must be unit vectors")


@dataclass(frozen=True, eq=False, kw_only=True)
class ControllerStatus(Message):
    """The controller's view of ``tick`` (published with the command)."""

    _choices: ClassVar[dict[str, tuple[str, ...]]] = {"phase": PHASES}

    phase: str = "approach"
    v_des: np.ndarray = arr((3,))  # m/s, unprojected resolved-rate velocity (Algorithm 1's v_hat)
    v_cmd: np.ndarray = arr((3,))  # m/s, combined command of eq. (24) + precision terms
    v_contact: np.ndarray = arr((3,))  # m/s, v_des + omega_cmd x (-r n): commanded contact slip
    v_measured: np.ndarray = arr((3,))  # m/s, the same point's velocity from the measured dq
    n_used: np.ndarray = arr((3,))  # the normal the controller used this tick
    x_des: np.ndarray = arr((3,))  # m, desired contact point
    x_cnt_hat: np.ndarray = arr((3,))  # m, estimated contact point (eq. 6)
    f_des: float = 0.0  # N
    trace_tick: int = -1  # first tick of the trace phase (-1 before)
    alignment_deg: float = 0.0  # angle between probe axis and -n_used
    wrench_offset_s: np.ndarray = arr((6,))  # N, N m: the tared sensor offset (0 before)
    n_nom: np.ndarray = arr((3,))  # the nominal part's normal at x_des (the model's view)
    fault: str = ""  # why the run failed ("" while it has not); set with phase retract/failed


@dataclass(frozen=True, eq=False, kw_only=True)
class PhaseChange(Message):
    """Published by the controller when its phase changes (rare; for launcher/dashboards)."""

    _choices: ClassVar[dict[str, tuple[str, ...]]] = {"phase": PHASES}

    phase: str = "approach"
    reason: str = ""  # with "failed" (and a retract after a fault): what went wrong


@dataclass(frozen=True, eq=False, kw_only=True)
class RunControl(Message):
    """Run-level control from the launcher (e.g. stop)."""

    _choices: ClassVar[dict[str, tuple[str, ...]]] = {"command": ("stop",)}

    command: str = "stop"
