"""The forcetrace exception hierarchy: every error names the bad value and what is allowed."""

from __future__ import annotations


class ForcetraceError(Exception):
    """Base of every error forcetrace raises on purpose."""


class ConfigError(ForcetraceError):
    """A scenario or configuration value is unknown, of the wrong type or out of range."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.detail = message
        super().__init__(f"{key}: {message}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.key, self.detail))


class MessageError(ForcetraceError):
    """A message failed to encode or decode; names the message type and the field."""

    def __init__(self, message_type: str, field: str, message: str) -> None:
        self.message_type = message_type
        self.field = field
        self.detail = message
        super().__init__(f"{message_type}.{field}: {message}")

    def __reduce__(self) -> tuple[type, tuple[str, str, str]]:
        return (type(self), (self.message_type, self.field, self.detail))


class PathError(ForcetraceError):
    """A path leaves the workpiece, is out of reach or is degenerate."""


class KinematicsError(ForcetraceError):
    """A kinematic request cannot be met (unreachable pose, IK did not converge)."""


class ServiceError(ForcetraceError):
    """A service failed at run time (lost peer, lockstep timeout).

    ``who``: the service the failure is due to, when another than the one raising it (the
    robot stopped for want of commands: the controller); ``kind``: what happened, in one word
    (``starved``, ``peer_lost``, ``limit``, ``stall``, ``timeout``, ``time_limit``). The node
    writes both, with its phase, as the structured cause the launcher reads."""

    def __init__(self, reason: str, who: str = "", kind: str = "") -> None:
        self.reason = reason
        self.who = who
        self.kind = kind
        super().__init__(reason)

    def __reduce__(self) -> tuple[type, tuple[str, str, str]]:
        return (type(self), (self.reason, self.who, self.kind))


class NodeStop(BaseException):  # noqa: N818 - a control-flow signal, like KeyboardInterrupt
    """Raised in a node's loop to leave a blocking ``recv`` and stop cleanly."""


class Interrupted(ForcetraceError):
    """A run stopped by a signal (Ctrl-C) before it had anything to record (exit 130)."""
