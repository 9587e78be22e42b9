"""Validation helpers and the base of a part kind's own keys: the leaf every config module
(``common.config``, each kind in ``common.surfaces``) builds on.

Each check raises :class:`ConfigError` naming the dotted key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

from common.errors import ConfigError

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


def _check(key: str, ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(key, message)


def _positive(key: str, value: float) -> None:
    _check(key, math.isfinite(value) and value > 0.0, f"must be > 0, got {value!r}")


def _non_negative(key: str, value: float) -> None:
    _check(key, math.isfinite(value) and value >= 0.0, f"must be >= 0, got {value!r}")


def _in_range(key: str, value: float, lo: float, hi: float) -> None:
    _check(key, lo <= value <= hi, f"must be in [{lo}, {hi}], got {value!r}")


def _choice(key: str, value: str, choices: tuple[str, ...]) -> None:
    _check(key, value in choices, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")


@dataclass(frozen=True)
class PartParams:
    """A kind's own ``[workpiece]`` keys: each kind's module (``common/surfaces``) defines a
    frozen subclass, validated in its ``__post_init__`` with errors naming
    ``workpiece.<key>``, and names it as its Shape's ``Params``."""

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


class PartConfig(Protocol):
    """What a kind's Shape reads of a part's configuration (``common.config.WorkpieceConfig``
    is the one implementation): the kind, its pose in the base frame, friction and the
    kind's own keys."""

    kind: str
    position: Vec3
    rpy: Vec3
    friction: float
    params: PartParams | None
