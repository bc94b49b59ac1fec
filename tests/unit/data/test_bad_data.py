"""Bad data files give one error naming the file (and the row), and nothing is overwritten: a
truncated or corrupted cache shard, a file in the wrong format, a swapped file, a map of the wrong
dtype, values or shape, an ETH/UCY file with a bad row."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from pedpnp.data.cache import DataFileError, load_scene, save_scene
from pedpnp.data.simtown import MAP_CHANNELS, SimConfig, sim_config_hash, write_split
from pedpnp.data.simtown.datamodule import SimTownDataModule
from pedpnp.data.spec import SPEC_FIELDS
from pedpnp.data.types import RawFrame
from pedpnp.data.ucy.tracks import write_track_split

SIM = dict(x_min=-12.0, x_max=12.0, y_min=-12.0, y_max=12.0, resolution=0.5, num_sweeps=1)
SIM.update(horizon=1.0, dt=0.5, frames_per_scene=1, num_pedestrians=5, beams=8)
SIM.update(azimuth_steps=90)
SPEC = {k: v for k, v in SIM.items() if k in SPEC_FIELDS}
KNOBS = {k: v for k, v in SIM.items() if k not in SPEC_FIELDS}


def frame(rng: np.random.Generator, n: int = 3) -> RawFrame:
    return RawFrame(
        points=np.concatenate([rng.uniform(-6, 6, (500, 3)), np.zeros((500, 1))], 1).astype(
            np.float32
        ),
        map=np.zeros((len(MAP_CHANNELS), 32, 32), np.uint8),
        gt_boxes=np.concatenate([rng.uniform(-5, 5, (n, 3)), np.full((n, 2), 0.6)], 1).astype(
            np.float32
        ),
        gt_future=rng.uniform(-5, 5, (n, 2, 2)).astype(np.float32),
        gt_future_valid=np.ones((n, 2), bool),
        gt_num_points=np.full(n, 5, np.int32),
        meta={"scene_id": 0},
        extras={
            "behaviour": np.zeros(n, np.uint8),
            "track_id": np.arange(n, dtype=np.int32),
            "occluders": np.zeros((0, 7), np.float32),
        },
    )


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def corrupt(path: Path) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)  # zero 64 bytes inside a compressed member
    path.write_bytes(bytes(data))


def wrong_format(path: Path) -> None:
    path.write_text("frame ped x y\n0 1 2.0 3.0\n")  # a text file where a scene should be


def other_npz(path: Path) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, points=np.zeros((3, 3)))  # an .npz, but not a SimTown scene


DAMAGE = {"truncated": truncate, "corrupted": corrupt, "wrong format": wrong_format}
DAMAGE["another npz"] = other_npz


@pytest.mark.parametrize("how", list(DAMAGE))
def test_a_bad_cache_shard_is_named_and_kept(tmp_path, how):
    path = tmp_path / "scene_000000.npz"
    save_scene([frame(np.random.default_rng(0))], path)
    assert len(load_scene(path)) == 1
    DAMAGE[how](path)
    before = sha(path)
    with pytest.raises(DataFileError) as err:
        load_scene(path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and f"delete {path}" in msg and "\n" not in msg
    assert sha(path) == before  # left as it was, for inspection


def test_training_data_with_a_bad_shard_stops_without_regenerating_it(tmp_path):
    """Through the DataModule (what ``pedpnp.train`` calls): resume-generation keeps the bad
    file, the manifest step names it, nothing is overwritten."""
    cfg = SimConfig(**SIM)
    dm = SimTownDataModule(
        spec=SPEC,
        sim=KNOBS,
        voxel=dict(z_min=0.0, z_max=1.2, z_res=0.4),
        splits={"train": [0, 2]},
        cache_dir=str(tmp_path),
    )
    dm.prepare_data()
    folder = tmp_path / "simtown" / sim_config_hash(cfg) / "train"
    bad = folder / "scene_000001.npz"
    truncate(bad)
    before = {p.name: sha(p) for p in folder.iterdir()}
    with pytest.raises(DataFileError, match=rf"{bad}: not a readable SimTown scene file.*delete"):
        write_split(cfg, folder.parent, "train", [0, 1], progress=False)
    with pytest.raises(DataFileError, match=str(bad)):
        SimTownDataModule(
            spec=SPEC, sim=KNOBS, voxel=dict(z_min=0.0, z_max=1.2, z_res=0.4), splits={"train": [0, 2]},
            cache_dir=str(tmp_path),
        ).load("train")  # fmt: skip
    assert {p.name: sha(p) for p in folder.iterdir()} == before


def test_a_malformed_eth_ucy_row_is_named_before_anything_is_written(tmp_path):
    good = tmp_path / "good.txt"
    good.write_text("".join(f"{10 * f}\t1\t{0.1 * f:.2f}\t0.0\n" for f in range(40)))
    bad = tmp_path / "bad.txt"
    bad.write_text("0\t1\t1.0\t2.0\n10\t1\t1.1\t2.1\n20\t1\t1.2\n")
    binary = tmp_path / "binary.txt"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    cfg = SimConfig(**{**SIM, "dt": 0.4, "sweep_dt": 0.4, "horizon": 0.8, "frame_stride": 0.4})
    root = tmp_path / "cache"
    with pytest.raises(DataFileError) as err:
        write_track_split(cfg, root, "train", [good, bad], history=2, progress=False)
    assert str(err.value).startswith(f"{bad}:3: expected 4 fields") and "fix or remove" in str(
        err.value
    )
    with pytest.raises(DataFileError, match=rf"{binary}: cannot read as an ETH/UCY text file"):
        write_track_split(cfg, root, "train", [binary], history=2, progress=False)
    assert not list(root.rglob("scene_*.npz"))  # nothing written for the good file either


def _dm(cache_dir: Path) -> SimTownDataModule:
    voxel = dict(z_min=0.0, z_max=1.2, z_res=0.4)
    return SimTownDataModule(
        spec=SPEC, sim=KNOBS, voxel=voxel, splits={"train": [0, 2]}, cache_dir=str(cache_dir)
    )


@pytest.mark.parametrize("how", ["float x 255", "uint8 x 255"])
def test_a_map_that_is_not_0_1_is_refused_naming_the_file_and_field(tmp_path, how):
    bad = frame(np.random.default_rng(0))
    bad.map = (bad.map.astype(np.float32) + 1) * 255 if how.startswith("float") else bad.map + 255
    path = tmp_path / "scene_000000.npz"
    save_scene([bad], path)
    want = "dtype float32, expected uint8" if how.startswith("float") else "values up to 255"
    with pytest.raises(DataFileError, match=rf"{path} frame 0: field 'map' .*{want}.*delete"):
        load_scene(path)


def test_a_swapped_scene_file_is_refused_and_the_manifest_kept(tmp_path):
    dm = _dm(tmp_path)
    dm.prepare_data()
    folder = dm.root / "train"
    a, b = folder / "scene_000000.npz", folder / "scene_000001.npz"
    a.write_bytes(b.read_bytes())
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    with pytest.raises(DataFileError, match=rf"{a}: sha256 \w+ does not match manifest\.json"):
        _dm(tmp_path).prepare_data()
    with pytest.raises(DataFileError, match=rf"{a}: sha256 .*delete it to regenerate"):
        _dm(tmp_path).load("train")
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before  # byte-identical


def test_a_map_of_the_wrong_shape_is_named_on_load_not_in_collate(tmp_path):
    dm = _dm(tmp_path)
    dm.prepare_data()
    assert len(dm.load("train")) == 2  # real SimTown scenes pass every check
    folder = dm.root / "train"
    manifest = (folder / "manifest.json").read_bytes()
    wrong = folder / "scene_000001.npz"
    save_scene([frame(np.random.default_rng(1))], wrong)  # a 32 x 32 map, the grid is 48 x 48
    with pytest.raises(DataFileError, match="does not match"):  # the checksum catches it first
        _dm(tmp_path).load("train")
    assert (folder / "manifest.json").read_bytes() == manifest
    (folder / "manifest.json").unlink()  # no checksum to catch it: the shape check does
    with pytest.raises(DataFileError, match=rf"{wrong} frame 0: field 'map' has shape"):
        _dm(tmp_path).prepare_data()  # a leftover without an entry is not adopted
    assert not (folder / "manifest.json").exists()
