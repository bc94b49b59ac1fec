"""nuScenes tables: the devkit's official scene splits."""

from __future__ import annotations

import pytest

from pedpnp.data.nuscenes.tables import DEVKIT_SPLITS, split_scene_names


def test_devkit_splits_are_the_official_lists():
    s = DEVKIT_SPLITS
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (700, 150, 150)
    assert len(set(s["train"]) | set(s["val"]) | set(s["test"])) == 1000  # the devkit's assert
    assert s["mini_train"] == [
        "scene-0061", "scene-0553", "scene-0655", "scene-0757",
        "scene-0796", "scene-1077", "scene-1094", "scene-1100",
    ]  # fmt: skip
    assert s["mini_val"] == ["scene-0103", "scene-0916"]
    assert s["train"][:3] == ["scene-0001", "scene-0002", "scene-0004"]
    assert s["val"][-1] == "scene-1073" and s["train"][-1] == "scene-1110"
    assert split_scene_names("train", "v1.0-mini") == s["mini_train"]
    assert split_scene_names("val", "v1.0-trainval") == s["val"]
    assert split_scene_names(["scene-0103"], "v1.0-mini") == ["scene-0103"]
    with pytest.raises(ValueError, match="unknown nuScenes split 'tran'"):
        split_scene_names("tran", "v1.0-trainval")
