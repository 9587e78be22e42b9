"""Authentication and access control of a run's Zenoh network.

Every process authenticates with a **role** (its Zenoh user name) and a per-run password;
an ACL on every Zenoh instance lets each role publish only its own keys:

===========  ==========================================================================
role          may publish (under the run's namespace)
===========  ==========================================================================
robot_sim     ``robot/state``, ``sim/truth``, ``telemetry/state``, ``telemetry/truth``
estimator     ``estimator/estimate``, ``telemetry/estimate``
controller    ``robot/command``, ``controller/status``, ``controller/phase``, ``telemetry/status``
planner       ``planner/path`` (put, queryable, replies)
replay        ``robot/state``, ``sim/truth``, ``controller/status``, ``controller/phase``
              (``forcetrace replay``: a recording in place of robot_sim and the controller)
franka        robot_sim's keys (a real arm's driver in its place: ``--robot franka``)
launcher      ``run/control``; it is also the run's router, so it may forward everything
router        (``forcetrace router``, multi-host) forwards everything
viewer        nothing (dashboards, recorders: read only)
===========  ==========================================================================

plus each service's own ``heartbeat/<role>`` and liveliness token ``alive/<role>``. Every
role may subscribe to and query anything: reading is not what hurts.

How it is enforced (Zenoh 1.x): user/password authentication is one-way per link, the
*accepting* side checks the *opening* side's credentials against the dictionary. Every
listener has the dictionary, so a session without valid credentials cannot open a link to
any process of the run. On its ingress, each instance applies explicit **deny** rules to
every authenticated user name: the keys the role does not own. Links a process opened
itself lead to an endpoint it was told to connect to (gossip autoconnect is off, so it
never dials an address a stranger advertised): their remote is not authenticated by
user name and falls under the default permission (allow). Explicit denies win over any
allow in Zenoh's ACL, so valid credentials of another role never publish commands, on a
direct link or through a router (the router's ingress drops them before forwarding).

Multi-host: with ``forcetrace secrets DIR --tls --host H`` the directory also holds a CA,
a router certificate for the host names given, and a client certificate; links are then
TLS with mutual authentication (a session without the client certificate cannot even open
a TLS link to the router).

A secrets directory and every file in it must be readable by its owner only (``0700`` /
``0600``): :meth:`Secrets.load` refuses anything else.
"""

from __future__ import annotations

import json
import os
import secrets as _secrets
import stat
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError

SERVICE_ROLES = ("robot_sim", "estimator", "controller", "planner", "replay", "franka")
ROLES = (*SERVICE_ROLES, "launcher", "router", "viewer")
TRUSTED_ROLES = ("launcher", "router")  # routers: they forward what others publish

USERS_FILE = "users.txt"
TLS_FILES = ("ca.pem", "router.pem", "router.key", "client.pem", "client.key")

# key suffixes each role publishes (put/delete), besides its heartbeat
_PUTS: dict[str, tuple[str, ...]] = {
    "robot_sim": ("robot/state", "sim/truth", "telemetry/state", "telemetry/truth"),
    "estimator": ("estimator/estimate", "telemetry/estimate"),
    "controller": (
        "robot/command",
        "controller/status",
        "controller/phase",
        "telemetry/status",
    ),
    "planner": ("planner/path",),
    # replay plays a recording in place of robot_sim and the controller (never beside them)
    "replay": ("robot/state", "sim/truth", "controller/status", "controller/phase"),
    # franka: a real arm's driver in robot_sim's place (never beside it); its truth, only
    # on a test bench that knows it
    "franka": ("robot/state", "sim/truth", "telemetry/state", "telemetry/truth"),
    "launcher": ("run/control",),
    "router": (),
    "viewer": (),
}
_QUERYABLES: dict[str, tuple[str, ...]] = {"planner": ("planner/path",)}
# process name -> role, for heartbeats and liveliness tokens (a dashboard is a viewer)
_BEATERS = {**{s: s for s in SERVICE_ROLES}, "dashboard": "viewer"}


def owned_puts(role: str) -> tuple[str, ...]:
    """Key suffixes ``role`` may put or delete on (its own heartbeats included)."""
    return _PUTS[role] + tuple(f"heartbeat/{n}" for n, r in _BEATERS.items() if r == role)


def _denied(role: str) -> dict[str, list[str]]:
    """Key suffixes per message group that ``role`` may not send."""
    puts = sorted({k for r in ROLES if r != role for k in owned_puts(r)} - set(owned_puts(role)))
    queryables = sorted({k for r, ks in _QUERYABLES.items() if r != role for k in ks})
    tokens = sorted(f"alive/{n}" for n, r in _BEATERS.items() if r != role)
    return {"puts": puts, "queryables": queryables, "tokens": tokens}


_MESSAGES = {
    "puts": ["put", "delete"],
    "queryables": ["declare_queryable", "reply"],
    "tokens": ["liveliness_token"],
}


def role_of(process: str) -> str:
    """The role a process authenticates as by default (``dashboard`` -> ``viewer``)."""
    return _BEATERS.get(process, process)


def acl_config(namespace: str) -> dict[str, Any]:
    """The ``access_control`` section for a run under ``namespace`` (same on every process)."""
    rules, subjects, policies = [], [], []
    for role in ROLES:
        if role in TRUSTED_ROLES:
            continue
        ids = []
        for group, suffixes in _denied(role).items():
            if not suffixes:
                continue
            rid = f"deny-{group}-{role}"
            ids.append(rid)
            rules.append(
                {
                    "id": rid,
                    "permission": "deny",
                    "flows": ["ingress"],
                    "messages": _MESSAGES[group],
                    "key_exprs": [f"{namespace}/{s}" for s in suffixes],
                }
            )
        subjects.append({"id": f"user-{role}", "usernames": [role]})
        policies.append({"id": f"policy-{role}", "rules": ids, "subjects": [f"user-{role}"]})
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _check_private(path: Path) -> None:
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError("auth", f"cannot read {path}: {exc.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        mode = "700" if path.is_dir() else "600"
        raise ConfigError(
            "auth",
            f"{path} is accessible by other users (mode {stat.S_IMODE(st.st_mode):o}); "
            f"credentials must be private: chmod {mode} {path}",
        )


@dataclass(frozen=True)
class Secrets:
    """A run's credentials: ``users.txt`` (``role:password`` per line) and, for TLS, the
    CA, router and client certificates."""

    directory: Path
    passwords: dict[str, str]
    tls: bool

    @property
    def users_file(self) -> Path:
        return self.directory / USERS_FILE

    def file(self, name: str) -> str:
        return str(self.directory / name)

    @classmethod
    def create(cls, directory: str | os.PathLike[str], tls_hosts: tuple[str, ...] = ()) -> Secrets:
        """Write fresh random passwords for every role (and TLS certificates for
        ``tls_hosts``, the router's host names or addresses) into ``directory`` (made
        ``0700``; an existing ``users.txt`` there is refused, not overwritten)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o700)
        users = d / USERS_FILE
        if users.exists():
            raise ConfigError("auth", f"{users} exists: use that directory, or a new one")
        passwords = {r: _secrets.token_urlsafe(24) for r in ROLES}
        fd = os.open(users, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write("".join(f"{r}:{p}\n" for r, p in passwords.items()))
        if tls_hosts:
            _make_certificates(d, tls_hosts)
        return cls.load(d)

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> Secrets:
        d = Path(directory)
        if not d.is_dir():
            raise ConfigError(
                "auth", f"{d} is not a directory (make one with: forcetrace secrets {d})"
            )
        _check_private(d)
        users = d / USERS_FILE
        _check_private(users)
        passwords: dict[str, str] = {}
        for n, line in enumerate(users.read_text().splitlines(), 1):
            if not line.strip():
                continue
            user, sep, pwd = line.partition(":")
            if not sep or not user or not pwd:
                raise ConfigError("auth", f"{users} line {n}: expected 'role:password'")
            passwords[user] = pwd
        missing = [r for r in ROLES if r not in passwords]
        if missing:
            raise ConfigError("auth", f"{users} has no password for {', '.join(missing)}")
        present = [f for f in TLS_FILES if (d / f).exists()]
        if present and len(present) != len(TLS_FILES):
            lost = sorted(set(TLS_FILES) - set(present))
            raise ConfigError("auth", f"{d}: TLS files missing: {', '.join(lost)}")
        for f in present:
            if f.endswith(".key"):
                _check_private(d / f)
        return cls(directory=d, passwords=passwords, tls=bool(present))

    def zenoh_settings(self, role: str, namespace: str) -> dict[str, Any]:
        """Config paths -> JSON values for a process of ``role`` in ``namespace``."""
        if role not in ROLES:
            raise ConfigError("role", f"unknown role {role!r}; allowed: {', '.join(ROLES)}")
        out: dict[str, Any] = {
            "transport/auth/usrpwd": {
                "user": role,
                "password": self.passwords[role],
                "dictionary_file": str(self.users_file),
            },
            "access_control": acl_config(namespace),
            # never dial an address a stranger advertised: every link is configured
            "scouting/gossip/enabled": False,
        }
        if self.tls:
            out["transport/link/tls"] = {
                "root_ca_certificate": self.file("ca.pem"),
                "listen_certificate": self.file("router.pem"),
                "listen_private_key": self.file("router.key"),
                "connect_certificate": self.file("client.pem"),
                "connect_private_key": self.file("client.key"),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            }
        return out


def _openssl(*args: str, cwd: Path) -> None:
    try:
        subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, text=True)
    except FileNotFoundError:
        raise ConfigError("tls", "the openssl command is needed to make certificates") from None
    except subprocess.CalledProcessError as exc:
        raise ConfigError("tls", f"openssl {args[0]} failed: {exc.stderr.strip()}") from None


def _make_certificates(d: Path, hosts: tuple[str, ...], days: int = 825) -> None:
    """A CA (its key is deleted once it has signed), a router certificate whose names are
    ``hosts`` (IP addresses or DNS names) and a client certificate, all EC P-256."""
    import ipaddress

    def san(h: str) -> str:
        try:
            ipaddress.ip_address(h)
            return f"IP:{h}"
        except ValueError:
            return f"DNS:{h}"

    with tempfile.TemporaryDirectory(dir=d) as tmp:
        t = Path(tmp)
        ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
        _openssl(
            "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days),
            "-subj", "/CN=forcetrace run CA", cwd=t,
        )  # fmt: skip
        for name, cn, names in (
            ("router", "forcetrace-router", ",".join(san(h) for h in hosts)),
            ("client", "forcetrace-client", "DNS:forcetrace-client"),
        ):
            (t / f"{name}.ext").write_text(
                f"subjectAltName={names}\nbasicConstraints=CA:FALSE\n"
                "keyUsage=digitalSignature,keyEncipherment\n"
                f"extendedKeyUsage={'serverAuth' if name == 'router' else 'clientAuth'}\n"
            )
            _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                     "-subj", f"/CN={cn}", cwd=t)  # fmt: skip
            _openssl(
                "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-out", f"{name}.pem", "-days", str(days),
                "-extfile", f"{name}.ext", cwd=t,
            )  # fmt: skip
        for f in TLS_FILES:
            os.chmod(t / f, 0o600)
            os.replace(t / f, d / f)


def describe(settings: dict[str, Any]) -> str:
    """The settings without the password, for logs."""
    safe = json.loads(json.dumps(settings))
    safe.get("transport/auth/usrpwd", {}).pop("password", None)
    return json.dumps(safe)
