"""The shared scene cache: quantisation round trip, and the one split writer (resume, copies,
manifest with sha256)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pedpnp.core.io import file_sha256
from pedpnp.data.cache import (
    POINT_QUANTUM,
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
    assert CALLS == [1, 2, 1] and read_manifest(folder) == man

    twin = [SceneJob(j.name, make_scene, j.args, copy_from=(folder / j.name,)) for j in jobs]
    other = write_split(tmp_path / "b", twin, {"dataset": "test"}, progress=False)
    assert CALLS == [1, 2, 1]  # copied, not built
    assert json.loads((other / "manifest.json").read_text())["files"] == man["files"]


def test_duplicate_scene_names_are_refused(tmp_path):
    job = SceneJob("scene_000001.npz", make_scene, (1,))
    with pytest.raises(ValueError, match="duplicates"):
        write_split(tmp_path, [job, job], {}, progress=False)
