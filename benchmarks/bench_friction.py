"""The simulated friction against the scenario's: the probe sliding over a plate of
friction mu pressed with f_n, |f_t|/|f_n| from the contact's ground truth, over mu
0.1-0.8, 1-20 N and 2-50 mm/s; written to ``benchmarks/results/friction.json`` with the
machine, commit, date and command.

    python benchmarks/bench_friction.py
"""

from __future__ import annotations

import datetime as dt
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_builtins import commit, machine  # noqa: E402
from forcetrace.rig import sliding_friction  # noqa: E402

MUS = (0.1, 0.3, 0.5, 0.8)
FORCES = (1.0, 5.0, 20.0)  # N
SPEEDS = (0.002, 0.005, 0.015, 0.05)  # m/s
RESULTS = ROOT / "benchmarks" / "results" / "friction.json"


def main() -> int:
    t0 = time.perf_counter()
    rows = []
    for force in FORCES:
        for speed in SPEEDS:
            for mu in MUS:
                ratio, f_n = sliding_friction(mu, force, speed)
                rows.append(
                    {"mu": mu, "force_n": force, "speed_mm_s": speed * 1e3,
                     "mu_eff": ratio, "f_n_mean": f_n, "error": ratio / mu - 1.0}
                )  # fmt: skip
                sys.stdout.write(
                    f"mu {mu:.1f}  {force:4.0f} N  {speed * 1e3:4.0f} mm/s  mu_eff {ratio:.4f} "
                    f"({ratio / mu - 1.0:+.2%}), f_n {f_n:.2f} N\n"
                )
    worst = max(abs(r["error"]) for r in rows)
    out = {
        "machine": machine(), "commit": commit(), "date": dt.date.today().isoformat(),
        "command": "python benchmarks/bench_friction.py", "worst_error": worst,
        "seconds": time.perf_counter() - t0, "rows": rows,
    }  # fmt: skip
    RESULTS.write_text(json.dumps(out, indent=1) + "\n")
    sys.stdout.write(f"worst |mu_eff / mu - 1| {worst:.2%} over {len(rows)} points\n")
    return 0 if worst <= 0.03 else 1


if __name__ == "__main__":
    raise SystemExit(main())
