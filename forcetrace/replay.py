"""``forcetrace replay RUN_DIR``: the estimator (its own process) on a recorded run, fed by the
replay service through Zenoh; writes a run folder with the estimator's output, its errors
against the recorded ground truth, and how it compares with the recorded estimates.

Files: ``estimates.csv`` (per tick: the estimator's n_hat, n_raw, f_n, mu_bar, valid; the true
normal and normal force when the recording has them), ``replay.json`` (the estimator's normal
error RMS/max [deg] and normal-force error RMS [N] over the trace, and ``identical_estimates``
/ ``compared_estimates``: ticks whose estimate equals the recorded one in every field but the
wall-clock stamp), plus ``samples.csv``/``metrics.json`` as a run (trajectory columns from
the recorded controller statuses, estimator columns from this replay).
"""

from __future__ import annotations

import json
import logging
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError, MessageError
from common.messages import ControllerStatus, Estimate, GroundTruth, Message, RobotState

log = logging.getLogger(__name__)


def same_message(a: Message, b: Message) -> bool:
    """Every field equal (arrays to the bit, NaN equal to NaN) but the wall-clock stamp."""
    import dataclasses

    for f in dataclasses.fields(a):
        name = f.name
        if name == "wall_ns":
            continue
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            if not np.array_equal(va, vb, equal_nan=True):
                return False
        elif va != vb and not (isinstance(va, float) and np.isnan(va) and np.isnan(vb)):
            return False
    return True


def _decode_all(payloads: dict[int, bytes], cls: type[Message]) -> dict[int, Any]:
    out = {}
    for k, p in payloads.items():
        try:
            out[k] = cls.decode(p)
        except MessageError:
            continue
    return out


def controller_open_loop(
    sc: Any,
    path: Any,
    states: dict[int, RobotState],
    estimates: dict[int, Estimate],
    recorded: dict[int, ControllerStatus],
) -> dict[str, Any]:
    """The controller's core, open loop, on the recorded states and the replayed estimator's
    estimates (for State(k) the Estimate of the state ``run.estimate_lag`` periods before,
    as in lockstep; the previous state's for a real-time run's record): its statuses
    against the recorded ones (every field but the wall clock), its commands against the
    targets the robot followed (the next state's ``dq_target``: the command after the
    robot's link delay)."""
    from services.controller.core import ControllerCore, estimate_periods

    ctl = ControllerCore.from_path(sc, path)
    lag = estimate_periods(sc)
    compared = identical = matched = n_cmd = 0
    dq_err: list[float] = []
    first_diff: int | None = None
    ticks = sorted(states)
    for i, k in enumerate(ticks):
        cmd, status = ctl.update(states[k], estimates.get(ticks[i - lag]) if i >= lag else None)
        if k in recorded:
            compared += 1
            if same_message(status, recorded[k]):
                identical += 1
            elif first_diff is None:
                first_diff = k
        nxt = states.get(ticks[i + 1]) if i + 1 < len(ticks) else None
        if nxt is not None:
            n_cmd += 1
            err = float(np.max(np.abs(cmd.dq - nxt.dq_target)))
            dq_err.append(err)
            matched += err == 0.0
    return {
        "controller_compared_statuses": compared,
        "controller_identical_statuses": identical,
        "controller_first_differing_tick": first_diff,
        "controller_commands": n_cmd,
        "controller_commands_as_applied": matched,
        "controller_command_error_max_rad_s": float(np.max(dq_err)) if dq_err else None,
        "controller_final_phase": ctl.phase,
    }


def _mcap_scenario(file: Path) -> str:
    from mcap.reader import make_reader

    with file.open("rb") as fh:
        for meta in make_reader(fh).iter_metadata():
            if meta.name == "forcetrace" and "scenario.toml" in meta.metadata:
                return meta.metadata["scenario.toml"]
    raise ConfigError("recording", f"{file}: no forcetrace scenario in its metadata")


def replay_run(
    run_dir: Path, out: Path, realtime: bool = False, zargs: Any = None,
    log_level: str = "WARNING", scenario: str | None = None, joint_topic: str = "",
    wrench_topic: str = "", controller: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Replay ``run_dir`` into ``out``; returns ``replay.json``'s figures (``failure`` set when
    the replay did not complete). ``scenario`` (a file or built-in name) configures the
    estimator instead of the recording's own, and is required for another tool's MCAP
    (JointState + WrenchStamped: the controller status is then derived from the log).
    ``controller``: the controller's core open loop too (:func:`controller_open_loop`; a
    forcetrace recording only: another tool's log has no controller to compare with)."""
    from common.config import load_scenario
    from common.records import by_tick, read_record
    from common.runfolder import compute_metrics, samples_columns, write_run_folder
    from forcetrace.launcher import Launcher
    from services.planner.core import PlannerCore

    rec, scenario_file, foreign = _load_recording(run_dir, out, scenario, joint_topic,
                                                  wrench_topic)  # fmt: skip
    if controller and foreign:
        raise ConfigError(
            "--controller", "another tool's log has no controller status to compare with"
        )
    sc = load_scenario(str(scenario_file), [f"mode={'realtime' if realtime else 'lockstep'}"])
    path = PlannerCore(sc).path.to_msg()
    ns = f"forcetrace-replay/{uuid.uuid4().hex[:12]}"
    launcher = Launcher(
        sc, out, ns, zargs, services=("estimator", "replay"), log_level=log_level,
        extra_args={"replay": [
            "--recording", str(run_dir.resolve()), "--joint-topic", joint_topic,
            "--wrench-topic", wrench_topic,
        ]},
    )  # fmt: skip
    res = launcher.run(planned_path=path)
    metrics = compute_metrics(samples_columns(res.samples), path, sc.run.dt, res.wall_s, None)
    metrics["mode"] = sc.mode
    metrics["status"] = "failed" if res.failure else ("interrupted" if res.interrupted else "ok")
    metrics["failure"] = str(res.failure).split("\n", 1)[0] if res.failure else None
    write_run_folder(out, sc, res.samples, path, metrics)

    mine = by_tick(read_record(out / "records" / "estimator.msgpack"), Estimate)
    recorded = _decode_all(rec.estimates, Estimate)
    statuses = _decode_all(rec.statuses, ControllerStatus)
    compared = [k for k in mine if k in recorded]
    identical = sum(same_message(mine[k], recorded[k]) for k in compared)
    ang, df = _write_estimates(out, mine, _decode_all(rec.truth, GroundTruth), statuses)
    figures: dict[str, Any] = {
        "recording": str(run_dir),
        "derived_status": foreign,  # another tool's log: the status derived from it
        "mode": sc.mode,
        "states_replayed": len(rec.answered_ticks() if sc.mode == "lockstep" else rec.ticks),
        "estimates": len(mine),
        "compared_estimates": len(compared),
        "identical_estimates": int(identical),
        "estimator_normal_error_rms_deg": float(np.sqrt(np.mean(np.square(ang)))) if ang else None,
        "estimator_normal_error_max_deg": float(np.max(ang)) if ang else None,
        "estimator_force_error_rms_n": float(np.sqrt(np.mean(np.square(df)))) if df else None,
        "failure": metrics["failure"],
        "interrupted": bool(res.interrupted),
    }
    if controller:
        figures.update(
            controller_open_loop(sc, path, _decode_all(rec.states, RobotState), mine, statuses)
        )
    (out / "replay.json").write_text(json.dumps(figures, indent=2) + "\n")
    return figures


def _load_recording(
    run_dir: Path, out: Path, scenario: str | None, joint_topic: str, wrench_topic: str
) -> tuple[Any, Path, bool]:
    """(the recording, the scenario file that configures the estimator, whether the
    recording is another tool's log); refused (ConfigError) before anything starts."""
    from common.config import load_scenario, resolve_scenario_path
    from services.replay.core import Recording
    from services.replay.foreign import is_rosbag2

    if run_dir.is_file() or is_rosbag2(run_dir):  # an MCAP (forcetrace export's carries the
        # scenario in its metadata) or a rosbag2 folder
        out.mkdir(parents=True, exist_ok=True)
        foreign = Recording.is_foreign(run_dir)
        if scenario is not None:
            scenario_file = resolve_scenario_path(scenario)
        elif foreign:
            raise ConfigError(
                "recording", f"{run_dir} is another tool's log (no /forcetrace topics): the "
                "controller status the estimator needs every tick is derived from it given "
                "--scenario (the probe and the nominal part it was recorded with)",
            )  # fmt: skip
        else:
            scenario_file = out / "recorded-scenario.toml"
            scenario_file.write_text(_mcap_scenario(run_dir))
        sc0 = load_scenario(str(scenario_file))
        rec = Recording.from_mcap(run_dir, sc0 if foreign else None, joint_topic, wrench_topic)
        return rec, scenario_file, foreign
    scenario_file = run_dir / "scenario.toml"
    if not scenario_file.is_file():
        raise ConfigError("recording", f"{run_dir}: no scenario.toml (not a run folder)")
    rec = Recording.from_run(run_dir)
    if scenario is not None:
        scenario_file = resolve_scenario_path(scenario)
    return rec, scenario_file, False


def _write_estimates(
    out: Path, mine: dict[int, Estimate], truth: dict[int, GroundTruth],
    statuses: dict[int, ControllerStatus],
) -> tuple[list[float], list[float]]:  # fmt: skip
    """``estimates.csv`` (the replayed estimates beside the recorded truth); returns the
    normal errors [deg] and normal-force errors [N] over the trace in contact."""
    rows, ang, df = [], [], []
    for k in sorted(mine):
        e, t = mine[k], truth.get(k)
        n_true = t.normal_w if t is not None else np.full(3, np.nan)
        f_true = t.f_n if t is not None else np.nan
        rows.append([k, *e.n_hat, *e.n_raw, e.f_n, e.mu_bar, int(e.valid), *n_true, f_true])
        st = statuses.get(k)
        if t is not None and t.in_contact and st is not None and st.phase == "trace":
            c = float(np.clip(np.dot(e.n_hat, t.normal_w), -1.0, 1.0))
            ang.append(float(np.degrees(np.arccos(c))))
            df.append(e.f_n - t.f_n)
    header = ("tick,n_hat_x,n_hat_y,n_hat_z,n_raw_x,n_raw_y,n_raw_z,f_n_hat,mu_hat,valid,"
              "n_true_x,n_true_y,n_true_z,f_n_true")  # fmt: skip
    np.savetxt(out / "estimates.csv", np.array(rows, dtype=float).reshape(-1, 14),
               delimiter=",", header=header, comments="", fmt="%.10g")  # fmt: skip
    return ang, df
