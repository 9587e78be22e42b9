"""Scenario files: built-ins load, and every bad key is named with what is allowed."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import (
    builtin_scenarios,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    scenario_to_toml,
)
from common.errors import ConfigError

BUILTINS = ["plate_line", "plate_sine_path", "sine_surface", "dome_arc", "cylinder_cross"]


def test_builtins_exist_with_the_contract_values() -> None:
    assert set(BUILTINS) <= set(builtin_scenarios())
    for name in BUILTINS:
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.workpiece.friction == 0.3
        assert sc.task.force == 2.0
        assert sc.sensor.noise == 0.03


def test_overrides_and_round_trip(tmp_path: Path) -> None:
    sc = load_scenario("dome_arc", ["task.normal_update=false", "workpiece.friction=0.5",
                                    "path.end=[0.05, 0.0]", "estimator.method=raw"])  # fmt: skip
    assert sc.task.normal_update is False
    assert sc.workpiece.friction == 0.5
    assert sc.path.end == (0.05, 0.0)
    assert sc.estimator.method == "raw"
    f = tmp_path / "s.toml"
    f.write_text(scenario_to_toml(sc))
    again = load_scenario(str(f))
    assert scenario_to_dict(again) == scenario_to_dict(sc)


@pytest.mark.parametrize(
    "data, key, text",
    [
        ({"workpiece": {"kidn": "plane"}}, "workpiece.kidn", "unknown key; allowed here"),
        ({"colour": 1}, "colour", "unknown key"),
        ({"workpiece": {"kind": "torus"}}, "workpiece.kind", "must be one of 'plane'"),
        ({"workpiece": {"friction": "high"}}, "workpiece.friction", "must be a number"),
        ({"workpiece": {"friction": 3.0}}, "workpiece.friction", r"must be in \[0.0, 2.0\]"),
        ({"workpiece": {"position": [0.5, 0.0]}}, "workpiece.position", "must have 3 elements"),
        ({"task": {"normal_update": "yes"}}, "task.normal_update", "must be true or false"),
        ({"mode": "fast"}, "mode", "must be one of 'lockstep', 'realtime'"),
        ({"seed": 1.5}, "seed", "must be an integer"),
        ({"path": {"speed": -1.0}}, "path.speed", "must be in"),
        ({"path": {"kind": "polyline"}}, "path.points", "at least 2 points"),
        ({"workpiece": {"kind": "dome", "radius": 0.1, "height": 0.2}}, "workpiece.height",
         "must be <= workpiece.radius"),
        ({"robot": {"q0": [0.0, 1.0]}}, "robot.q0", "7 joint angles"),
    ],
)  # fmt: skip
def test_bad_values_name_the_key(data: dict, key: str, text: str) -> None:
    with pytest.raises(ConfigError, match=text) as info:
        scenario_from_dict(data)
    assert info.value.key == key


def test_unknown_builtin_lists_the_builtins() -> None:
    with pytest.raises(ConfigError, match="built-in: blade_line, cylinder_cross, dome_arc"):
        load_scenario("nope")
