"""Benchmark: the floor of the per-tick chain on the host it runs on, without forcetrace's code.

The services' loop is State(k) -> controller -> Command(k) -> robot steps, with the
estimator beside it (State(k) and Status(k-1) in, Estimate(k) out, the controller waiting for
Estimate(k-1) in lockstep with ``run.estimate_lag = 1``; the default 2 takes that wait off
the chain, which this floor does not model). This script runs that message pattern between
separate Python processes over Zenoh with the services' transport settings (peer mesh on loopback,
low-latency transport, no QoS, the same payload sizes, the controller pinned to a CPU of
its own as the launcher does), but each process's work is a busy loop of a given length
instead of MuJoCo, Pinocchio and msgpack. With the work set to what the services' cores
take in-process (measured here first, in the same run: ``--measure``), it gives the best a
Python-and-Zenoh loop of this shape can do on the host; with zero work, the cost of the
messages and wake-ups alone.

    .venv/bin/python benchmarks/bench_floor.py            # ~6 min, at 1 kHz of control
    .venv/bin/python benchmarks/bench_floor.py --rate 250 # at the real-time default rate
    .venv/bin/python benchmarks/bench_floor.py --ticks 20000

``--rate`` [Hz] sets the control period of everything measured: the cores' work per period
(``run.control_rate``), the floor's tick, and the services' runs; the last line compares the
services with the three-process floor of the cores' work (target: within 1.5x in late
commands and p99).

Prints, per variant, the lockstep tick time and real-time factor, and in real time (the
control period by the wall clock, the command due before the next period) the State ->
Command latency p50/p99 and the share of late commands, next to the targets (RTF >= 3;
p99 <= 40 % of the period, <= 10 late periods per 10^5).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from common.transport import ZenohArgs, free_ports, make_config  # noqa: E402

STATE_BYTES, COMMAND_BYTES, STATUS_BYTES, ESTIMATE_BYTES = 589, 140, 900, 260
SPIN_S = 0.002  # the services' run.spin_wait (lockstep receivers on the chain)


def out(*parts: str) -> None:
    sys.stdout.write("".join(parts) + "\n")
    sys.stdout.flush()


def busy(us: float) -> None:
    """Burn ``us`` microseconds of CPU (stands for a core's compute)."""
    if us <= 0:
        return
    t_end = time.perf_counter_ns() + int(us * 1e3)
    while time.perf_counter_ns() < t_end:
        pass


def recv_spin(sub, spin_s: float):  # type: ignore[no-untyped-def]
    """Poll for ``spin_s`` (yielding), then block: the services' Channel.recv."""
    t_end = time.perf_counter() + spin_s
    while time.perf_counter() < t_end:
        s = sub.try_recv()
        if s is not None:
            return s
        os.sched_yield()
    return sub.recv()


def mesh_up(session, ns: str, role: str, roles: list[str]) -> None:  # type: ignore[no-untyped-def]
    """Return once this process has heard every other role over its direct link (so the
    links are up, and the subscriptions declared before them have arrived); keep saying hello
    a while longer so the others hear this one too."""
    pub = session.declare_publisher(f"{ns}/hello/{role}")
    sub = session.declare_subscriber(f"{ns}/hello/*", zenoh.handlers.FifoChannel(1024))
    want = set(roles) - {role}
    seen: set[str] = set()
    t_all = None
    while t_all is None or time.monotonic() - t_all < 0.2:
        pub.put(b"1")
        time.sleep(0.01)
        while (s := sub.try_recv()) is not None:
            seen.add(str(s.key_expr).rsplit("/", 1)[-1])
        if t_all is None and want <= seen:
            t_all = time.monotonic()


def announce(ready, sub) -> object:  # type: ignore[no-untyped-def]
    """Say 'ready' every 20 ms until the first state arrives (a put before the link is up is
    lost); return that first sample."""
    while True:
        ready.put(b"1")
        t_end = time.monotonic() + 0.02
        while time.monotonic() < t_end:
            s = sub.try_recv()
            if s is not None:
                return s
            time.sleep(0.001)


def tick_of(sample) -> int:  # type: ignore[no-untyped-def]
    return int.from_bytes(sample.payload.to_bytes()[:8], "little")


def payload(tick: int, size: int) -> bytes:
    return tick.to_bytes(8, "little") + bytes(size - 8)


def pin_cpu(own_cpu: bool) -> None:
    """The controller's CPU (the last one) for ``own_cpu``, the others otherwise, as the
    launcher's default affinity; set before the session opens, so Zenoh's threads follow."""
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[-1]} if own_cpu else (set(cpus[:-1]) or set(cpus)))


def wait_tick(next_t: float) -> None:
    """Sleep to 0.2 ms before ``next_t`` (monotonic), then poll: robot_sim's wait_until."""
    while time.monotonic() < next_t - 2e-4:
        time.sleep(max(next_t - 2e-4 - time.monotonic(), 0))
    while time.monotonic() < next_t:
        os.sched_yield()


def write_result(spec: dict, lat_ns: list[int], wall_s: float, late: int) -> None:
    """The sim side's figures: tick time, State -> Command latency p50/p99, late commands."""
    n = spec["ticks"]
    lat = sorted(lat_ns)
    result = {
        "tick_us": 1e6 * wall_s / n, "p50_us": lat[len(lat) // 2] / 1e3,
        "p99_us": lat[int(0.99 * len(lat))] / 1e3, "late": late, "ticks": n,
    }  # fmt: skip
    Path(spec["out"]).write_text(json.dumps(result))


def recv_exact(sock, n: int) -> bytes:  # type: ignore[no-untyped-def]
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return bytes(buf)


def socket_main(role: str, spec: dict) -> None:
    """The same pattern (2 processes) over one plain TCP connection, no Zenoh: what the OS
    and Python alone cost on the host."""
    import socket
    import threading

    port, n, work = spec["ports"]["sim"], spec["ticks"], spec["work"]
    realtime = spec["mode"] == "realtime"
    if spec["pin"]:
        pin_cpu(role == "sock-ctl")
    if role == "sock-ctl":
        for _ in range(500):
            try:
                sock = socket.create_connection(("127.0.0.1", port))
                break
            except OSError:
                time.sleep(0.01)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for _ in range(n):
            k = int.from_bytes(recv_exact(sock, STATE_BYTES)[:8], "little")
            busy(work["ctl"])
            sock.sendall(payload(k, COMMAND_BYTES))
        sock.close()
        return
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(1)
    sock, _ = srv.accept()
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    lat, late, got, puts = [], 0, {}, {}
    t0 = time.perf_counter()
    if not realtime:
        for k in range(n):
            t_put = time.time_ns()
            sock.sendall(payload(k, STATE_BYTES))
            recv_exact(sock, COMMAND_BYTES)
            lat.append(time.time_ns() - t_put)
            busy(work["sim"])
    else:

        def reader() -> None:
            try:
                for _ in range(n):
                    k = int.from_bytes(recv_exact(sock, COMMAND_BYTES)[:8], "little")
                    got[k] = time.time_ns()
            except (ConnectionError, OSError):
                pass

        th = threading.Thread(target=reader, daemon=True)
        th.start()
        next_t = time.monotonic()
        for k in range(n):
            wait_tick(next_t)
            if k > 0 and (k - 1) not in got:
                late += 1
            busy(work["sim"])
            puts[k] = time.time_ns()
            sock.sendall(payload(k, STATE_BYTES))
            next_t += spec.get("period_s", 1e-3)
        th.join(timeout=1.0)
        lat = [got[k] - puts[k] for k in puts if k in got]
    write_result(spec, lat, time.perf_counter() - t0, late)
    sock.close()


def role_main(role: str, spec: dict) -> None:
    if role.startswith("sock-"):
        socket_main(role, spec)
        return
    ports = spec["ports"]
    others = [f"tcp/127.0.0.1:{p}" for r, p in ports.items() if r != role]
    args = ZenohArgs(listen=(f"tcp/127.0.0.1:{ports[role]}",), connect=tuple(others))
    if role == "est" and spec["est_cpu"].endswith("nice"):
        os.setpriority(os.PRIO_PROCESS, 0, 19)
    if spec["pin"]:
        pin_cpu(role == "ctl" or (role == "est" and spec["est_cpu"].startswith("ctl")))
    session = zenoh.open(make_config(args))
    ns = spec["ns"]
    work = spec["work"]
    n = spec["ticks"]
    realtime = spec["mode"] == "realtime"
    with_est = spec["estimator"]
    ready = session.declare_publisher(f"{ns}/ready/{role}")
    roles = ["sim", "ctl", "est"] if with_est else ["sim", "ctl"]
    if role == "sim":
        pub = session.declare_publisher(f"{ns}/state", express=True)
        arrivals: deque = deque()
        if realtime:
            sub = session.declare_subscriber(
                f"{ns}/command", lambda s: arrivals.append((time.time_ns(), tick_of(s)))
            )
        else:
            sub = session.declare_subscriber(f"{ns}/command", zenoh.handlers.FifoChannel(4096))
        peers = session.declare_subscriber(f"{ns}/ready/*", zenoh.handlers.FifoChannel(64))
        mesh_up(session, ns, role, roles)
        want = {"ctl", "est"} if with_est else {"ctl"}
        seen: set[str] = set()
        while seen != want:  # every peer's subscriptions are up
            s = peers.recv()
            seen.add(str(s.key_expr).rsplit("/", 1)[-1])
        time.sleep(0.5)
        lat, late = [], 0
        t0 = time.perf_counter()
        if not realtime:
            for k in range(n):
                t_put = time.time_ns()
                pub.put(payload(k, STATE_BYTES))
                busy(work["sim_after"])  # the truth, the record: after the state went out
                while True:
                    s = recv_spin(sub, SPIN_S)
                    if tick_of(s) == k:
                        break
                lat.append(time.time_ns() - t_put)
                busy(work["sim"])  # the step and the next state
        else:
            next_t = time.monotonic()
            puts: dict[int, int] = {}
            got: dict[int, int] = {}
            for k in range(n):
                wait_tick(next_t)
                while arrivals:
                    t_arr, kk = arrivals.popleft()
                    got[kk] = t_arr
                if k > 0 and (k - 1) not in got:
                    late += 1
                busy(work["sim"])
                puts[k] = time.time_ns()
                pub.put(payload(k, STATE_BYTES))
                busy(work["sim_after"])
                next_t += spec.get("period_s", 1e-3)
            time.sleep(0.05)
            while arrivals:
                t_arr, kk = arrivals.popleft()
                got[kk] = t_arr
            lat = [got[k] - puts[k] for k in puts if k in got]
        write_result(spec, lat, time.perf_counter() - t0, late)
        session.close()
        return
    if role == "ctl":
        sub = session.declare_subscriber(f"{ns}/state", zenoh.handlers.RingChannel(16))
        est = session.declare_subscriber(f"{ns}/estimate", zenoh.handlers.RingChannel(16))
        pub_cmd = session.declare_publisher(f"{ns}/command", express=True)
        pub_status = session.declare_publisher(f"{ns}/status", express=True)
        spin = SPIN_S  # also in real time: the floor, with the controller on its own CPU
        est_tick = -1
        mesh_up(session, ns, role, roles)
        first = announce(ready, sub)
        while True:
            s, first = (first, None) if first is not None else (recv_spin(sub, spin), None)
            k = tick_of(s)
            if with_est and not realtime and k > 0:
                while est_tick < k - 1:  # (est "after": Estimate(k-1) from Status(k-1))
                    est_tick = max(est_tick, tick_of(recv_spin(est, 0.0)))
            busy(work["ctl"])
            pub_cmd.put(payload(k, COMMAND_BYTES))
            busy(work["ctl_after"])  # the status's encoding, the record
            pub_status.put(payload(k, STATUS_BYTES))
            if k == n - 1:
                break
        time.sleep(0.3)
        session.close()
        return
    if role == "est":
        # "after": fed by the controller's Status(k) only (it would carry the state's
        # readings); otherwise State(k), with Status(k-1) awaited in lockstep
        after = spec["estimator"] == "after"
        status = session.declare_subscriber(f"{ns}/status", zenoh.handlers.RingChannel(16))
        sub = (
            status
            if after
            else session.declare_subscriber(f"{ns}/state", zenoh.handlers.RingChannel(16))
        )
        pub = session.declare_publisher(f"{ns}/estimate", express=True)
        st_tick = -1
        mesh_up(session, ns, role, roles)
        first = announce(ready, sub)
        while True:
            s, first = (first, None) if first is not None else (sub.recv(), None)
            k = tick_of(s)
            if not after and not realtime and k > 0:
                while st_tick < k - 1:
                    st_tick = max(st_tick, tick_of(status.recv()))
            busy(work["est"])
            pub.put(payload(k, ESTIMATE_BYTES))
            if k == n - 1:
                break
        time.sleep(0.3)
        session.close()


def run_variant(
    mode: str,
    work: dict,
    estimator: bool | str,
    ticks: int,
    pin: bool = True,
    est_cpu: str = "",
    period_s: float = 1e-3,
) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        spec = {
            "ports": dict(zip(("sim", "ctl", "est"), free_ports(3), strict=True)),
            "ns": f"floor/{os.getpid()}/{time.time_ns()}",
            "work": work, "ticks": ticks, "mode": mode, "estimator": estimator,
            "pin": pin, "out": str(Path(tmp) / "out.json"), "est_cpu": est_cpu,
            "period_s": period_s,
        }  # fmt: skip
        if estimator is False or estimator == "socket":
            del spec["ports"]["est"]
        sock = estimator == "socket"
        roles = ["sock-ctl"] if sock else ["ctl", "est"] if estimator else ["ctl"]
        procs = [
            subprocess.Popen([sys.executable, __file__, "--role", r, "--spec", json.dumps(spec)])
            for r in roles
        ]
        sim = subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--role",
                "sock-sim" if sock else "sim",
                "--spec",
                json.dumps(spec),
            ]
        )
        try:
            rc = sim.wait(timeout=60 + ticks * 0.005)
        except subprocess.TimeoutExpired:
            sim.kill()
            rc = -1
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        if rc != 0:
            raise SystemExit(f"bench_floor: the sim process failed (rc {rc})")
        return json.loads(Path(spec["out"]).read_text())


def measure_cores(rate: float) -> dict:
    """The services' cores in-process on dome_arc at ``rate`` [Hz] of control: median us per
    control period (ControllerCore.update, EstimatorCore.update, SimCore.step_period)."""
    import numpy as np

    from common.config import load_scenario
    from forcetrace.run import execute_run
    from services.controller.core import ControllerCore
    from services.estimator.core import EstimatorCore
    from services.robot_sim.core import SimCore

    ts: dict[str, list[int]] = {"ctl": [], "est": [], "sim": []}

    def wrap(cls: type, name: str, key: str) -> None:
        f = getattr(cls, name)

        def g(*a, **k):  # type: ignore[no-untyped-def]
            t0 = time.perf_counter_ns()
            r = f(*a, **k)
            ts[key].append(time.perf_counter_ns() - t0)
            return r

        g.__wrapped__ = f  # type: ignore[attr-defined]
        setattr(cls, name, g)

    wrap(ControllerCore, "update", "ctl")
    wrap(EstimatorCore, "update", "est")
    wrap(SimCore, "step_period", "sim")
    sc = load_scenario("dome_arc", [f"run.control_rate={rate:g}"])
    with tempfile.TemporaryDirectory() as tmp:
        m = execute_run(sc, Path(tmp) / "r", inprocess=True).metrics
    for cls, name in ((ControllerCore, "update"), (EstimatorCore, "update"),
                      (SimCore, "step_period")):  # fmt: skip
        setattr(cls, name, getattr(cls, name).__wrapped__)
    out = {k: float(np.median(v)) / 1e3 for k, v in ts.items()}
    out["rtf"] = float(m["realtime_factor"])
    return out


def services(reps: int, rate: float) -> tuple[float, float, float, float]:
    """The services themselves on dome_arc at ``rate`` [Hz] of control (no dashboard, as the
    floor has none): lockstep real-time factor; real time p50, p99 [us] and late commands
    per 10^5 control periods."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_loop import distributed, med

    rate_set = [f"run.control_rate={rate:g}"]
    ls = [distributed("dome_arc", rate_set, {}) for _ in range(reps)]
    rt = [distributed("dome_arc", [*rate_set, "mode=realtime"], {}) for _ in range(reps)]
    bad = [f"{m.get('mode')}: {m.get('failure')}" for m in ls + rt if m.get("status") != "ok"]
    if bad:  # a failed run's figures are not the services' speed: name it, print no number
        raise SystemExit("bench_floor: a run of the services failed: " + "; ".join(bad))
    # the runs' ticks are servo ticks (1 ms): control periods = ticks / servo ticks a period
    periods = sum(m["total_ticks"] / round(m["control_period_s"] / 1e-3) for m in rt)
    late = sum(m["late_commands"] for m in rt) / periods * 1e5
    return (med(ls, "realtime_factor"), med(rt, "latency_p50_us"), med(rt, "latency_p99_us"), late)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", default=None)
    ap.add_argument("--spec", default=None)
    ap.add_argument("--ticks", type=int, default=10000)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz]")
    args = ap.parse_args()
    if args.role:
        role_main(args.role, json.loads(args.spec))
        return
    period_us = 1e6 / args.rate
    cores = measure_cores(args.rate)
    # message handling around each core, measured separately (encode/decode ~7-14 us each)
    codec = 25.0
    work_real = {
        "sim": cores["sim"] + codec, "sim_after": 10.0, "ctl": cores["ctl"] + codec,
        "ctl_after": 15.0, "est": cores["est"] + codec,
    }  # fmt: skip
    zero = dict.fromkeys(work_real, 0.0)
    rtf_ip = cores.pop("rtf")
    out(
        f"control rate {args.rate:g} Hz; in-process medians on dome_arc [us a period]: "
        + ", ".join(f"{k} {v:.0f}" for k, v in cores.items())
        + f"; in-process chain (sim + controller + estimator) {sum(cores.values()):.0f} us a "
        f"period of {period_us:.0f}; in-process real-time factor {rtf_ip:.2f} "
        f"(50 % of it: {rtf_ip / 2:.2f})"
    )
    variants = [
        ("2 processes, one plain TCP socket (no Zenoh), no work", zero, "socket"),
        ("2 processes, no work", zero, False),
        ("2 processes, the cores' work", work_real, False),
        ("3 processes (estimator beside), no work", zero, True),
        ("3 processes (estimator beside), the cores' work", work_real, True),
        ("3 processes, estimator at nice 19", work_real, True, "nice"),
        (
            "3 processes, estimator on Status(k) only, on the controller's CPU",
            work_real,
            "after",
            "ctl",
        ),
    ]
    out()
    out("| variant | lockstep tick [us] | lockstep RTF | real time p50 [us] | p99 [us] | "
          "late per 10^5 |")  # fmt: skip
    out("|---|---|---|---|---|---|")
    floor: tuple[float, float] | None = None  # the three processes with the cores' work
    for name, work, est, *cpu in variants:
        ec = cpu[0] if cpu else ""
        kw = {"est_cpu": ec, "period_s": period_us / 1e6}
        ls = [run_variant("lockstep", work, est, args.ticks, **kw) for _ in range(args.reps)]
        rt = [run_variant("realtime", work, est, args.ticks, **kw) for _ in range(args.reps)]
        tick = statistics.median(r["tick_us"] for r in ls)
        late = sum(r["late"] for r in rt) / sum(r["ticks"] for r in rt) * 1e5
        p99 = statistics.median(r["p99_us"] for r in rt)
        if name == "3 processes (estimator beside), the cores' work":
            floor = (late, p99)
        out(
            f"| {name} | {tick:.0f} | {period_us / tick:.2f} | "
            f"{statistics.median(r['p50_us'] for r in rt):.0f} | {p99:.0f} | {late:.0f} |",
        )
    rtf, p50, p99, late = services(args.reps, args.rate)
    out(
        f"| the services (forcetrace run dome_arc, no dashboard) | {period_us / rtf:.0f} | "
        f"{rtf:.2f} | {p50:.0f} | {p99:.0f} | {late:.0f} |"
    )
    if floor is not None:
        f_late, f_p99 = floor
        ratio = (late / f_late) if f_late > 0 else (0.0 if late == 0 else float("inf"))
        out(
            f"\nthe services against the three-process floor: late commands {late:.0f} vs "
            f"{f_late:.0f} per 10^5 ({ratio:.2f}x), p99 {p99:.0f} vs {f_p99:.0f} us "
            f"({p99 / f_p99:.2f}x); target within 1.5x"
        )
    out(
        f"targets: lockstep RTF >= 3 and >= 50 % of in-process; real time p99 <= "
        f"{0.4 * period_us:.0f} us (40 % of the period), <= 10 late per 10^5"
    )


if __name__ == "__main__":
    main()
