"""replay node: publishes State(k) and Status(k-1) of a recording as robot_sim and the
controller did, then waits for the estimator's Estimate(k) (lockstep: as fast as the
estimator answers, the estimator sees exactly the inputs it saw in the recorded run) or
keeps the recording's 1 kHz pace by the wall clock (real time). Its record holds the replayed
truth and statuses under the names the run folder's assembly reads (robot_sim, controller).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time

import msgpack
import zenoh

from common.errors import ServiceError
from common.messages import Estimate, PhaseChange, now_ns
from common.node import NodeBase, NodeConfig, serve, wait_until
from services.replay.core import Recording

log = logging.getLogger(__name__)
RESEND_S = 0.2  # lockstep: State(k) re-sent while no Estimate(k) came


def add_flags(parser: argparse.ArgumentParser) -> list[str]:
    parser.add_argument(
        "--recording", required=True, metavar="RUN_DIR|FILE.mcap",
        help="a distributed run folder, or an MCAP written by forcetrace export",
    )  # fmt: skip
    parser.add_argument("--joint-topic", default="", help="another tool's log: its JointState")
    parser.add_argument("--wrench-topic", default="", help="another tool's log: its wrench")
    return ["recording", "joint_topic", "wrench_topic"]


class ReplayNode(NodeBase):
    service = "replay"

    def __init__(self, cfg: NodeConfig, session: zenoh.Session | None = None) -> None:
        super().__init__(cfg, session)
        opts = cfg.options
        self.recording = Recording.load(
            opts["recording"], cfg.scenario, opts.get("joint_topic", ""),
            opts.get("wrench_topic", ""),
        )  # fmt: skip
        self.pub_state = self.publisher(self.keys.robot_state)
        self.pub_status = self.publisher(self.keys.controller_status)
        self.pub_truth = self.publisher(self.keys.sim_truth)
        self.pub_phase = self.publisher(self.keys.phase)
        self.estimates = self.channel(
            self.keys.estimate, Estimate, critical=True, sender="estimator"
        )
        self.truth_out: list[bytes] = []
        self.status_out: list[bytes] = []
        log.info(
            "replaying %d states (%d statuses, %d truth) from %s", len(self.recording.states),
            len(self.recording.statuses), len(self.recording.truth), cfg.options["recording"],
        )  # fmt: skip

    def run(self) -> int:
        rec = self.recording
        sc = self.cfg.scenario
        lockstep = sc.mode == "lockstep"
        timeout = sc.run.lockstep_timeout
        dt = sc.run.control_dt  # a state every control period
        next_t = time.monotonic() + dt
        prev = -1
        for k in rec.answered_ticks() if lockstep else rec.ticks:
            if self.stop_event.is_set():
                return self.exit_code
            status = rec.statuses.get(prev)  # the previous state's status
            prev = k
            if status is not None:  # Status(k-1) first: the estimator waits for it
                self.pub_status.put(status)
            if not lockstep:
                wait_until(next_t)
                next_t += dt
            self.pub_state.put(rec.states[k])
            truth = rec.truth.get(k)
            if truth is not None:
                self.pub_truth.put(truth)
                self.truth_out.append(truth)
            if k in rec.statuses:
                self.status_out.append(rec.statuses[k])
            self.last_tick = k
            if lockstep:
                t_end = time.monotonic() + timeout
                t_resend = time.monotonic() + RESEND_S
                while True:
                    est = self.estimates.latest
                    if est is not None and est.tick >= k:
                        break
                    if time.monotonic() > t_resend:  # as robot_sim does: a peer may have
                        if status is not None:  # joined late; a repeat is answered the same
                            self.pub_status.put(status)
                        self.pub_state.put(rec.states[k])
                        t_resend = time.monotonic() + RESEND_S
                    if time.monotonic() > t_end:
                        raise ServiceError(
                            f"replay: no estimate for tick {k} within {timeout} s "
                            "(run.lockstep_timeout): the estimator stopped answering"
                        )
                    got = self.estimates.try_recv()
                    if got is None:
                        time.sleep(0.0002)
        if rec.statuses:  # the controller's last status, for the tick after the last state
            last = max(rec.statuses)
            if last not in rec.ticks:
                self.status_out.append(rec.statuses[last])
        if not lockstep:
            time.sleep(0.1)  # the estimator's last answers
        done = PhaseChange(tick=self.last_tick, stamp=self.last_tick * dt, wall_ns=now_ns(),
                           phase="done", reason="replay finished")  # fmt: skip
        self.pub_phase.put(done.encode())
        self.stop_event.wait(10.0)  # the launcher stops the run
        return 0

    def save_record(self) -> None:
        """The replayed truth and statuses, as robot_sim's and the controller's records."""
        d = self.cfg.record_dir
        if d:
            os.makedirs(d, exist_ok=True)
            for name, payloads in (("robot_sim", self.truth_out), ("controller", self.status_out)):
                with open(os.path.join(d, f"{name}.msgpack"), "wb") as fh:
                    fh.write(msgpack.packb(payloads, use_bin_type=True))
            with open(os.path.join(d, "replay.json"), "w") as fh:
                json.dump({"ticks": len(self.truth_out), "inputs": self.input_counts()}, fh)


def main(cfg: NodeConfig) -> int:
    return serve(ReplayNode(cfg))
