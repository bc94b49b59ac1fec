"""Composing the real ``conf/`` tree in tests, the way ``python -m pedpnp.train`` does."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from tests.helpers.paths import CONF


def compose_config(*overrides: str, name: str = "config") -> DictConfig:
    """``conf/<name>.yaml`` with ``overrides`` (Hydra syntax), outside any Hydra run."""
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose(name, overrides=list(overrides))
