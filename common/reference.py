"""The scenario reference, generated from the config's own declarations: every key with
its default, unit, allowed values and meaning (``common.validate.setting``).

``python -m common.reference > docs/scenarios.md`` writes it; ``tests/test_config.py``
checks that the file is current.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

from common.config import (
    ControllerConfig,
    EstimatorConfig,
    PathConfig,
    ProbeConfig,
    RobotConfig,
    RunConfig,
    Scenario,
    SensorConfig,
    TaskConfig,
    WorkpieceConfig,
)
from common.surfaces import REGISTRY
from common.validate import Spec

SECTIONS: tuple[tuple[str, type, str], ...] = (
    ("path", PathConfig, "The path in the part frame's xy, projected onto the nominal surface."),
    ("task", TaskConfig, "What the trace must do."),
    ("sensor", SensorConfig, "The F/T sensor as robot_sim simulates it (the others never see "
     "these)."),
    ("probe", ProbeConfig, "The probe: a rigid shaft below the sensor, a compliant ball tip."),
    ("robot", RobotConfig, "The arm: start pose, servo, the link's faults, its own limits."),
    ("controller", ControllerConfig, "The hybrid force-motion controller and its phases."),
    ("estimator", EstimatorConfig, "The normal's estimate (Algorithm 1 and the methods built "
     "on it)."),
    ("run", RunConfig, "The run's clock and limits."),
)  # fmt: skip

HEADER = """# Scenario reference

A scenario is a TOML file (or a built-in name: `forcetrace run dome_real`); `--set KEY=VALUE`
overrides any key (`--set task.force=5 --set workpiece.friction=0.5`). Every key has a
default; an unknown key, a wrong type or a value out of range is refused before anything
starts (exit 2), naming the key and what is allowed.

This page is generated from the declarations in `common/config.py` and `common/surfaces/`
(`python -m common.reference > docs/scenarios.md`); a test keeps it current.
"""


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, tuple):
        return "`[" + ", ".join(_value(x).strip("`") for x in v) + "]`"
    return f"`{v!r}`"


def _rows(cls: type, prefix: str, only: tuple[str, ...] | None = None) -> list[str]:
    rows = []
    for f in dataclasses.fields(cls):
        spec: Spec | None = f.metadata.get("spec")
        if spec is None or (only is not None and f.name not in only):
            continue
        default = f.default if f.default is not dataclasses.MISSING else ""
        rows.append(
            f"| `{f.name}` | {_value(default)} | {spec.unit} | {spec.rule(prefix)} | {spec.doc} |"
        )
    return rows


def _table(rows: list[str]) -> list[str]:
    return ["| key | default | unit | allowed | meaning |", "|---|---|---|---|---|", *rows]


def reference() -> str:
    out = [HEADER, "## Top level", "", *_table(_rows(Scenario, "")), ""]
    out += ["## [workpiece]", "", "The part as planner and controller are told it (the CAD "
            "model, placed). The keys every kind has:", "", *_table(_rows(WorkpieceConfig,
            "workpiece.")), ""]  # fmt: skip
    for kind, shape in REGISTRY.items():
        out += [f"Kind `{kind}`'s own keys:", ""]
        rows = _rows(shape.Params, "workpiece.")
        out += [*_table(rows), ""] if rows else ["(none)", ""]
    out += [
        "## [world]", "",
        "The part as it really is, for robot_sim and the ground truth only: any `[workpiece]` "
        "key (another `kind` included), overriding the nominal one. The planner, the "
        "controller and the estimator never see it.", "",
    ]  # fmt: skip
    for name, cls, about in SECTIONS:
        out += [f"## [{name}]", "", about, "", *_table(_rows(cls, name + ".")), ""]
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":
    sys.stdout.write(reference())
