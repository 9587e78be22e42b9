"""Scenario files: built-ins load, and every bad key is named with what is allowed."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import (
    PART_KEYS,
    PartParams,
    Scenario,
    WorkpieceConfig,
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
        ({"workpiece": {"kidn": "plane"}}, "workpiece.kidn",
         r"not a key of kind 'dome' \(its own keys: radius, height; every kind's: kind,"),
        ({"workpiece": {"kind": "sine", "radius": 0.1}}, "workpiece.radius",
         "not a key of kind 'sine' .its own keys: size, amplitude, wavelength, collision"),
        ({"world": {"amplitude": 0.01}}, "world.amplitude", "not a key of kind 'dome'"),
        ({"world": {"kind": "sine", "amplitude": -1.0}}, "world.amplitude", "must be > 0"),
        ({"workpiece": {"kind": "sine", "collision": "hull"}}, "workpiece.collision",
         "must be one of 'proxy', 'facets'"),
        ({"colour": 1}, "colour", "unknown key"),
        ({"workpiece": {"kind": "torus"}}, "workpiece.kind", "unknown kind 'torus'; known: plane"),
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


def test_each_kind_owns_its_keys() -> None:
    """A kind's keys are its Shape's Params (one dataclass per kind, in its module); a part
    of another kind keeps the keys both share; switching the kind by an override drops the
    file's keys the new kind lacks (logged), but a key the override itself sets is checked."""
    from common.surfaces import REGISTRY
    from common.surfaces.dome import DomeParams
    from common.surfaces.sine import SineParams

    assert set(REGISTRY) == {"plane", "sine", "dome", "cylinder", "mesh"}
    for kind, shape in REGISTRY.items():
        assert shape.Params is not PartParams, kind  # every kind has keys of its own
        assert not set(shape.Params.keys()) & set(PART_KEYS), kind
    dome = load_scenario("dome_arc").workpiece
    assert dome.params == DomeParams(radius=0.15, height=0.05)
    assert dome.flat() == {"kind": "dome", "position": (0.55, 0.0, 0.1), "rpy": (0.0, 0.0, 0.0),
                           "friction": 0.3, "bump": (0.0, 0.0, 0.0, 0.0), "radius": 0.15,
                           "height": 0.05}  # fmt: skip
    plate = load_scenario("plate_line").workpiece
    sine = plate.replace(kind="sine", amplitude=0.002)
    assert sine.params == SineParams(size=plate.params.size, amplitude=0.002)  # size kept
    assert sine.position == plate.position and sine.friction == plate.friction
    # a dome scenario switched to a cylinder: radius is shared, height dropped
    sc = load_scenario("dome_arc", ["workpiece.kind=cylinder"])
    assert sc.workpiece.params.radius == 0.15 and not hasattr(sc.workpiece.params, "height")
    with pytest.raises(ConfigError, match="not a key of kind 'cylinder'") as info:
        load_scenario("dome_arc", ["workpiece.kind=cylinder", "workpiece.height=0.01"])
    assert info.value.key == "workpiece.height"
    # [world] of another kind than the nominal part: the real part is a sine
    real = load_scenario("plate_line", ["world.kind=sine", "world.amplitude=0.003"])
    assert real.workpiece.kind == "plane"
    assert real.world_workpiece.params == SineParams(size=(0.2, 0.2), amplitude=0.003)


def test_a_force_whose_contact_peak_would_reach_the_robots_limit_is_refused() -> None:
    # the first contact peaks at up to 1.4 x task.force (38 N against the 50 N cap measured
    # 49.2 N; 42 N and 45 N tripped the robot's limit at contact): refused before the run
    with pytest.raises(ConfigError, match=r"task\.force.*at most 35\.7 N.*robot\.force_cap"):
        load_scenario("plate_line", ["task.force=38"])
    assert load_scenario("plate_line", ["task.force=35"]).task.force == 35.0
    # a higher cap admits it; an explicit low robot.max_force bounds it
    assert load_scenario("plate_line", ["task.force=45", "robot.force_cap=80"]).task.force == 45
    with pytest.raises(ConfigError, match="task.force"):
        load_scenario("plate_line", ["task.force=3", "robot.max_force=4"])


def test_run_max_time_is_automatic_unless_set() -> None:
    from services.planner.core import PlannerCore

    # the default (0) gives 60 s for the other phases plus the trace's own limit, so a slow
    # or long path is not cut by a fixed default (dome_arc at 2 mm/s: ~55 s of trace, which
    # the old fixed 60 s cut at 92 % coverage; with this it completes)
    sc = load_scenario("dome_arc", ["path.speed=0.002"])
    assert sc.run.max_time == 0.0
    trace = PlannerCore(sc).path.duration
    assert trace > 50.0
    got = sc.resolved(trace).run.max_time
    assert got == pytest.approx(60.0 + 1.2 * trace + sc.controller.trace_time_margin, abs=1e-3)
    explicit = load_scenario("dome_arc", ["path.speed=0.002", "run.max_time=4"])
    assert explicit.resolved(trace).run.max_time == 4.0  # set by the user: kept, cut there
    with pytest.raises(ConfigError, match="run.max_time"):
        load_scenario("dome_arc", ["run.max_time=-1"])


def test_every_key_is_declared_and_the_reference_is_current() -> None:
    """Each config key carries its unit, meaning and allowed values (one declaration, one
    validator), and docs/scenarios.md is what ``python -m common.reference`` writes."""
    import dataclasses

    from common.reference import SECTIONS, reference
    from common.surfaces import REGISTRY

    classes = [cls for _, cls, _ in SECTIONS]
    classes += [Scenario, WorkpieceConfig, *(s.Params for s in REGISTRY.values())]
    skip = {"workpiece", "world", "path", "task", "sensor", "probe", "robot", "controller",
            "estimator", "run", "base_dir", "params"}  # fmt: skip
    for cls in classes:
        for f in dataclasses.fields(cls):
            if f.name not in skip:
                spec = f.metadata.get("spec")
                assert spec is not None and spec.doc, f"{cls.__name__}.{f.name} is undeclared"
    doc = (Path(__file__).resolve().parent.parent / "docs" / "scenarios.md").read_text()
    assert doc == reference(), "docs/scenarios.md is stale: python -m common.reference > it"
    assert "`k_adm`" in doc and "| `friction` | `0.3` |  | [0, 2] |" in doc


def test_a_command_timeout_within_one_control_period_is_refused_naming_both() -> None:
    # at 50 Hz the default 15 ms timeout would stop the arm every period (a real-time run
    # crawled until run.max_time); refused at load, with the value that would do
    with pytest.raises(ConfigError, match=r"robot.command_timeout.*0.02 s.*run.control_rate 50"):
        load_scenario("dome_real", ["run.control_rate=50"])
    sc = load_scenario("dome_real", ["run.control_rate=50", "robot.command_timeout=0.03"])
    assert sc.run.control_dt == pytest.approx(0.02)
    assert load_scenario("dome_real", ["run.control_rate=100"]).robot.command_timeout == 0.015
