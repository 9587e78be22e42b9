"""Kinds of workpiece surface, one class per kind, registered by name.

A kind is a :class:`~common.surfaces.base.Shape`: its own config keys (``Params``, a frozen
dataclass of :class:`common.config.PartParams` validated in the module), its height and
outward normal over the part frame's xy, the closest point, its extent, its MuJoCo geoms (or
contact proxy) and the grid the dashboard meshes. Adding a kind is one new module here plus
one line in :data:`REGISTRY`; the config knows the kinds from the registry alone, and
``tests/test_surfaces.py`` runs every core test on every registered kind.
"""

from __future__ import annotations

from common.config import WorkpieceConfig
from common.errors import ConfigError
from common.surfaces.base import Shape
from common.surfaces.cylinder import Cylinder
from common.surfaces.dome import Dome
from common.surfaces.mesh import Mesh
from common.surfaces.plane import Plane
from common.surfaces.sine import Sine

REGISTRY: dict[str, type[Shape]] = {
    "plane": Plane,
    "sine": Sine,
    "dome": Dome,
    "cylinder": Cylinder,
    "mesh": Mesh,
}


def make_shape(cfg: WorkpieceConfig) -> Shape:
    try:
        cls = REGISTRY[cfg.kind]
    except KeyError:
        raise ConfigError(
            "workpiece.kind", f"unknown kind {cfg.kind!r}; known: {', '.join(REGISTRY)}"
        ) from None
    return cls(cfg)


__all__ = ["REGISTRY", "Shape", "make_shape"]
