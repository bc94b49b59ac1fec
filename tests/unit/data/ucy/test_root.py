"""Where ``data=ucy`` finds its tracks: the packaged files unless data.root / PEDPNP_UCY_ROOT says."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig
from tests.helpers.paths import CONF, ROOT, UCY

from pedpnp.data.datamodule import resolve_data_root

FILES = ["crowds_zara01.txt", "crowds_zara02.txt", "crowds_zara03.txt"]
FILES += ["students001.txt", "students003.txt", "uni_examples.txt"]


def _ucy(*overrides: str) -> DictConfig:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("config", overrides=["data=ucy", "scale=smoke", *overrides])


def test_the_tracks_are_packaged_inside_pedpnp() -> None:
    assert UCY == ROOT / "src" / "pedpnp" / "resources" / "eth_ucy"  # editable checkout
    assert all((UCY / name).stat().st_size > 100_000 for name in FILES)
    assert (UCY / "README.md").is_file()


def test_root_none_is_the_default_and_none_without_one_is_refused(tmp_path: Path) -> None:
    assert resolve_data_root(None, default=tmp_path) == tmp_path
    assert resolve_data_root("", default=tmp_path) == tmp_path
    with pytest.raises(ValueError, match=r"data\.root is not set"):
        resolve_data_root(None)


def test_data_ucy_reads_the_packaged_files_by_default(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("PEDPNP_UCY_ROOT", raising=False)
    monkeypatch.chdir(tmp_path)  # any working directory
    cfg = _ucy(f"data.cache_dir={tmp_path / 'cache'}")
    assert cfg.data.root is None
    assert instantiate(cfg.data).data_root == UCY


def test_env_and_override_replace_the_packaged_root(monkeypatch, tmp_path) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    for name in FILES[:5]:  # the ones conf/data/ucy.yaml splits
        shutil.copy(UCY / name, mine)
    cache = f"data.cache_dir={tmp_path / 'cache'}"
    monkeypatch.setenv("PEDPNP_UCY_ROOT", str(mine))
    assert instantiate(_ucy(cache).data).data_root == mine
    monkeypatch.delenv("PEDPNP_UCY_ROOT")
    assert instantiate(_ucy(cache, f"data.root={mine}").data).data_root == mine
    with pytest.raises(InstantiationException, match=r"crowds_zara01\.txt not found"):
        instantiate(_ucy(cache, f"data.root={tmp_path}").data)
