"""Shared fixtures of tests/unit/data: a tiny nuScenes-format database (``tests/helpers/nuscenes_fixture.py``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from tests.helpers import nuscenes_fixture


@pytest.fixture(scope="session")
def nuscenes_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny nuScenes ``v1.0-mini`` database, written once per session; do not modify it."""
    return nuscenes_fixture.write_tiny_nuscenes(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture
def nuscenes_copy(nuscenes_root: Path, tmp_path: Path) -> Path:
    """A private copy of the tiny database, for tests that corrupt it."""
    return Path(shutil.copytree(nuscenes_root, tmp_path / "nuscenes"))
