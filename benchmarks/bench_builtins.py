"""Every built-in scenario in-process lockstep (the same samples as the distributed run, to
the bit): the accuracy figures, written to ``benchmarks/results/builtins.json`` with the
machine, commit, date and command that measured them.

That one file is read by the integration tests (their bounds: 3x these) and rendered as the
README's "results at a glance" table (written there by a measuring run; ``--table`` prints
it; a test keeps the README's current). The md5 of each run's samples.csv is recorded
too: a behaviour-preserving change leaves every one unchanged.

    python benchmarks/bench_builtins.py            # measure, write the JSON
    python benchmarks/bench_builtins.py --table    # the table from the JSON, no runs
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.config import builtin_scenarios  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "builtins.json"
KEYS = (
    ("lateral_error_rms_mm", "lateral RMS [mm]", ".4f"),
    ("force_error_rms_n", "force RMS [N]", ".4f"),
    ("normal_error_rms_deg", "normal RMS [deg]", ".3f"),
    ("alignment_rms_deg", "alignment RMS [deg]", ".3f"),
    ("no_contact_ticks", "no-contact ticks", "d"),
    ("coverage", "coverage", ".3f"),
)


def machine() -> str:
    cpus = os.cpu_count() or 0
    return f"{cpus}-vCPU VM, {platform.machine()}, Python {platform.python_version()}"


def commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                capture_output=True, text=True).stdout  # fmt: skip
        # a benchmark's own outputs (benchmarks/results/) do not make the code another
        dirty = [line for line in status.splitlines() if "benchmarks/results/" not in line]
        return out + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def measure() -> dict:
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in sorted(builtin_scenarios()):
            out = Path(tmp) / name
            cmd = [sys.executable, "-m", "forcetrace", "run", name, "--inprocess", "--no-report",
                   "--out", str(out), "--log-level", "WARNING"]  # fmt: skip
            res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if res.returncode != 0:
                raise SystemExit(f"{name}: exit {res.returncode}\n{res.stderr[-2000:]}")
            m = json.loads((out / "metrics.json").read_text())
            rows[name] = {k: m[k] for k, _, _ in KEYS}
            rows[name]["samples_md5"] = hashlib.md5((out / "samples.csv").read_bytes()).hexdigest()
            sys.stdout.write(f"{name}: {rows[name]}\n")
    return {
        "machine": machine(), "commit": commit(), "date": dt.date.today().isoformat(),
        "command": "python benchmarks/bench_builtins.py (each: forcetrace run NAME --inprocess)",
        "scenarios": rows,
    }  # fmt: skip


def table(data: dict) -> str:
    lines = [
        "| scenario | " + " | ".join(label for _, label, _ in KEYS) + " |",
        "|---|" + "---|" * len(KEYS),
    ]
    for name, row in data["scenarios"].items():
        cells = [format(row[k], fmt) for k, _, fmt in KEYS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"{data['machine']}; commit {data['commit']}, {data['date']}; `{data['command']}`."
    )
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- results:builtins -->\n", "<!-- /results:builtins -->\n"


def readme_with_table(readme: str, data: dict) -> str:
    """The README with its results block replaced by the table of ``data``."""
    head, _, rest = readme.partition(BEGIN)
    _, _, tail = rest.partition(END)
    return head + BEGIN + table(data) + END + tail


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--table", action="store_true", help="print the table of the stored results")
    args = p.parse_args()
    if args.table:
        sys.stdout.write(table(json.loads(RESULTS.read_text())))
        return
    data = measure()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    readme = ROOT / "README.md"
    readme.write_text(readme_with_table(readme.read_text(), data))
    sys.stdout.write(table(data))


if __name__ == "__main__":
    main()
