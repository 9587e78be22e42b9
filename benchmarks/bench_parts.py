"""Benchmark: the CAD-part pipeline (kind = "mesh"), in-process lockstep.

- the three example parts (panel_raster, blade_line, fillet_cross) against the targets;
- fillet_cross with MuJoCo's own non-convex option, one convex prism per triangle
  (``workpiece.collision = "facets"``), against the default tangent proxy;
- dome_arc and dome_real on the default dome tessellated at 0.5 mm (313,640 triangles)
  against the analytic dome, same seed (target: every metric within 10 %).

    .venv/bin/python benchmarks/bench_parts.py [--quick]   (--quick: no facets run)
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common import parts  # noqa: E402
from common.config import load_scenario  # noqa: E402
from common.runfolder import compute_metrics, samples_columns  # noqa: E402
from forcetrace.inprocess import run_inprocess  # noqa: E402

KEYS = (
    ("lateral_error_rms_mm", "lateral RMS [mm]", 0.1),
    ("force_error_rms_n", "force RMS [N]", 0.05),
    ("normal_error_rms_deg", "normal RMS [deg]", 1.0),
    ("normal_error_max_deg", "normal max [deg]", None),
    ("alignment_rms_deg", "alignment RMS [deg]", None),
    ("no_contact_ticks", "no-contact ticks", 0),
    ("coverage", "coverage", None),
)


RMS_KEYS = (
    "lateral_error_rms_mm",
    "force_error_rms_n",
    "normal_error_rms_deg",
    "alignment_rms_deg",
)
MAX_KEYS = ("normal_error_max_deg", "force_error_max_n")


def measure(name: str, overrides: list[str]) -> tuple[dict, float]:
    sc = load_scenario(name, overrides)
    t0 = time.perf_counter()
    r = run_inprocess(sc)
    wall = time.perf_counter() - t0
    m = compute_metrics(samples_columns(r.samples), r.path, sc.run.dt, r.wall_s)
    m["failure"] = r.failure
    return m, wall


def row(label: str, m: dict, wall: float) -> str:
    cells = []
    for key, _, target in KEYS:
        v = m[key]
        miss = target is not None and (v > target if key != "no_contact_ticks" else v > 0)
        cells.append((f"{v:d}" if isinstance(v, int) else f"{v:.4g}") + ("*" if miss else ""))
    status = "ok" if m["failure"] is None else f"failed: {m['failure']}"
    return f"| {label} | " + " | ".join(cells) + f" | {status} | {wall:.1f} |"


def main() -> None:
    header = "| case | " + " | ".join(h for _, h, _ in KEYS) + " | result | wall [s] |"
    sys.stdout.write(header + "\n|" + "---|" * (len(KEYS) + 3) + "\n")
    for name in ("panel_raster", "blade_line", "fillet_cross"):
        sys.stdout.write(row(name, *measure(name, [])) + "\n")
    if "--quick" not in sys.argv:
        m, wall = measure("fillet_cross", ["workpiece.collision=facets"])
        sys.stdout.write(row("fillet_cross, collision = facets", m, wall) + "\n")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dome.ply"
        parts.write(path, *parts.tessellated_dome(0.15, 0.05, 0.0005))
        for name in ("dome_arc", "dome_real"):
            ana, wa = measure(name, [])
            mesh, wm = measure(name, ["workpiece.kind=mesh", f"workpiece.file={path}"])
            sys.stdout.write(row(f"{name}, analytic dome", ana, wa) + "\n")
            sys.stdout.write(row(f"{name}, dome as 313,640 triangles", mesh, wm) + "\n")
            for label, keys in (("RMS", RMS_KEYS), ("max", MAX_KEYS)):
                worst = max(abs(mesh[k] - ana[k]) / ana[k] for k in keys if ana[k] > 0)
                sys.stdout.write(
                    f"|  {name}: largest relative difference of the {label} metrics "
                    f"{100 * worst:.1f} % |\n"
                )
    sys.stdout.write("`*`: misses a target (lateral 0.1 mm, force 0.05 N, normal 1 deg, contact)\n")


if __name__ == "__main__":
    main()
