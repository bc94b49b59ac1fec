"""Fixtures every test folder can use: the composed smoke config, a tiny module, a hand-made batch.

The factories themselves live in ``tests/helpers`` (importable as ``tests.helpers.*``) so tests
that need other sizes call them directly.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from omegaconf import DictConfig

from pedpnp.data.types import Batch
from pedpnp.training.module import PnPModule
from tests.helpers.config import compose_config
from tests.helpers.factories import make_batch, make_module


@pytest.fixture
def cfg_smoke(tmp_path: Path) -> Callable[..., DictConfig]:
    """``cfg_smoke(*overrides)``: the train config at ``scale=smoke`` with its data cache in a
    private temporary folder."""

    def make(*overrides: str) -> DictConfig:
        return compose_config("scale=smoke", f"data.cache_dir={tmp_path / 'cache'}", *overrides)

    return make


@pytest.fixture
def tiny_module() -> PnPModule:
    """A fresh seed-independent tiny SA-GNN module (:func:`tests.helpers.factories.make_module`)."""
    return make_module()


@pytest.fixture
def tiny_batch() -> Batch:
    """Two hand-made frames with 3 and 2 pedestrians (:func:`tests.helpers.factories.make_batch`)."""
    return make_batch()
