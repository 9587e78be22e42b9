"""The run report: PNG plots (matplotlib) and report.md, from a run or compare folder.

``forcetrace report RUN_DIR`` (also run at the end of ``run`` and ``compare``):
- ``plots/path_normals.png``: the 3-D trace with estimated vs true normals (cf. Fig. 7), on
  the nominal part around the path (any kind, CAD meshes included),
- ``plots/errors.png``: lateral path error and normal force against time (cf. Fig. 8; a compare
  folder overlays the variants),
- ``plots/normal_error.png``: the normal angle error,
- ``plots/mu.png``: mu_hat against the true friction coefficient,
- ``report.md``: the metrics table and the plots.
"""

from __future__ import annotations

import json
import logging
import tomllib
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.errors import ForcetraceError  # noqa: E402
from common.runfolder import (  # noqa: E402
    SUMMARY_METRICS,
    format_metric,
    lateral_error,
    read_samples_csv,
)

log = logging.getLogger(__name__)

METRIC_ROWS = (
    *SUMMARY_METRICS,
    ("realtime_factor", "real-time factor", ".2f"),
    ("latency_p50_us", "State->Command latency p50 [us]", ".0f"),
    ("latency_p99_us", "State->Command latency p99 [us]", ".0f"),
    ("latency_max_us", "State->Command latency max [us]", ".0f"),
    ("late_commands", "late commands (real time)", "d"),
)


class Run:
    """One run folder's data, trace phase selected."""

    def __init__(self, folder: Path) -> None:
        if not (folder / "samples.csv").is_file():
            raise ForcetraceError(f"{folder} is not a run folder (no samples.csv)")
        self.folder = folder
        self.cols = read_samples_csv(folder / "samples.csv")
        self.metrics: dict[str, Any] = json.loads((folder / "metrics.json").read_text())
        self.scenario = tomllib.loads((folder / "scenario.toml").read_text())
        z = np.load(folder / "path.npz")
        self.path_points = z["points"]
        c = self.cols
        self.trace = c["phase"] == "trace"
        self.t = c["t"][self.trace] - (c["t"][self.trace][0] if self.trace.any() else 0.0)
        self.cnt = np.stack([c["x_cnt"], c["y_cnt"], c["z_cnt"]], axis=1)[self.trace]
        self.n_true = np.stack([c["n_true_x"], c["n_true_y"], c["n_true_z"]], axis=1)[self.trace]
        self.n_hat = np.stack([c["n_hat_x"], c["n_hat_y"], c["n_hat_z"]], axis=1)[self.trace]
        ok = ~np.isnan(self.cnt[:, 0])
        self.path_err_mm = np.full(len(self.cnt), np.nan)
        if ok.any():
            # in the true tangent plane, as metrics.json's lateral error: a part that sits
            # higher or lower than its model does not show as a path error
            self.path_err_mm[ok] = (
                lateral_error(self.cnt[ok], self.n_true[ok], self.path_points) * 1e3
            )
        dots = np.clip(np.einsum("ij,ij->i", self.n_true, self.n_hat), -1.0, 1.0)
        self.normal_err_deg = np.degrees(np.arccos(dots))

    @property
    def label(self) -> str:
        return self.folder.name


MAX_PART_TRIANGLES = 6000  # the report's part is drawn from at most this many triangles


def part_patch(
    scenario: dict[str, Any], lo: np.ndarray, hi: np.ndarray, margin: float = 0.01
) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices [m, base frame] and triangles of the nominal part whose xy lies within
    ``margin`` of the box lo..hi (the path's), or None when the part cannot be built here
    (a mesh file missing on this host)."""
    from common.config import scenario_from_dict
    from common.surfaces import Surface

    try:
        sc = scenario_from_dict(scenario)
        srf = Surface(sc.workpiece)
    except (ForcetraceError, OSError, ValueError, TypeError) as exc:
        log.warning("report: the part is not drawn: %s", exc)
        return None
    verts, tris = srf.shape.display_mesh(60)
    vb = verts @ srf.R_base_wp.T + srf.p_base_wp
    inside = np.all((vb[:, :2] >= lo[:2] - margin) & (vb[:, :2] <= hi[:2] + margin), axis=1)
    tris = tris[inside[tris].all(axis=1)]
    if len(tris) == 0:
        return None
    if len(tris) > MAX_PART_TRIANGLES:
        tris = tris[:: int(np.ceil(len(tris) / MAX_PART_TRIANGLES))]
    return vb, tris


def _fig_path_normals(run: Run, out: Path) -> None:
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    p = run.path_points * 1e3
    patch = part_patch(run.scenario, run.path_points.min(axis=0), run.path_points.max(axis=0))
    if patch is not None:
        v, tri = patch
        ax.plot_trisurf(v[:, 0] * 1e3, v[:, 1] * 1e3, v[:, 2] * 1e3, triangles=tri,
                        color="0.75", alpha=0.35, linewidth=0, shade=True)  # fmt: skip
    ax.plot(p[:, 0], p[:, 1], p[:, 2], "k--", lw=1, label="desired path")
    ok = ~np.isnan(run.cnt[:, 0])
    c = run.cnt[ok] * 1e3
    ax.plot(c[:, 0], c[:, 1], c[:, 2], color="tab:green", lw=1.5, label="true contact trace")
    idx = np.flatnonzero(ok)[:: max(len(c) // 25, 1)]
    scale = 8.0  # mm per unit normal
    for name, normals, colour in (("true normal", run.n_true, "tab:blue"),
                                  ("estimated normal", run.n_hat, "tab:red")):  # fmt: skip
        q = run.cnt[idx] * 1e3
        n = normals[idx] * scale
        ax.quiver(q[:, 0], q[:, 1], q[:, 2], n[:, 0], n[:, 1], n[:, 2], color=colour, lw=1,
                  label=name, arrow_length_ratio=0.15)  # fmt: skip
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_title(f"{run.scenario.get('name', '')}: trace with estimated vs true normals")
    ax.legend(loc="upper left", fontsize=8)
    try:
        shown = [p, c] + ([patch[0][np.unique(patch[1])] * 1e3] if patch is not None else [])
        ax.set_box_aspect(np.ptp(np.vstack(shown), axis=0) + 1e-3)
    except ValueError:
        pass
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def errors_figure(runs: list[Run]) -> plt.Figure:
    """Path error and normal force against time (one line per run)."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for run in runs:
        a1.plot(run.t, run.path_err_mm, lw=1, label=run.label)
        a2.plot(run.t, run.cols["f_n_true"][run.trace], lw=1, label=run.label)
    f_des = runs[0].cols["f_des"][runs[0].trace]
    if len(f_des):
        a2.axhline(float(f_des[0]), color="k", ls="--", lw=1, label="desired force")
    a1.set_ylabel("lateral error [mm]")
    a1.set_title("distance from the true contact point to the desired path, in the tangent plane")
    a2.set_ylabel("normal force [N]")
    a2.set_xlabel("trace time [s]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _fig_errors(runs: list[Run], out: Path) -> None:
    fig = errors_figure(runs)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _series_figure(out: Path, ylabel: str, title: str, draw) -> None:  # type: ignore[no-untyped-def]
    """A one-axis time-series PNG; ``draw(ax)`` adds the lines."""
    fig, ax = plt.subplots(figsize=(9, 3.5))
    draw(ax)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("trace time [s]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _fig_normal_error(runs: list[Run], out: Path) -> None:
    def draw(ax) -> None:  # type: ignore[no-untyped-def]
        for run in runs:
            ax.plot(run.t, run.normal_err_deg, lw=1, label=run.label)

    _series_figure(out, "normal angle error [deg]",
                   "angle between the normal in use and the true normal", draw)  # fmt: skip


def _fig_mu(run: Run, out: Path) -> None:
    def draw(ax) -> None:  # type: ignore[no-untyped-def]
        ax.plot(run.t, run.cols["mu_hat"][run.trace], lw=1.2, label="mu_hat (moving average)")
        mu = float(run.scenario.get("workpiece", {}).get("friction", np.nan))
        ax.axhline(mu, color="k", ls="--", lw=1, label=f"true friction {mu}")

    _series_figure(out, "Coulomb mu", "friction estimate", draw)


def _metrics_table(runs: list[Run]) -> str:
    head = "| metric | " + " | ".join(r.label for r in runs) + " |"
    lines = [head, "|---|" + "---|" * len(runs)]
    for key, label, fmt in METRIC_ROWS:
        cells = [format_metric(r.metrics, key, fmt) for r in runs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _refused(folder: Path) -> str | None:
    """The reason of a run refused before it started (its metrics.json says so), else None."""
    try:
        m = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    return str(m.get("failure")) if isinstance(m, dict) and m.get("status") == "refused" else None


def write_report(folder: Path, compare: bool = False) -> Path:
    """Write plots/ and report.md into ``folder`` (a run or a compare folder)."""
    folder = Path(folder)
    refused = _refused(folder)
    if refused is not None:
        raise ForcetraceError(f"{folder}: the run was refused before it started ({refused})")
    if (folder / "samples.csv").is_file():
        runs = [Run(folder)]
    else:
        subs = sorted(p for p in folder.iterdir() if (p / "samples.csv").is_file())
        if not subs:
            raise ForcetraceError(f"{folder} holds no run folder")
        runs = [Run(p) for p in subs]
        order = {"estimated": 0, "fixed_normal": 1, "raw_estimator": 2}
        runs.sort(key=lambda r: order.get(r.label, 9))
    plots = folder / "plots"
    plots.mkdir(exist_ok=True)
    main = runs[0]
    _fig_path_normals(main, plots / "path_normals.png")
    _fig_errors(runs, plots / "errors.png")
    _fig_normal_error(runs, plots / "normal_error.png")
    _fig_mu(main, plots / "mu.png")
    name = main.scenario.get("name", folder.name)
    md = [
        f"# forcetrace report: {name}",
        "",
        f"Runs: {', '.join(r.label for r in runs)}. Trace phase only; SI units, base frame.",
        "",
        _metrics_table(runs),
        "",
        "## Trace and normals",
        "![path and normals](plots/path_normals.png)",
        "",
        "## Path error and normal force"
        + (" with and without the normal update" if compare else ""),
        "![errors](plots/errors.png)",
        "",
        "## Normal angle error",
        "![normal error](plots/normal_error.png)",
        "",
        "## Friction estimate",
        "![mu](plots/mu.png)",
        "",
    ]
    (folder / "report.md").write_text("\n".join(md))
    return folder / "report.md"
