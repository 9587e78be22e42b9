"""The run folder (a public contract): scenario.toml, samples.csv, metrics.json.

``samples.csv`` has one row per tick, SI units, base frame; the first columns are the
contract's (README), extra columns follow. ``metrics.json`` covers the trace phase only.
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
    "n_raw_x", "n_raw_y", "n_raw_z", "estimate_valid",
]  # fmt: skip
COLUMNS = CONTRACT_COLUMNS + EXTRA_COLUMNS
PHASE_CODES = ("approach", "seek", "press", "trace", "retract", "done")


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
                *status.n_used,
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
            ]
        )

    def __len__(self) -> int:
        return len(self.rows)

    def column(self, name: str) -> np.ndarray:
        i = COLUMNS.index(name)
        if name == "phase":
            return np.array([r[i] for r in self.rows])
        return np.array([r[i] for r in self.rows], dtype=float)

    def as_array(self) -> np.ndarray:
        """Numeric columns (phase as its index in PHASE_CODES), for exact comparisons."""
        i_phase = COLUMNS.index("phase")
        out = np.empty((len(self.rows), len(COLUMNS)))
        for k, r in enumerate(self.rows):
            row = list(r)
            row[i_phase] = PHASE_CODES.index(row[i_phase])
            out[k] = row
        return out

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
    ("tracking_error_rms_mm", "tracking error RMS [mm]", ".3f"),
    ("force_error_rms_n", "normal force error RMS [N]", ".4f"),
    ("normal_error_rms_deg", "normal error RMS [deg]", ".3f"),
    ("normal_error_max_deg", "normal error max [deg]", ".2f"),
    ("no_contact_ticks", "trace ticks without contact", "d"),
    ("coverage", "path coverage", ".3f"),
    ("mu_hat_final", "mu_hat at the end", ".3f"),
)


def format_metric(metrics: dict, key: str, fmt: str) -> str:
    """One metric formatted, or ``n/a`` where it is missing (or null in metrics.json)."""
    v = metrics.get(key)
    return format(v, fmt) if isinstance(v, int | float) else "n/a"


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


def _coverage(points: np.ndarray, path: PathMsg, tol: float) -> float:
    """Fraction of the path's arc length within ``tol`` of a contact point."""
    if len(points) == 0:
        return 0.0
    s = path.s
    covered = np.zeros(len(s), dtype=bool)
    for start in range(0, len(s), 128):
        q = path.points[start : start + 128, None, :]
        d = np.sqrt(((q - points[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
        covered[start : start + 128] = d <= tol
    seg = np.diff(s)
    both = covered[:-1] & covered[1:]
    return float(seg[both].sum() / max(s[-1], 1e-12))


def compute_metrics(
    cols: dict[str, np.ndarray], path: PathMsg, dt: float, wall_s: float | None = None,
    late_ticks: int | None = None, coverage_tol: float = 0.001,
) -> dict[str, Any]:  # fmt: skip
    """Trace-phase metrics from the sample columns."""
    trace = cols["phase"] == "trace"
    n = int(trace.sum())
    m: dict[str, Any] = {"trace_ticks": n, "total_ticks": len(cols["t"])}
    if n == 0:
        m.update(path_error_rms_mm=math.nan, path_error_max_mm=math.nan, coverage=0.0)
        return m
    in_contact = cols["in_contact"][trace] > 0.5
    cnt = np.stack([cols["x_cnt"], cols["y_cnt"], cols["z_cnt"]], axis=1)[trace]
    contact_pts = cnt[in_contact]
    err = point_to_polyline(contact_pts, path.points) if len(contact_pts) else np.array([np.nan])
    n_true = np.stack([cols["n_true_x"], cols["n_true_y"], cols["n_true_z"]], axis=1)[trace][
        in_contact
    ]
    n_hat = np.stack([cols["n_hat_x"], cols["n_hat_y"], cols["n_hat_z"]], axis=1)[trace][in_contact]
    ang = (
        np.array([angle_between_deg(a, b) for a, b in zip(n_true, n_hat)])
        if len(n_hat)
        else np.array([np.nan])
    )
    des = np.stack([cols["x_des"], cols["y_des"], cols["z_des"]], axis=1)[trace][in_contact]
    track = np.linalg.norm(contact_pts - des, axis=1) if len(contact_pts) else np.array([np.nan])
    f_err = (cols["f_n_true"] - cols["f_des"])[trace]
    mu = cols["mu_hat"][trace]
    m.update(
        path_error_rms_mm=float(np.sqrt(np.mean(err**2)) * 1e3),
        path_error_max_mm=float(np.max(err) * 1e3),
        tracking_error_rms_mm=float(np.sqrt(np.mean(track**2)) * 1e3),
        tracking_error_max_mm=float(np.max(track) * 1e3),
        force_error_rms_n=float(np.sqrt(np.mean(f_err**2))),
        force_error_max_n=float(np.max(np.abs(f_err))),
        normal_error_rms_deg=float(np.sqrt(np.mean(ang**2))),
        normal_error_max_deg=float(np.max(ang)),
        alignment_rms_deg=float(np.sqrt(np.mean(cols["alignment_deg"][trace] ** 2))),
        alignment_max_deg=float(np.max(cols["alignment_deg"][trace])),
        no_contact_fraction=float(1.0 - in_contact.mean()),
        no_contact_ticks=int((~in_contact).sum()),
        coverage=_coverage(contact_pts, path, coverage_tol),
        mu_hat_final=float(mu[-1]),
        trace_time_s=float(n * dt),
        sim_time_s=float(len(cols["t"]) * dt),
    )
    if wall_s is not None and wall_s > 0:
        m["wall_time_s"] = float(wall_s)
        m["realtime_factor"] = float(len(cols["t"]) * dt / wall_s)
    if late_ticks is not None:
        m["late_ticks"] = int(late_ticks)
    return m


def write_run_folder(
    out: Path, scenario: Scenario, samples: Samples, path: PathMsg, metrics: dict[str, Any]
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(scenario_to_toml(scenario))
    samples.write_csv(out / "samples.csv")
    np.savez(out / "path.npz", points=path.points, normals=path.normals, s=path.s)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")


def samples_columns(samples: Samples) -> dict[str, np.ndarray]:
    return {name: samples.column(name) for name in COLUMNS}
