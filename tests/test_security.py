"""Authentication and access control (common.security): the ACL's rules, the credentials
directory, and real Zenoh sessions on explicit loopback endpoints: who may join, who may
publish what, directly and through a router."""

from __future__ import annotations

import os
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from common.errors import ConfigError
from common.keys import Keys
from common.security import ROLES, TRUSTED_ROLES, Secrets, _denied, acl_config, owned_puts
from common.transport import ZenohArgs, free_port, open_session

SETTLE_S = 0.4  # for declarations to reach the other sessions


@pytest.fixture
def secrets(tmp_path: Path) -> Secrets:
    return Secrets.create(tmp_path / "secrets")


# ---------------------------------------------------------------------------------------------
def test_each_role_is_denied_exactly_what_others_own() -> None:
    for role in ROLES:
        if role in TRUSTED_ROLES:
            continue
        denied = set(_denied(role)["puts"])
        assert not denied & set(owned_puts(role)), role
        others = {k for r in ROLES if r != role for k in owned_puts(r)} - set(owned_puts(role))
        assert denied == others, role
    assert "robot/command" in _denied("estimator")["puts"]
    assert "robot/command" not in _denied("controller")["puts"]
    assert "planner/path" in _denied("controller")["queryables"]
    assert "alive/robot_sim" in _denied("viewer")["tokens"]
    acl = acl_config("ns/x")
    assert acl["default_permission"] == "allow" and acl["enabled"] is True
    subjects = {s["id"] for s in acl["subjects"]}
    assert subjects == {f"user-{r}" for r in ROLES if r not in TRUSTED_ROLES}
    # every key the run uses is owned by exactly one role of a run (replay stands in for
    # robot_sim and the controller, franka for robot_sim: never beside them)
    suffixes = {k[len("ns/x/") :] for k, _m, _w in Keys("ns/x").table() if "*" not in k}
    owners = {
        s: [r for r in ROLES if r not in ("replay", "franka") and s in owned_puts(r)]
        for s in suffixes
    }
    assert all(len(o) == 1 for s, o in owners.items()), owners
    assert "robot/command" in _denied("replay")["puts"]  # a replay never moves an arm
    assert set(owned_puts("franka")) - {"heartbeat/franka"} == set(owned_puts("robot_sim")) - {
        "heartbeat/robot_sim"
    }


def test_secrets_directory_is_private_and_complete(tmp_path: Path) -> None:
    s = Secrets.create(tmp_path / "d")
    assert set(s.passwords) == set(ROLES) and len(set(s.passwords.values())) == len(ROLES)
    assert os.stat(s.users_file).st_mode & 0o777 == 0o600
    assert os.stat(s.directory).st_mode & 0o777 == 0o700
    with pytest.raises(ConfigError, match="exists"):
        Secrets.create(tmp_path / "d")
    os.chmod(s.users_file, 0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        Secrets.load(s.directory)
    os.chmod(s.users_file, 0o600)
    s.users_file.write_text("controller:x\n")
    with pytest.raises(ConfigError, match="no password for"):
        Secrets.load(s.directory)
    with pytest.raises(ConfigError, match="not a directory"):
        Secrets.load(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="unknown role"):
        Secrets.create(tmp_path / "e").zenoh_settings("root", "ns")


def test_tls_certificates_are_made_and_checked(tmp_path: Path) -> None:
    s = Secrets.create(tmp_path / "t", tls_hosts=("127.0.0.1", "router.local"))
    assert s.tls
    tls = s.zenoh_settings("controller", "ns")["transport/link/tls"]
    assert tls["enable_mtls"] is True and Path(tls["root_ca_certificate"]).is_file()
    assert not (s.directory / "ca.key").exists()  # the CA signs once and is gone
    (s.directory / "client.key").unlink()
    with pytest.raises(ConfigError, match="TLS files missing: client.key"):
        Secrets.load(s.directory)


# ---------------------------------------------------------------------------------------------
def _session(
    stack: ExitStack, secrets: Secrets | None, role: str, ns: str, listen: str | None = None,
    connect: str | None = None, password: str | None = None, mode: str = "peer",
) -> zenoh.Session | None:  # fmt: skip
    """A session as ``role`` (None secrets: no credentials; ``password``: a wrong one)."""
    auth = None
    if secrets is not None:
        auth = str(secrets.directory)
        if password is not None:  # a copy of the directory with this role's password changed
            bad = secrets.directory.parent / f"bad-{role}"
            if not bad.exists():
                bad.mkdir(mode=0o700)
                lines = [
                    f"{r}:{password if r == role else p}" for r, p in secrets.passwords.items()
                ]
                fd = os.open(bad / "users.txt", os.O_WRONLY | os.O_CREAT, 0o600)
                with os.fdopen(fd, "w") as fh:
                    fh.write("\n".join(lines) + "\n")
            auth = str(bad)
    args = ZenohArgs(
        mode=mode, listen=(listen,) if listen else (), connect=(connect,) if connect else (),
        auth=auth, role=role if auth else None, namespace=ns if auth else None,
    )  # fmt: skip
    session = open_session(args)
    stack.callback(session.close)
    return session


class Inbox:
    def __init__(self, session: zenoh.Session, keys: list[str]) -> None:
        self.got: dict[str, int] = dict.fromkeys(keys, 0)
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.got[str(sample.key_expr)] += 1

    def counts(self) -> dict[str, int]:
        with self.lock:
            return dict(self.got)


def _attack(session: zenoh.Session, keys: Keys, n: int = 20) -> None:
    for _ in range(n):
        for k in (keys.robot_command, keys.phase, keys.run_control, keys.estimate):
            session.put(k, b"x")
    time.sleep(SETTLE_S)


def test_only_the_owner_role_publishes_on_a_direct_link(secrets: Secrets, namespace: str) -> None:
    keys = Keys(namespace)
    ep = f"tcp/127.0.0.1:{free_port()}"
    watched = [keys.robot_command, keys.phase, keys.run_control, keys.estimate]
    with ExitStack() as stack:
        robot = _session(stack, secrets, "robot_sim", namespace, listen=ep)
        inbox = Inbox(robot, watched)
        results = {}
        for who, role, pwd in (
            ("controller", "controller", None),
            ("estimator", "estimator", None),
            ("viewer", "viewer", None),
            ("launcher", "launcher", None),
            ("wrong password", "controller", "guessed"),
        ):
            s = _session(stack, secrets, role, namespace, connect=ep, password=pwd)
            time.sleep(SETTLE_S)
            before = inbox.counts()
            _attack(s, keys)
            after = inbox.counts()
            results[who] = {k.rsplit("/", 1)[-1]: after[k] - before[k] for k in watched}
            results[who]["linked"] = len(list(s.info.peers_zid()))
            s.close()
        # no credentials at all (an unauthenticated session)
        s = _session(stack, None, "x", namespace, connect=ep)
        time.sleep(SETTLE_S)
        before = inbox.counts()
        _attack(s, keys)
        after = inbox.counts()
        results["no credentials"] = {k.rsplit("/", 1)[-1]: after[k] - before[k] for k in watched}
        results["no credentials"]["linked"] = len(list(s.info.peers_zid()))
    assert results["controller"] == {
        "command": 20, "phase": 20, "control": 0, "estimate": 0, "linked": 1
    }, results  # fmt: skip
    assert results["estimator"] == {
        "command": 0, "phase": 0, "control": 0, "estimate": 20, "linked": 1
    }, results  # fmt: skip
    assert results["viewer"] == {
        "command": 0, "phase": 0, "control": 0, "estimate": 0, "linked": 1
    }, results  # fmt: skip
    assert results["launcher"]["control"] == 20, results
    for who in ("wrong password", "no credentials"):
        assert results[who] == {
            "command": 0, "phase": 0, "control": 0, "estimate": 0, "linked": 0
        }, (who, results)  # fmt: skip


def test_a_router_forwards_only_what_the_sender_may_publish(
    secrets: Secrets, namespace: str
) -> None:
    """The robot connects to a router as a peer (as a launcher's services do); the
    controller, and a rogue with the estimator's credentials, join it as clients (as a
    service started alone on another host does)."""
    keys = Keys(namespace)
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        _session(stack, secrets, "router", namespace, listen=ep, mode="router")
        robot = _session(stack, secrets, "robot_sim", namespace, connect=ep)
        inbox = Inbox(robot, [keys.robot_command])
        ctl = _session(stack, secrets, "controller", namespace, connect=ep, mode="client")
        rogue = _session(stack, secrets, "estimator", namespace, connect=ep, mode="client")
        time.sleep(2 * SETTLE_S)
        for _ in range(25):
            rogue.put(keys.robot_command, b"rogue")
        time.sleep(SETTLE_S)
        rogue_got = inbox.counts()[keys.robot_command]
        for _ in range(25):
            ctl.put(keys.robot_command, b"ok")
        time.sleep(SETTLE_S)
        total = inbox.counts()[keys.robot_command]
    assert rogue_got == 0
    assert total == 25


def test_a_service_cli_without_credentials_exits_2(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    p = subprocess.run(
        [sys.executable, "-m", "services.planner", "--scenario", "plate_line"],
        cwd=root, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert "--auth DIR" in p.stderr and "--insecure" in p.stderr
