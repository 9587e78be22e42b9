"""Shared fixtures: unique namespaces, Rerun analytics off."""

from __future__ import annotations

import os
import uuid

import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")  # no network here; never phone home


@pytest.fixture
def namespace() -> str:
    """A namespace of its own per test, so parallel runs never cross-talk."""
    return f"forcetrace-test/{uuid.uuid4().hex[:12]}"


@pytest.fixture(scope="session")
def tessellated_dome(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """make(edge [m]) -> path of a PLY of the default dome (radius 0.15 m, cap 0.05 m)
    tessellated at that edge length (made once per session and edge)."""
    from common import parts

    root = tmp_path_factory.mktemp("meshes")
    made: dict[float, str] = {}

    def make(edge: float) -> str:
        if edge not in made:
            path = root / f"dome_{edge * 1e4:.0f}.ply"
            parts.write(path, *parts.tessellated_dome(0.15, 0.05, edge))
            made[edge] = str(path)
        return made[edge]

    return make
