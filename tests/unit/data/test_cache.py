"""The shared scene cache: quantisation round trip, and the one split writer (resume, copies,
manifest with sha256, size and mtime), verified on load; a read-only complete cache works."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import pedpnp.data.cache as cache
from pedpnp.core.io import file_sha256
from pedpnp.data.cache import (
    POINT_QUANTUM,
    DataFileError,
    SceneJob,
    dequantise,
    load_scene,
    quantise_points,
    read_manifest,
    scene_counts,
    write_split,
)
from pedpnp.data.types import RawFrame

CALLS: list[int] = []


def make_scene(seed: int, n: int = 2) -> list[RawFrame]:
    """Two frames of ``n`` pedestrians; records each call (the writer must skip cached scenes)."""
    CALLS.append(seed)
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(2):
        boxes = np.zeros((n, 5), np.float32)
        boxes[:, :2] = rng.uniform(-5, 5, (n, 2))
        frames.append(
            RawFrame(
                points=quantise_points(np.c_[rng.uniform(-9, 9, (30, 3)), np.zeros(30)]),
                map=np.zeros((2, 4, 4), np.uint8),
                gt_boxes=boxes,
                gt_future=np.zeros((n, 3, 2), np.float32),
                gt_future_valid=np.ones((n, 3), bool),
                gt_num_points=np.arange(n, dtype=np.int32),
                meta={"scene_id": seed},
                extras={
                    "behaviour": np.zeros(n, np.uint8),
                    "track_id": np.arange(n, dtype=np.int32),
                    "occluders": np.zeros((0, 7), np.float32),
                },
            )
        )
    return frames


def test_quantised_points_round_trip_exactly():
    pts = quantise_points(np.random.default_rng(0).uniform(-50, 50, (100, 4)))
    q = np.round(pts[:, :3].astype(np.float64) / POINT_QUANTUM)
    np.testing.assert_array_equal(dequantise(q.astype(np.int16)), pts[:, :3])


def test_write_split_builds_missing_scenes_copies_twins_and_writes_the_manifest(tmp_path):
    CALLS.clear()
    jobs = [SceneJob(f"scene_{s:06d}.npz", make_scene, (s,)) for s in (1, 2)]
    folder = write_split(tmp_path / "a", jobs, {"dataset": "test"}, progress=False)
    assert CALLS == [1, 2]
    man = read_manifest(folder)
    assert man["dataset"] == "test" and man["scene_count"] == 2
    assert (man["frame_count"], man["pedestrian_count"]) == (4, 8)
    assert man["files"] == {j.name: file_sha256(folder / j.name) for j in jobs}
    assert scene_counts(folder / "scene_000001.npz") == (2, 4)
    assert load_scene(folder / "scene_000002.npz")[0].meta == {"scene_id": 2}

    (folder / "scene_000001.npz").unlink()
    write_split(folder, jobs, {"dataset": "test"}, progress=False)  # resume: only scene 1
    again = read_manifest(folder)
    assert CALLS == [1, 2, 1] and again["files"] == man["files"]
    assert {k: v for k, v in again.items() if k != "file_stats"} == {
        k: v for k, v in man.items() if k != "file_stats"
    }

    twin = [SceneJob(j.name, make_scene, j.args, copy_from=(folder / j.name,)) for j in jobs]
    other = write_split(tmp_path / "b", twin, {"dataset": "test"}, progress=False)
    assert CALLS == [1, 2, 1]  # copied, not built
    assert json.loads((other / "manifest.json").read_text())["files"] == man["files"]


def test_duplicate_scene_names_are_refused(tmp_path):
    job = SceneJob("scene_000001.npz", make_scene, (1,))
    with pytest.raises(ValueError, match="duplicates"):
        write_split(tmp_path, [job, job], {}, progress=False)


def _split(folder: Path) -> tuple[Path, list[SceneJob]]:
    jobs = [SceneJob(f"scene_{s:06d}.npz", make_scene, (s, 1 + s)) for s in (1, 2)]
    return write_split(folder, jobs, {"dataset": "test"}, progress=False), jobs


def test_manifest_records_size_and_mtime_and_trusts_them(tmp_path, monkeypatch):
    folder, _ = _split(tmp_path)
    stats = read_manifest(folder)["file_stats"]
    for name, st in stats.items():
        s = os.stat(folder / name)
        assert st == {"size": s.st_size, "mtime_ns": s.st_mtime_ns}

    def boom(path):
        raise AssertionError(f"hashed {path}")

    monkeypatch.setattr(cache, "file_sha256", boom)  # size + mtime match: no hashing
    assert len(load_scene(folder / "scene_000001.npz")) == 2


def test_a_swapped_file_is_refused_and_the_manifest_kept(tmp_path):
    folder, jobs = _split(tmp_path)
    manifest = (folder / "manifest.json").read_bytes()
    a, b = folder / "scene_000001.npz", folder / "scene_000002.npz"
    a.write_bytes(b.read_bytes())  # a valid scene file, but not this one
    msg = rf"{a}: sha256 {file_sha256(a)} does not match manifest.json .*delete it to regenerate"
    with pytest.raises(DataFileError, match=msg):
        load_scene(a)
    with pytest.raises(DataFileError, match=msg):
        write_split(folder, jobs, {"dataset": "test"}, progress=False)
    assert (folder / "manifest.json").read_bytes() == manifest  # evidence kept
    assert a.read_bytes() == b.read_bytes()
    a.unlink()  # what the message says: regenerated, and recorded again
    write_split(folder, jobs, {"dataset": "test"}, progress=False)
    assert read_manifest(folder)["files"] == json.loads(manifest)["files"]


def test_a_touched_but_identical_file_is_verified_by_sha(tmp_path):
    folder, jobs = _split(tmp_path)
    path = folder / "scene_000001.npz"
    os.utime(path, ns=(1, 1))
    assert len(load_scene(path)) == 2  # stats differ, sha256 matches
    write_split(folder, jobs, {"dataset": "test"}, progress=False)
    assert read_manifest(folder)["file_stats"][path.name]["mtime_ns"] == 1  # stats refreshed


def _old_format(folder: Path) -> bytes:
    """Rewrite ``folder``'s manifest as written before ``file_stats`` existed."""
    man = read_manifest(folder)
    del man["file_stats"]
    (folder / "manifest.json").write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")
    return (folder / "manifest.json").read_bytes()


def test_an_old_manifest_still_loads_is_verified_and_upgraded(tmp_path):
    folder, jobs = _split(tmp_path)
    old = _old_format(folder)
    assert all(len(load_scene(folder / j.name)) == 2 for j in jobs)
    (folder / "scene_000001.npz").write_bytes((folder / "scene_000002.npz").read_bytes())
    with pytest.raises(DataFileError, match=r"does not match manifest\.json"):
        load_scene(folder / "scene_000001.npz")
    with pytest.raises(DataFileError, match=r"does not match manifest\.json"):
        write_split(folder, jobs, {"dataset": "test"}, progress=False)
    assert (folder / "manifest.json").read_bytes() == old
    (folder / "scene_000001.npz").unlink()
    write_split(folder, jobs, {"dataset": "test"}, progress=False)
    man = read_manifest(folder)
    assert set(man["file_stats"]) == {j.name for j in jobs}
    assert man["files"] == json.loads(old)["files"]


def _read_only(folder: Path, monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Make ``folder`` read-only (as root, where chmod does not stop writes, every cache write
    raises instead); returns the writes attempted."""
    attempts: list[str] = []

    def refuse(path, *a, **k):
        attempts.append(str(path))
        raise PermissionError(f"read-only: {path}")

    monkeypatch.setattr(cache, "atomic_write", refuse)
    monkeypatch.setattr(cache, "atomic_write_json", refuse)
    for p in (folder, *folder.iterdir()):
        p.chmod(0o555 if p.is_dir() else 0o444)
    return attempts


@pytest.mark.parametrize("old_format", [False, True])
def test_a_complete_read_only_cache_loads_without_writing(tmp_path, monkeypatch, old_format):
    folder, jobs = _split(tmp_path / "cache")
    manifest = _old_format(folder) if old_format else (folder / "manifest.json").read_bytes()
    attempts = _read_only(folder, monkeypatch)
    try:
        CALLS.clear()
        assert write_split(folder, jobs, {"dataset": "test"}, progress=False) == folder
        assert CALLS == [] and [len(load_scene(folder / j.name)) for j in jobs] == [2, 2]
        if not old_format or not os.access(folder, os.W_OK):
            assert attempts == []  # nothing to generate: no write at all
        assert (folder / "manifest.json").read_bytes() == manifest
        assert sorted(p.name for p in folder.iterdir()) == [
            "manifest.json",
            *(j.name for j in jobs),
        ]
    finally:
        for p in (folder, *folder.iterdir()):
            p.chmod(0o755 if p.is_dir() else 0o644)


def test_a_leftover_file_without_an_entry_is_adopted_only_when_it_checks(tmp_path):
    folder, jobs = _split(tmp_path)
    (folder / "manifest.json").unlink()  # as after a kill before the manifest was written
    write_split(folder, jobs, {"dataset": "test"}, progress=False)
    assert set(read_manifest(folder)["files"]) == {j.name for j in jobs}
    (folder / "manifest.json").unlink()
    bad = make_scene(1)
    bad[0].map = np.full_like(bad[0].map, 255)
    cache.save_scene(bad, folder / "scene_000001.npz")
    with pytest.raises(DataFileError, match=r"scene_000001.npz frame 0: field 'map' holds values"):
        write_split(folder, jobs, {"dataset": "test"}, progress=False)
    assert not (folder / "manifest.json").exists()
