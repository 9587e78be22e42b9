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
