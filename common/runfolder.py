"""The run folder (a public contract): scenario.toml, samples.csv, metrics.json.

``samples.csv`` has one row per tick, SI units, base frame; the first columns are the
contract's (docs/cli.md), extra columns follow. ``metrics.json`` covers the trace phase only.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Scenario, scenario_to_toml
from common.geometry import angle_between_deg
from common.messages import ControllerStatus, Estimate, GroundTruth, PathMsg

CONTRACT_COLUMNS = [
    "t", "phase", "x_des", "y_des", "z_des", "x_cnt", "y_cnt", "z_cnt",
    "n_true_x", "n_true_y", "n_true_z", "n_hat_x", "n_hat_y", "n_hat_z",
    "f_x", "f_y", "f_z", "f_n_true", "f_t_true", "mu_hat", "f_des", "in_contact",
]  # fmt: skip
EXTRA_COLUMNS = [
    "tick", "x_hat_cnt", "y_hat_cnt", "z_hat_cnt", "deflection", "f_n_hat", "alignment_deg",
    "n_raw_x", "n_raw_y", "n_raw_z", "estimate_valid", "axis_x", "axis_y", "axis_z",
    "period_ticks", "contact_ticks", "n_used_x", "n_used_y", "n_used_z",
]  # fmt: skip
COLUMNS = CONTRACT_COLUMNS + EXTRA_COLUMNS


@dataclass
class Samples:
    """Per-tick samples as columns (numpy arrays once finished)."""

    rows: list[list[Any]] = field(default_factory=list)

    def add(self, truth: GroundTruth, est: Estimate, status: ControllerStatus) -> None:
        c = truth.contact_pos_w
        nt = truth.normal_w
        self.rows.append(
            [
                truth.stamp,
                status.phase,
                *status.x_des,
                *c,
                *nt,
                *est.n_hat,
                *est.f_s_w,
                truth.f_n,
                truth.f_t,
                est.mu_bar,
                status.f_des,
                int(truth.in_contact),
                truth.tick,
                *status.x_cnt_hat,
                truth.deflection,
                est.f_n,
                status.alignment_deg,
                *est.n_raw,
                int(est.valid),
                *truth.probe_axis_w,
                truth.period_ticks,
                truth.contact_ticks,
                *status.n_used,
            ]
        )

    def __len__(self) -> int:
        return len(self.rows)

    def column(self, name: str) -> np.ndarray:
        i = COLUMNS.index(name)
        if name == "phase":
            return np.array([r[i] for r in self.rows])
        return np.array([r[i] for r in self.rows], dtype=float)

    def write_csv(self, path: Path) -> None:
        with path.open("w") as fh:
            fh.write(",".join(COLUMNS) + "\n")
            for r in self.rows:
                fh.write(
                    ",".join(
                        v
                        if isinstance(v, str)
                        else repr(float(v))
                        if isinstance(v, float)
                        else str(v)
                        for v in r
                    )
                )
                fh.write("\n")


# The headline metrics every table shows (report, compare, benchmarks): key, label, format.
SUMMARY_METRICS: tuple[tuple[str, str, str], ...] = (
    ("path_error_rms_mm", "path error RMS [mm]", ".4f"),
    ("path_error_max_mm", "path error max [mm]", ".3f"),
    ("lateral_error_rms_mm", "lateral error RMS [mm]", ".4f"),
    ("tracking_error_rms_mm", "tracking error RMS [mm]", ".3f"),
    ("force_error_rms_n", "normal force error RMS [N]", ".4f"),
    ("normal_error_rms_deg", "normal error RMS [deg]", ".3f"),
    ("normal_error_max_deg", "normal error max [deg]", ".2f"),
    ("used_normal_error_rms_deg", "controller's normal error RMS [deg]", ".3f"),
    ("no_contact_ticks", "trace ticks without contact", "d"),
    ("coverage", "path coverage", ".3f"),
    ("mu_hat_final", "mu_hat at the end", ".3f"),
)


def format_metric(metrics: dict, key: str, fmt: str) -> str:
    """One metric formatted, or ``n/a`` where it is missing, null in metrics.json or not a
    finite number (never ``nan``)."""
    v = metrics.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return "n/a"
    return format(v, fmt)


def read_samples_csv(path: Path) -> dict[str, np.ndarray]:
    """samples.csv as a dict of columns (``phase`` as strings, the rest float)."""
    with path.open() as fh:
        header = fh.readline().strip().split(",")
        rows = [line.rstrip("\n").split(",") for line in fh if line.strip()]
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [r[j] for r in rows]
        out[name] = np.array(col) if name == "phase" else np.array(col, dtype=float)
    return out


def point_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point to a polyline [same units], vectorised in chunks."""
    a = poly[:-1]
    ab = poly[1:] - a
    ab2 = np.maximum((ab * ab).sum(axis=1), 1e-30)
    out = np.empty(len(points))
    for start in range(0, len(points), 256):
        p = points[start : start + 256, None, :]
        t = np.clip(((p - a) * ab).sum(axis=2) / ab2, 0.0, 1.0)
        d = p - (a + t[..., None] * ab)
        out[start : start + 256] = np.sqrt((d * d).sum(axis=2)).min(axis=1)
    return out


NEAR_M = 0.02  # m: segments within this much of the nearest (3-D) are candidates


def lateral_error(
    points: np.ndarray, normals: np.ndarray, poly: np.ndarray, margin: float | None = None
) -> np.ndarray:
    """Distance of each point to the polyline measured in the point's tangent plane [m].

    The polyline is projected onto the plane through the point normal to its (true) normal,
    and the distance is taken there: a part sitting higher or lower than the nominal one
    moves the trace along the normal, which force control absorbs; what is left is the error
    a user sees on the part. Only segments within 20 mm (3-D) of the nearest are looked at.

    ``margin`` [m]: look only at segments whose bounding boxes come within ``margin`` of the
    points' box (a few points close together, e.g. a live view's batch); the result is the
    whole polyline's to the bit, because where a point's nearest segment is not well inside
    the margin the whole polyline is looked at instead.
    """
    a = poly[:-1]
    ab = poly[1:] - a
    if margin is not None and len(points):
        lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
        b = poly[1:]
        near = ((np.maximum(a, b) >= lo) & (np.minimum(a, b) <= hi)).all(axis=1)
        if near.any():
            out, nearest = _lateral_error(points, normals, a[near], ab[near])
            if float(nearest.max()) + NEAR_M < margin:
                return out
    return _lateral_error(points, normals, a, ab)[0]


def _lateral_error(
    points: np.ndarray, normals: np.ndarray, a: np.ndarray, ab: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Tangent-plane distances to the segments ``a .. a + ab`` and each point's 3-D distance
    to the nearest segment [m]. Component by component: (points x segments) arrays, no
    reductions over a length-3 axis (numpy's slowest case: 6x)."""
    out = np.empty(len(points))
    nearest = np.empty(len(points))
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = ab[:, 0], ab[:, 1], ab[:, 2]
    ab2_3d = np.maximum(bx * bx + by * by + bz * bz, 1e-30)
    chunk = max(1, 1_000_000 // max(len(a), 1))
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk]
        nrm = normals[start : start + chunk]
        px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        nx, ny, nz = nrm[:, 0:1], nrm[:, 1:2], nrm[:, 2:3]
        # point -> segment start, and the segments' directions, in the tangent plane
        dx, dy, dz = ax - px, ay - py, az - pz
        dn = dx * nx + dy * ny + dz * nz
        dx, dy, dz = dx - dn * nx, dy - dn * ny, dz - dn * nz
        bn = bx * nx + by * ny + bz * nz
        tx, ty, tz = bx - bn * nx, by - bn * ny, bz - bn * nz
        ab2 = np.maximum(tx * tx + ty * ty + tz * tz, 1e-30)
        t = np.clip(-(dx * tx + dy * ty + dz * tz) / ab2, 0.0, 1.0)
        ex, ey, ez = dx + t * tx, dy + t * ty, dz + t * tz
        dist_t = np.sqrt(ex * ex + ey * ey + ez * ez)
        # 3-D distances, to keep far parts of the path (which may project close) out
        qx, qy, qz = px - ax, py - ay, pz - az
        t3 = np.clip((qx * bx + qy * by + qz * bz) / ab2_3d, 0, 1)
        ex, ey, ez = px - (ax + t3 * bx), py - (ay + t3 * by), pz - (az + t3 * bz)
        dist3 = np.sqrt(ex * ex + ey * ey + ez * ez)
        d_min = dist3.min(axis=1, keepdims=True)
        near = dist3 <= d_min + NEAR_M
        out[start : start + chunk] = np.where(near, dist_t, np.inf).min(axis=1)
        nearest[start : start + chunk] = d_min[:, 0]
    return out, nearest


def _coverage(points: np.ndarray, normals: np.ndarray, path: PathMsg, tol: float) -> float:
    """Fraction of the path's arc length within ``tol`` of a contact point, measured in the
    tangent plane of that contact (the nearest one): a part higher or lower than the nominal
    one is still covered where the probe passed over the path."""
    if len(points) == 0:
        return 0.0
    s = path.s
    covered = np.zeros(len(s), dtype=bool)
    chunk = max(1, 1_000_000 // len(points))
    for start in range(0, len(s), chunk):
        q = path.points[start : start + chunk, None, :]
        d = q - points[None, :, :]
        nearest = np.argmin((d * d).sum(axis=2), axis=1)
        dn = d[np.arange(len(nearest)), nearest]
        nn = normals[nearest]
        lat = dn - (dn * nn).sum(axis=1, keepdims=True) * nn
        covered[start : start + chunk] = np.sqrt((lat * lat).sum(axis=1)) <= tol
    seg = np.diff(s)
    both = covered[:-1] & covered[1:]
    return float(seg[both].sum() / max(s[-1], 1e-12))


def _trace_span(cols: dict[str, np.ndarray], trace: np.ndarray, step: int) -> float:
    """Servo ticks from the first trace row to the last (rows x ``step`` without a tick
    column), less the ticks spent off the part between (lifts for a re-tare)."""
    ticks = cols.get("tick")
    if ticks is None or not trace.any():
        return float(max(int(trace.sum()) - 1, 0) * step)
    idx = np.flatnonzero(trace)
    span = float(ticks[idx[-1]] - ticks[idx[0]])
    away = ~trace[idx[0] : idx[-1] + 1]
    if away.any():  # a row lasts until the next one's tick; the last row is the trace's
        steps = np.diff(ticks[idx[0] : idx[-1] + 1])
        span -= float(steps[away[:-1]].sum())
    return span


def lift_count(phase: np.ndarray) -> int:
    """How many times the trace lifted off for a re-tare (rows entering ``lift``)."""
    lift = phase == "lift"
    return int(np.count_nonzero(lift[1:] & ~lift[:-1]) + (1 if len(lift) and lift[0] else 0))


def row_ticks(t: np.ndarray, dt: float) -> int:
    """Servo ticks per sample row (the control period), read off the rows' times [s]."""
    return max(int(round(float(np.median(np.diff(t))) / dt)), 1) if len(t) > 1 else 1


def contact_ticks(cols: dict[str, np.ndarray], rows: np.ndarray) -> tuple[float, float]:
    """(servo ticks, of them without contact) over the selected rows; a row without the
    per-tick counts stands for one tick."""
    if "period_ticks" in cols and "contact_ticks" in cols:
        ticks = float(cols["period_ticks"][rows].sum())
        return ticks, ticks - float(cols["contact_ticks"][rows].sum())
    in_contact = cols["in_contact"][rows] > 0.5
    return float(rows.sum()), float((~in_contact).sum())


def compute_metrics(
    cols: dict[str, np.ndarray], path: PathMsg, dt: float, wall_s: float | None = None,
    late_ticks: int | None = None, coverage_tol: float = 0.001,
) -> dict[str, Any]:  # fmt: skip
    """Trace-phase metrics from the sample columns: one row per control period (``dt``
    [s]: the servo tick; a row's period is read off the rows' own times). Contact is
    counted per servo tick (``period_ticks``, ``contact_ticks``; a row without them counts
    as one tick)."""
    trace = cols["phase"] == "trace"
    n = int(trace.sum())
    t = cols["t"]
    step = row_ticks(t, dt)
    dt_row = step * dt
    m: dict[str, Any] = {  # ticks: servo ticks (a row is a control period of ``step``)
        "trace_ticks": n * step, "total_ticks": len(t) * step, "control_period_s": dt_row,
    }  # fmt: skip
    if n == 0:
        m.update(coverage=0.0)
        for key, _label, _fmt in SUMMARY_METRICS:
            m.setdefault(key, None)  # not measured: null in metrics.json, never NaN
        return m
    in_contact = cols["in_contact"][trace] > 0.5
    ticks, lost = contact_ticks(cols, trace)
    cnt = np.stack([cols["x_cnt"], cols["y_cnt"], cols["z_cnt"]], axis=1)[trace]
    contact_pts = cnt[in_contact]
    err = point_to_polyline(contact_pts, path.points) if len(contact_pts) else np.array([np.nan])
    n_true = np.stack([cols["n_true_x"], cols["n_true_y"], cols["n_true_z"]], axis=1)[trace][
        in_contact
    ]
    n_hat = np.stack([cols["n_hat_x"], cols["n_hat_y"], cols["n_hat_z"]], axis=1)[trace][in_contact]
    # the normal the controller followed (a run folder written before it had its own
    # columns recorded it as n_hat)
    u = "n_used_" if "n_used_x" in cols else "n_hat_"
    n_used = np.stack([cols[u + "x"], cols[u + "y"], cols[u + "z"]], axis=1)[trace][in_contact]

    def angles(n: np.ndarray) -> np.ndarray:  # deg, against the true normal
        if not len(n):
            return np.array([np.nan])
        return np.array([angle_between_deg(a, b) for a, b in zip(n_true, n)])

    ang, ang_used = angles(n_hat), angles(n_used)
    lateral = (
        lateral_error(contact_pts, n_true, path.points) if len(contact_pts) else np.array([np.nan])
    )
    # probe alignment: the true probe axis against the true normal (where in contact)
    axis = np.stack([cols["axis_x"], cols["axis_y"], cols["axis_z"]], axis=1)[trace][in_contact]
    align = (
        np.array([angle_between_deg(a, -b) for a, b in zip(axis, n_true)])
        if len(axis)
        else np.array([np.nan])
    )
    des = np.stack([cols["x_des"], cols["y_des"], cols["z_des"]], axis=1)[trace][in_contact]
    track = np.linalg.norm(contact_pts - des, axis=1) if len(contact_pts) else np.array([np.nan])
    f_err = (cols["f_n_true"] - cols["f_des"])[trace]
    mu = cols["mu_hat"][trace]
    m.update(
        path_error_rms_mm=float(np.sqrt(np.mean(err**2)) * 1e3),
        path_error_max_mm=float(np.max(err) * 1e3),
        lateral_error_rms_mm=float(np.sqrt(np.mean(lateral**2)) * 1e3),
        lateral_error_max_mm=float(np.max(lateral) * 1e3),
        tracking_error_rms_mm=float(np.sqrt(np.mean(track**2)) * 1e3),
        tracking_error_max_mm=float(np.max(track) * 1e3),
        force_error_rms_n=float(np.sqrt(np.mean(f_err**2))),
        force_error_max_n=float(np.max(np.abs(f_err))),
        normal_error_rms_deg=float(np.sqrt(np.mean(ang**2))),
        normal_error_max_deg=float(np.max(ang)),
        used_normal_error_rms_deg=float(np.sqrt(np.mean(ang_used**2))),
        used_normal_error_max_deg=float(np.max(ang_used)),
        alignment_rms_deg=float(np.sqrt(np.mean(align**2))),
        alignment_max_deg=float(np.max(align)),
        no_contact_fraction=float(lost / max(ticks, 1)),
        no_contact_ticks=int(lost),
        coverage=_coverage(contact_pts, n_true, path, coverage_tol),
        mu_hat_final=float(mu[-1]),
        # the trace's simulated duration from its ticks (a real-time run may lack a row)
        trace_time_s=float(_trace_span(cols, trace, step) * dt + dt_row),
        planned_trace_time_s=float(path.duration),
        retares=lift_count(cols["phase"]),
        planned_speed_peak_mm_s=float(np.max(path.v) * 1e3) if len(path.v) else 0.0,
        sim_time_s=float(len(cols["t"]) * dt_row),
        touch_force_peak_ratio=touch_peak_ratio(cols, trace),
    )
    if wall_s is not None and wall_s > 0:
        m["wall_time_s"] = float(wall_s)
        m["realtime_factor"] = float(len(cols["t"]) * dt_row / wall_s)
    if late_ticks is not None:
        m["late_ticks"] = int(late_ticks)
    return m


def touch_peak_ratio(cols: dict[str, np.ndarray], trace: np.ndarray) -> float | None:
    """The largest true normal force while touching down (``seek`` and ``press``, a
    re-tare's touch-downs too) over the trace's set force: 1.2 is a 20 % overshoot (None
    without a trace or a touch-down row)."""
    touch = np.isin(cols["phase"], ("seek", "press"))
    if not touch.any() or not trace.any():
        return None
    f_task = float(np.max(cols["f_des"][trace]))
    return float(np.max(cols["f_n_true"][touch])) / f_task if f_task > 0 else None


def write_run_folder(
    out: Path, scenario: Scenario, samples: Samples, path: PathMsg, metrics: dict[str, Any]
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(scenario_to_toml(scenario))
    samples.write_csv(out / "samples.csv")
    np.savez(out / "path.npz", points=path.points, normals=path.normals, s=path.s)
    write_metrics(out, metrics)


def write_metrics(out: Path, metrics: dict[str, Any]) -> None:
    """``metrics.json``: strict JSON (NaN and Inf as null), keys sorted."""
    text = json.dumps(json_safe(metrics), indent=2, sort_keys=True, allow_nan=False)
    (out / "metrics.json").write_text(text + "\n")


def write_refused_folder(out: Path, reason: str, scenario: Scenario | None = None) -> None:
    """The run folder of a run refused before anything started (exit 2): ``metrics.json``
    with ``status`` "refused" and the reason, and the scenario when it loaded (a path out of
    reach, a bad credentials directory); no samples. Batch tools read every run the same way."""
    out.mkdir(parents=True, exist_ok=True)
    if scenario is not None:
        (out / "scenario.toml").write_text(scenario_to_toml(scenario))
    write_metrics(out, {"status": "refused", "failure": reason.split("\n", 1)[0], "exit_code": 2})


def json_safe(obj: Any) -> Any:
    """NaN and Inf become null (metrics.json is strict JSON: no NaN literals)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def samples_columns(samples: Samples) -> dict[str, np.ndarray]:
    return {name: samples.column(name) for name in COLUMNS}
