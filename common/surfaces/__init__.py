"""Kinds of workpiece surface, one class per kind, registered by name.

A kind is a :class:`~common.surfaces.base.Shape`: its own config keys (``Params``, a frozen
dataclass of :class:`common.config.PartParams` validated in the module), its height and
outward normal over the part frame's xy, the closest point, its extent, its MuJoCo geoms (or
contact proxy) and the grid the dashboard meshes. Adding a kind is one new module here plus
one line in :data:`REGISTRY`; the config knows the kinds from the registry alone, and
``tests/test_surfaces.py`` runs every core test on every registered kind.
"""

from __future__ import annotations

from common.surfaces.base import Shape
from common.surfaces.registry import REGISTRY, make_shape
from common.surfaces.surface import Surface

__all__ = ["REGISTRY", "Shape", "Surface", "make_shape"]
