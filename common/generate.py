"""Seeded random scenarios: tasks nobody tuned forcetrace for.

``random_scenario(seed)`` draws a part (kind, size, pose in the arm's workspace), a path on
it (line, polyline or sinusoid, 40-150 mm), speed, force, friction, and a realistic cell
(docs/realism.md): F/T noise, unknown bias, drift and sample rate, command
delay and loss, and the real part moved and turned from its nominal pose. It returns the
raw scenario table (TOML-ready), validated by the same loader as any scenario file; a drawn
path the arm cannot reach is not filtered out here: the planner refuses it (exit 2), which
is part of what the generator tests. Two draws have their own streams (the rest of a seed's
scenario does not depend on them): the real part's shape error, for half the seeds another
shape than its CAD (:func:`shape_error`), and the start pose (robot.q0): 80 mm above the part
as a user sets it for a new part, the default start, Franka's ready pose, or beside the part
at any height from below its top to above it (the approach rises over a clearance plane
where it must).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.config import Scenario, scenario_from_dict
from common.geometry import matrix_to_rpy, rpy_to_matrix

KINDS = ("plane", "sine", "dome", "cylinder", "mesh")  # the kinds it knows how to draw
# kind "mesh": the example CAD parts (common/parts.py) and the half extents of the region of
# their part frame's xy a path may start in
MESH_PARTS = {"panel.stl": (0.1, 0.07), "blade.obj": (0.08, 0.012), "fillet.ply": (0.05, 0.03)}
PATH_KINDS = ("line", "polyline", "sine")


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _part(rng: np.random.Generator) -> tuple[dict[str, Any], float, float]:
    """(workpiece table, half extent in x, half extent in y) of the usable region."""
    kind = str(rng.choice(KINDS))
    wp: dict[str, Any] = {"kind": kind}
    if kind in ("plane", "sine"):
        lx, ly = rng.uniform(0.12, 0.3), rng.uniform(0.08, 0.3)
        wp["size"] = [round(lx, 4), round(ly, 4)]
        hx, hy = lx / 2 - 0.01, ly / 2 - 0.01
        if kind == "sine":
            wavelength = rng.uniform(0.06, 0.15)
            slope = rng.uniform(0.1, 0.35)  # max dz/dx: the normal swings by up to ~20 deg
            wp["wavelength"] = round(wavelength, 4)
            wp["amplitude"] = round(slope * wavelength / (2 * math.pi), 5)
    elif kind == "mesh":
        from common.parts import PARTS_DIR

        name = str(rng.choice(sorted(MESH_PARTS)))
        wp["file"] = str(PARTS_DIR / name)
        hx, hy = MESH_PARTS[name]
    elif kind == "dome":
        radius = rng.uniform(0.08, 0.3)
        height = rng.uniform(0.2, 0.6) * radius
        wp["radius"], wp["height"] = round(radius, 4), round(height, 4)
        footprint = math.sqrt(radius**2 - (radius - height) ** 2)
        hx = hy = min(radius * math.sin(math.radians(30)), footprint - 0.005) / math.sqrt(2)
    else:
        radius = rng.uniform(0.05, 0.2)
        length = rng.uniform(0.1, 0.3)
        wp["radius"], wp["length"] = round(radius, 4), round(length, 4)
        hx, hy = radius * math.sin(math.radians(35)), length / 2 - 0.01
    rpy = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi))
    wp["rpy"] = [round(v, 4) for v in rpy]
    wp["position"] = [
        round(rng.uniform(0.38, 0.65), 4),
        round(rng.uniform(-0.25, 0.25), 4),
        round(rng.uniform(0.0, 0.2), 4),
    ]
    wp["friction"] = 0.3  # nominal: the controller never uses it
    return wp, hx, hy


def _path(rng: np.random.Generator, hx: float, hy: float) -> dict[str, Any]:
    kind = str(rng.choice(PATH_KINDS))
    for _ in range(200):
        length = rng.uniform(0.04, 0.15)
        start = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])
        ang = rng.uniform(-math.pi, math.pi)
        end = start + length * np.array([math.cos(ang), math.sin(ang)])
        margin = 0.012 if kind == "sine" else 0.0
        if abs(end[0]) <= hx - margin and abs(end[1]) <= hy - margin:
            if kind != "sine" or (abs(start[0]) <= hx - margin and abs(start[1]) <= hy - margin):
                break
    else:  # a small part: a short line through its middle
        start, end = np.array([-hx / 2, 0.0]), np.array([hx / 2, 0.0])
        kind = "line"
    path: dict[str, Any] = {"kind": kind}
    if kind == "polyline":
        mid = 0.5 * (start + end)
        d = end - start
        w = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
        bend = mid + w * rng.uniform(-0.3, 0.3) * np.linalg.norm(d)
        bend = np.clip(bend, [-hx, -hy], [hx, hy])
        path["points"] = [[round(v, 5) for v in p] for p in (start, bend, end)]
    else:
        path["start"] = [round(v, 5) for v in start]
        path["end"] = [round(v, 5) for v in end]
        if kind == "sine":
            path["amplitude"] = round(rng.uniform(0.003, 0.01), 4)
            path["wavelength"] = round(rng.uniform(0.03, 0.08), 4)
    path["speed"] = round(rng.uniform(0.005, 0.04), 4)
    return path


def realistic_cell(rng: np.random.Generator, workpiece: dict[str, Any]) -> dict[str, Any]:
    """[world], [sensor] and [robot] tables of a realistic cell for this nominal part."""
    offset = _unit(rng) * rng.uniform(0.0, 0.003)  # m
    turn = _rotation_about(_unit(rng), math.radians(rng.uniform(0.0, 2.0)))
    R_world = turn @ rpy_to_matrix(workpiece["rpy"])
    world = {
        "position": [round(float(p + o), 6) for p, o in zip(workpiece["position"], offset)],
        "rpy": [round(v, 6) for v in matrix_to_rpy(R_world)],
        "friction": round(rng.uniform(0.1, 0.6), 3),
    }
    bias_f = _unit(rng) * rng.uniform(0.0, 1.0)
    bias_t = _unit(rng) * rng.uniform(0.0, 0.05)
    sensor = {
        "noise": round(rng.uniform(0.05, 0.15), 3),
        "torque_noise": 0.005,
        "bias": [round(v, 4) for v in (*bias_f, *bias_t)],
        "drift": 0.01,
        "rate": float(rng.choice([250.0, 500.0, 1000.0])),
    }
    robot = {
        "delay": round(rng.uniform(0.0, 0.003), 4),
        "packet_loss": round(rng.uniform(0.0, 0.01), 4),
    }
    return {"world": world, "sensor": sensor, "robot": robot}


def _start_at(target: np.ndarray, axis: np.ndarray) -> list[float] | None:
    """robot.q0 with the probe tip at ``target`` [m] pointing along ``axis`` (None if the
    arm cannot)."""
    from common.config import ProbeConfig, RobotConfig
    from common.errors import KinematicsError
    from common.kinematics import ArmKinematics

    try:
        q = ArmKinematics(ProbeConfig()).solve_ik(target, axis, np.asarray(RobotConfig().q0))
    except KinematicsError:
        return None
    return [round(float(v), 6) for v in q]


def start_above(workpiece: dict[str, Any], height: float = 0.08) -> list[float] | None:
    """robot.q0 with the probe ``height`` above the part's origin along its z axis, pointing
    at it, as a user sets the start pose for a new part (None if the arm cannot)."""
    z = rpy_to_matrix(workpiece["rpy"])[:, 2]
    return _start_at(np.asarray(workpiece["position"], dtype=float) + height * z, -z)


FRANKA_READY = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)  # rad: Franka's ready pose
SHAPE_SHARE = 0.5  # of the seeds whose real part differs in shape from its CAD


def shape_error(
    workpiece: dict[str, Any], seed: int, path: dict[str, Any] | None = None
) -> tuple[str, dict[str, Any]]:
    """(what, [world] keys) of a seed's shape error, from its own stream: for half the seeds
    the real part is another shape than its CAD (a dome 10 % wider or 15 % higher or flatter,
    or, for half of those, a bump or dent of 0.3-1 mm and 12-30 mm radius where the path
    crosses it; a cylinder's radius within 3 %; a sine 12 % higher or lower and 5 % longer or
    shorter; a flat plate warped as a sine of 0.5-2 mm over 100-300 mm; a mesh part scaled by
    0.97-1.03 across and 0.9-1.1 in height, the real mesh another than its CAD); ("", {}) for
    the rest. ``path``: the seed's [path] table (where a bump goes; None: the part's middle)."""
    rng = np.random.default_rng([seed, 0x5A4E])
    if rng.uniform() >= SHAPE_SHARE:
        return "", {}
    kind = workpiece["kind"]
    if kind == "mesh":
        own = np.random.default_rng([seed, 0x3E5])
        sxy = own.uniform(0.97, 1.03, size=2)
        sz = own.uniform(0.9, 1.1)
        return "mesh scaled", {"scale": [round(float(v), 5) for v in (*sxy, sz)]}
    if kind == "dome" and np.random.default_rng([seed, 0xB0B]).uniform() < 0.5:
        bump = _bump(seed, path)
        return ("dome bump" if bump[2] > 0 else "dome dent"), {"bump": bump}
    if kind == "dome":
        r = workpiece["radius"] * rng.uniform(0.9, 1.1)
        h = min(workpiece["height"] * rng.uniform(0.85, 1.15), 0.95 * r)
        return "dome reshaped", {"radius": round(r, 5), "height": round(h, 5)}
    if kind == "cylinder":
        return "cylinder radius", {
            "radius": round(workpiece["radius"] * rng.uniform(0.97, 1.03), 5)
        }
    if kind == "sine":
        return "sine reshaped", {
            "amplitude": round(workpiece["amplitude"] * rng.uniform(0.88, 1.12), 6),
            "wavelength": round(workpiece["wavelength"] * rng.uniform(0.95, 1.05), 5),
        }  # fmt: skip
    return "plate warped", {
        "kind": "sine", "amplitude": round(rng.uniform(0.0005, 0.002), 6),
        "wavelength": round(rng.uniform(0.1, 0.3), 4),
    }  # fmt: skip


def _bump(seed: int, path: dict[str, Any] | None) -> list[float]:
    """A bump (or, for half, a dent) of 0.3-1 mm and 12-30 mm radius centred on a random
    point of the path's straight span (start to end, or its first to last corner), 0-5 mm
    aside of it, from its own stream: [x, y, height, radius] of ``workpiece.bump``."""
    rng = np.random.default_rng([seed, 0xB0C])
    radius = rng.uniform(0.012, 0.03)
    height = rng.uniform(0.0003, 0.001) * (1.0 if rng.uniform() < 0.5 else -1.0)
    if path is None:
        a = b = np.zeros(2)
    elif "points" in path:
        a, b = np.asarray(path["points"][0], float), np.asarray(path["points"][-1], float)
    else:
        a, b = np.asarray(path["start"], float), np.asarray(path["end"], float)
    c = a + rng.uniform(0.25, 0.75) * (b - a)
    d = b - a
    side = np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-9)
    c = c + side * rng.uniform(-0.005, 0.005)
    return [
        round(float(c[0]), 5),
        round(float(c[1]), 5),
        round(float(height), 6),
        round(float(radius), 5),
    ]


START_KINDS = ("above", "default", "ready", "beside")


def start_beside(workpiece: dict[str, Any], rng: np.random.Generator) -> list[float] | None:
    """robot.q0 with the probe pointing down 150-250 mm beside the part's origin (base xy, a
    random bearing) and from 50 mm below to 100 mm above it (None if the arm cannot)."""
    bearing = rng.uniform(-math.pi, math.pi)
    dist, dz = rng.uniform(0.15, 0.25), rng.uniform(-0.05, 0.1)
    p = np.asarray(workpiece["position"], dtype=float)
    target = p + np.array([dist * math.cos(bearing), dist * math.sin(bearing), dz])
    return _start_at(target, np.array([0.0, 0.0, -1.0]))


def starts_in_part(workpiece: dict[str, Any], q0: list[float] | None) -> bool:
    """Whether the probe's ball at ``q0`` (None: the default start) is in the part (its
    centre under the surface, or nearer it than the ball's radius): no cell is set up with
    its part round the tool."""
    from common.approach import clearance_violation
    from common.config import ProbeConfig, RobotConfig
    from common.kinematics import ArmKinematics
    from common.surfaces import Surface

    probe = ProbeConfig()
    q = np.asarray(RobotConfig().q0 if q0 is None else q0, dtype=float)
    ball = ArmKinematics(probe).forward(q)[0]
    surface = Surface(scenario_from_dict({"workpiece": workpiece}).workpiece)
    return clearance_violation(surface, ball[None, :], probe.radius) is not None


def start_pose(workpiece: dict[str, Any], seed: int) -> tuple[str, list[float] | None]:
    """(how, robot.q0) of a seed's start, from its own stream; None: the default start. A
    start inside the part or touching it (``starts_in_part``: a part placed round the
    default or ready pose) is one above it instead."""
    rng = np.random.default_rng([seed, 0x57A7])
    kind = START_KINDS[int(rng.integers(len(START_KINDS)))]
    q0: list[float] | None = None
    if kind == "ready":
        q0 = list(FRANKA_READY)
    elif kind != "default":
        q0 = start_beside(workpiece, rng) if kind == "beside" else start_above(workpiece)
    if kind == "above":
        return kind, q0
    if (kind == "beside" and q0 is None) or starts_in_part(workpiece, q0):
        return "above", start_above(workpiece)
    return kind, q0


def random_scenario_dict(seed: int) -> dict[str, Any]:
    """The raw scenario table drawn from ``seed`` (the same seed, the same scenario)."""
    rng = np.random.default_rng([seed, 0x5CE7])
    workpiece, hx, hy = _part(rng)
    data: dict[str, Any] = {
        "name": f"random_{seed}",
        "mode": "lockstep",
        "seed": int(seed),
        "workpiece": workpiece,
        "path": _path(rng, hx, hy),
        "task": {"force": round(rng.uniform(1.0, 5.0), 2)},
    }
    data.update(realistic_cell(rng, workpiece))
    data["world"].update(shape_error(workpiece, seed, data["path"])[1])
    _, q0 = start_pose(workpiece, seed)
    if q0 is not None:
        data["robot"]["q0"] = q0
    return data


def random_scenario(seed: int) -> Scenario:
    return scenario_from_dict(random_scenario_dict(seed))
