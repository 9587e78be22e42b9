"""Message round trips and every rejection path of decode."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from common.errors import MessageError
from common.messages import (
    ControllerStatus,
    Estimate,
    GroundTruth,
    JointVelocityCommand,
    PathMsg,
    RobotState,
    Setpoint,
    decode_any,
)


def robot_state(**over) -> RobotState:
    kw = dict(
        tick=5, stamp=0.005, wall_ns=123, q=np.arange(7.0), dq=np.ones(7) * 0.1,
        dq_applied=np.ones(7) * 0.2, wrench_s=np.arange(6.0), wrench_w=-np.arange(6.0),
        tip_pos_w=np.array([0.5, 0.0, 0.2]), tip_rot_w=np.eye(3), stale=True, late_ticks=2,
    )  # fmt: skip
    kw.update(over)
    return RobotState.single(**kw)


def test_round_trip_is_bit_exact() -> None:
    rng = np.random.default_rng(1)
    m = robot_state(q=rng.standard_normal(7), tip_rot_w=rng.standard_normal((3, 3)))
    back = RobotState.decode(m.encode())
    assert back == m
    assert back.q.tobytes() == m.q.tobytes()
    assert back.stale is True and back.late_ticks == 2


@pytest.mark.parametrize(
    "msg",
    [
        JointVelocityCommand(tick=0, stamp=0.0, wall_ns=0, dq=np.linspace(-1, 1, 7)),
        GroundTruth(
            tick=3, stamp=0.003, wall_ns=1, in_contact=False, contact_pos_w=np.full(3, np.nan),
            normal_w=np.full(3, np.nan), force_w=np.zeros(3), ball_pos_w=np.ones(3),
            probe_axis_w=np.array([0, 0, -1.0]),
        ),
        Estimate(tick=1, stamp=0.001, wall_ns=1, n_hat=np.array([0, 0, 1.0]),
                 n_cmd=np.array([0, 0, 1.0]), n_raw=np.ones(3),
                 f_s_w=np.ones(3), mu_bar=0.3, valid=True),
        Setpoint(tick=1, stamp=0.0, wall_ns=1, x_des=np.ones(3), v_des=np.zeros(3),
                 n_nom=np.array([0, 0, 1.0]), s=0.1, length=0.2, done=True),
        PathMsg(tick=0, stamp=0.0, wall_ns=1, points=np.ones((5, 3)),
                normals=np.tile([0, 0, 1.0], (5, 1)), s=np.arange(5.0), t=np.arange(5.0) / 2,
                v=np.ones(5), duration=2.0, start_normal=np.array([0, 0, 1.0])),
        ControllerStatus(tick=9, stamp=0.009, wall_ns=1, phase="trace", v_des=np.ones(3),
                         v_cmd=np.ones(3), v_contact=np.ones(3), v_measured=np.ones(3),
                         n_used=np.array([0, 0, 1.0]), x_des=np.ones(3), x_cnt_hat=np.ones(3),
                         f_des=2.0, trace_tick=4, wrench_offset_s=np.arange(6.0),
                         n_nom=np.array([0, 0, 1.0]), fault="seek: no contact"),
    ],
)  # fmt: skip
def test_every_type_round_trips(msg) -> None:
    back = type(msg).decode(msg.encode())
    assert back == msg
    assert decode_any(msg.encode()) == msg


def test_garbage_bytes_rejected() -> None:
    with pytest.raises(MessageError, match="not valid msgpack|must be a map"):
        RobotState.decode(b"\xc1\xff\x00garbage")
    with pytest.raises(MessageError, match="must be a map"):
        RobotState.decode(msgpack.packb([1, 2, 3]))


def _raw(m) -> dict:
    return msgpack.unpackb(m.encode())


def test_nan_and_inf_rejected_naming_the_field() -> None:
    with pytest.raises(MessageError, match=r"RobotState\.q: must be finite"):
        robot_state(q=np.array([0, 0, 0, math.nan, 0, 0, 0.0]))
    raw = _raw(robot_state())
    raw["wrench_w"][1] = np.array([0, 0, math.inf, 0, 0, 0.0]).tobytes()
    with pytest.raises(MessageError, match=r"RobotState\.wrench_w: must be finite"):
        RobotState.decode(msgpack.packb(raw))
    raw = _raw(robot_state())
    raw["stamp"] = math.nan
    with pytest.raises(MessageError, match=r"RobotState\.stamp"):
        RobotState.decode(msgpack.packb(raw))


def test_nan_allowed_only_where_declared_but_never_inf() -> None:
    nan3 = np.full(3, np.nan)
    g = GroundTruth(tick=0, stamp=0.0, wall_ns=0, contact_pos_w=nan3, normal_w=nan3.copy(),
                    force_w=np.zeros(3), ball_pos_w=np.zeros(3),
                    probe_axis_w=np.zeros(3))  # fmt: skip
    assert np.isnan(GroundTruth.decode(g.encode()).contact_pos_w).all()
    with pytest.raises(MessageError, match="contact_pos_w: must not hold Inf"):
        GroundTruth(tick=0, stamp=0.0, wall_ns=0, contact_pos_w=np.full(3, np.inf),
                    normal_w=np.zeros(3), force_w=np.zeros(3), ball_pos_w=np.zeros(3),
                    probe_axis_w=np.zeros(3))  # fmt: skip


def test_wrong_shape_rejected() -> None:
    with pytest.raises(MessageError, match=r"RobotState\.q: shape must be \(7,\)"):
        robot_state(q=np.zeros(6))
    raw = _raw(robot_state())
    raw["q"] = [[6], np.zeros(6).tobytes()]
    with pytest.raises(MessageError, match=r"RobotState\.q: shape must be"):
        RobotState.decode(msgpack.packb(raw))
    raw = _raw(robot_state())
    raw["q"] = [[7], np.zeros(6).tobytes()]
    with pytest.raises(MessageError, match=r"RobotState\.q: .*bytes do not fill"):
        RobotState.decode(msgpack.packb(raw))


def _drop_dq(raw: dict) -> None:
    del raw["dq"]


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda r: r.update(tick="5"), r"RobotState\.tick"),
        (lambda r: r.update(stale=1), r"RobotState\.stale"),
        (lambda r: r.update(_v=99), "schema version must be 2, got 99"),
        (lambda r: r.update(_t="JointVelocityCommand"), "message type must be 'RobotState'"),
        (_drop_dq, r"RobotState\.dq: missing"),
        (lambda r: r.update(extra=1), r"RobotState\.extra: unknown field"),
        (lambda r: r.update(tick=-1), r"RobotState\.tick"),
    ],
    ids=["tick-type", "bool-type", "version", "type", "missing", "unknown", "negative-tick"],
)
def test_wrong_types_versions_and_fields_rejected(mutate, match: str) -> None:  # type: ignore[no-untyped-def]
    raw = _raw(robot_state())
    mutate(raw)
    with pytest.raises(MessageError, match=match):
        RobotState.decode(msgpack.packb(raw))


def test_unknown_phase_rejected() -> None:
    with pytest.raises(MessageError, match="phase: must be one of"):
        ControllerStatus.decode(
            msgpack.packb({**_raw(ControllerStatus(
                tick=0, stamp=0.0, wall_ns=0, v_des=np.ones(3), v_cmd=np.ones(3),
                v_contact=np.ones(3), v_measured=np.ones(3), n_used=np.ones(3),
                x_des=np.ones(3), x_cnt_hat=np.ones(3), wrench_offset_s=np.zeros(6),
                n_nom=np.ones(3))), "phase": "flying"})
        )  # fmt: skip


def _path(n: int = 5, **override: object) -> dict:
    fields = dict(
        tick=0, stamp=0.0, wall_ns=1, points=np.ones((n, 3)), normals=np.tile([0, 0, 1.0], (n, 1)),
        s=np.arange(float(n)), t=np.arange(float(n)) / 2, v=np.ones(n), duration=2.0,
        start_normal=np.array([0, 0, 1.0]),
    )  # fmt: skip
    fields.update(override)
    return fields


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"t": np.arange(4.0)}, "t"),  # one row short
        ({"points": np.ones((6, 3))}, "points"),
        ({"s": np.array([0.0, 1.0, 1.0, 2.0, 3.0])}, "s"),  # not increasing
        ({"t": np.array([0.0, 1.0, 0.5, 2.0, 3.0])}, "t"),
        ({"v": -np.ones(5)}, "v"),
        ({"normals": np.ones((5, 3))}, "normals"),  # not unit
        ({"retare_s": np.array([1.0, 0.5])}, "retare_s"),  # not increasing
        ({"retare_s": np.array([0.0])}, "retare_s"),  # at the start: no trace to resume
        ({"retare_s": np.array([99.0])}, "retare_s"),  # beyond the end
    ],
)
def test_an_inconsistent_trajectory_is_rejected_on_decode(override: dict, field: str) -> None:
    """Cross-field checks run on every decode path: a payload that no constructor could
    have made is refused, naming the field."""
    good = PathMsg(**_path())
    raw = msgpack.unpackb(good.encode())
    for k, v in override.items():
        raw[k] = [list(v.shape), v.astype("<f8").tobytes()]
    with pytest.raises(MessageError, match=field):
        PathMsg.decode(msgpack.packb(raw))
    with pytest.raises(MessageError, match=field):
        PathMsg(**_path(**override))


def test_absurd_ticks_are_rejected() -> None:
    """A tick of 2**64-1 (the reported wedge) or any beyond 2**40 is garbage on decode."""
    cmd = JointVelocityCommand(tick=3, stamp=0.0, wall_ns=1, dq=np.zeros(7))
    raw = msgpack.unpackb(cmd.encode())
    for bad in (2**64 - 1, 2**40, -1):
        raw["tick"] = bad
        with pytest.raises(MessageError, match="tick"):
            JointVelocityCommand.decode(msgpack.packb(raw))
    raw["tick"] = 2**40 - 1
    assert JointVelocityCommand.decode(msgpack.packb(raw)).tick == 2**40 - 1


def test_unchecked_needs_every_field_and_round_trips_like_the_checked_one() -> None:
    kw = dict(tick=1, stamp=0.001, wall_ns=1, n_hat=np.array([0, 0, 1.0]),
              n_cmd=np.array([0, 0, 1.0]), n_raw=np.ones(3),
              f_s_w=np.ones(3), f_n=2.0, mu_bar=0.3, mu_k=0.2, valid=True)  # fmt: skip
    fast = Estimate.unchecked(**kw)
    assert Estimate.decode(fast.encode()) == Estimate(**kw)
    kw.pop("mu_k")
    with pytest.raises(MessageError, match="mu_k"):
        Estimate.unchecked(**kw)
