"""Validation helpers and the base of a part kind's own keys: the leaf every config module
(``common.config``, each kind in ``common.surfaces``) builds on.

Each check raises :class:`ConfigError` naming the dotted key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol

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
    bump: tuple[float, float, float, float]
    params: PartParams | None


# --------------------------------------------------------------------------------------------
# Keys declared once: each config field's unit, meaning and allowed values as its metadata,
# checked by one validator and listed by docs/scenarios.md (``python -m common.reference``).


@dataclass(frozen=True)
class Spec:
    """What a key allows. ``lo``/``hi``: a closed range (``hi`` may name a sibling key);
    ``positive``/``non_negative``: > 0 / >= 0; ``choices``; ``integer``; ``zero_ok``: 0 also
    allowed (meaning "automatic"); ``when``: checked only while a sibling key has a value;
    ``allowed``: the rule in words, for a key checked in its class's ``__post_init__``."""

    unit: str = ""
    doc: str = ""
    lo: float | None = None
    hi: float | str | None = None
    positive: bool = False
    non_negative: bool = False
    choices: tuple[str, ...] = ()
    integer: bool = False
    zero_ok: bool = False
    when: tuple[str, str] | None = None
    allowed: str = ""

    def check(self, key: str, value: object, owner: object) -> None:
        if self.when is not None and getattr(owner, self.when[0]) != self.when[1]:
            return
        if isinstance(value, tuple):
            for i, v in enumerate(value):
                if isinstance(v, int | float):
                    self._check_one(f"{key}[{i}]", v, owner)
            return
        self._check_one(key, value, owner)

    def _check_one(self, key: str, value: object, owner: object) -> None:
        if self.choices:
            _choice(key, str(value), self.choices)
            return
        if not isinstance(value, int | float) or isinstance(value, bool):
            return
        hi = getattr(owner, self.hi) if isinstance(self.hi, str) else self.hi
        if self.integer:
            _check(key, type(value) is int and self.lo <= value <= hi,  # type: ignore[operator]
                   f"must be an integer in [{self.lo}, {hi}], got {value!r}")  # fmt: skip
            return
        if self.zero_ok:
            ok = value == 0.0 or self.lo <= value <= hi  # type: ignore[operator]
            _check(key, ok, f"must be 0 (auto) or in [{self.lo}, {hi}] {self.unit}, got {value}")
            return
        if self.positive:
            _positive(key, value)
        if self.non_negative:
            _non_negative(key, value)
        if self.lo is not None and hi is not None:
            _in_range(key, value, self.lo, hi)  # type: ignore[arg-type]

    def rule(self, prefix: str) -> str:
        """The allowed values in words (the reference's column)."""
        if self.allowed:
            return self.allowed
        hi = f"{prefix}{self.hi}" if isinstance(self.hi, str) else self.hi
        parts = []
        if self.choices:
            parts.append(" \\| ".join(f"`{c}`" for c in self.choices))
        if self.positive:
            parts.append("> 0")
        if self.non_negative:
            parts.append(">= 0")
        if self.lo is not None and hi is not None:
            rng = f"[{_num(self.lo)}, {hi if isinstance(hi, str) else _num(hi)}]"
            parts.append(("integer in " if self.integer else "") + rng)
        text = ", ".join(parts)
        if self.zero_ok:
            text = f"0 (auto) or {text}"
        if self.when is not None:
            text += f" (when {self.when[0]} = `{self.when[1]}`)"
        return text


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def setting(default: Any, unit: str = "", doc: str = "", **rules: Any) -> Any:
    """A config field with its :class:`Spec` (a tuple default is fine: tuples are frozen)."""
    return dataclasses.field(default=default, metadata={"spec": Spec(unit, doc, **rules)})


def check_keys(obj: object, prefix: str) -> None:
    """Check every declared key of the config dataclass ``obj`` (errors name
    ``prefix + key``); cross-key rules stay in the class's ``__post_init__``."""
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        spec = f.metadata.get("spec")
        if spec is not None:
            spec.check(prefix + f.name, getattr(obj, f.name), obj)


def spec_of(cls: type, name: str) -> Spec | None:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get("spec")
    return None
