"""The documentation stays true: the README's results table is the stored measurement, the
README is a landing page, and nothing speaks of the work's history instead of the software."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _bench_builtins():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(
        "bench_builtins", ROOT / "benchmarks" / "bench_builtins.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_readme_table_is_the_stored_measurement() -> None:
    bench = _bench_builtins()
    data = json.loads(bench.RESULTS.read_text())
    readme = (ROOT / "README.md").read_text()
    assert bench.readme_with_table(readme, data) == readme, "run benchmarks/bench_builtins.py"
    assert data["commit"] in readme and data["machine"] in readme
    assert len(data["scenarios"]) >= 11


def test_the_readme_is_a_landing_page_with_the_two_commands_first() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, len(lines)
    code = lines[lines.index("```sh") + 1 : lines.index("```sh") + 3]
    assert code[0].startswith("make demo") and code[1].startswith("make test")
    for target in re.findall(r"\]\(((?:docs/)?[\w./-]+\.(?:md|png))\)", "\n".join(lines)):
        assert (ROOT / target).is_file(), target


HISTORY = re.compile(
    r"\bissue\s+\d+|\(issue\s+\d|this\s+stop|this\s+session|final\s+commit|final\s+code"
    r"|this\s+machine|last\s+stop|previous\s+session|last\s+session|until\s+this\s+stop"
    r"|earlier\s+session",
    re.IGNORECASE,
)


def test_words_are_about_the_software_only() -> None:
    """Code, tests and docs describe the software, not the history of the work on it."""
    files = [ROOT / "README.md", *ROOT.glob("docs/*.md")]
    for folder in ("forcetrace", "services", "common", "dashboards", "tests", "benchmarks"):
        files += (ROOT / folder).rglob("*.py")
    hits = []
    for f in files:
        if f.name == "test_docs.py":
            continue
        text = f.read_text(errors="replace")
        for hit in HISTORY.finditer(text):  # across line breaks too
            line = text.count("\n", 0, hit.start()) + 1
            hits.append(f"{f.relative_to(ROOT)}:{line}: {' '.join(hit.group().split())}")
    assert not hits, "\n".join(hits[:40])
