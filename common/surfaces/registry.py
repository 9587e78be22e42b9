"""The registry of part kinds: name -> Shape class (one module per kind)."""

from __future__ import annotations

from common.errors import ConfigError
from common.surfaces.base import Shape
from common.surfaces.bump import Bumped
from common.surfaces.cylinder import Cylinder
from common.surfaces.dome import Dome
from common.surfaces.mesh import Mesh
from common.surfaces.plane import Plane
from common.surfaces.sine import Sine
from common.validate import PartConfig

REGISTRY: dict[str, type[Shape]] = {
    "plane": Plane,
    "sine": Sine,
    "dome": Dome,
    "cylinder": Cylinder,
    "mesh": Mesh,
}


def make_shape(cfg: PartConfig) -> Shape:
    try:
        cls = REGISTRY[cfg.kind]
    except KeyError:
        raise ConfigError(
            "workpiece.kind", f"unknown kind {cfg.kind!r}; known: {', '.join(REGISTRY)}"
        ) from None
    shape = cls(cfg)
    if cfg.bump[2] != 0.0:
        return Bumped(shape, cfg.bump)
    return shape
