"""ETH/UCY files and configs that would give silently wrong data are refused with one message:
off-lattice frame ids, absurd coordinates, duplicate rows, huge frame ranges, a dt that is not the
file's step, a negative history, empty splits."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from pedpnp.data.cache import DataFileError
from pedpnp.data.ucy.datamodule import UCYDataModule
from pedpnp.data.ucy.tracks import load_tracks, scene_t0s

SPEC = dict(x_min=-12.0, x_max=12.0, y_min=-12.0, y_max=12.0, resolution=0.5, num_sweeps=1)
SPEC.update(horizon=0.8, dt=0.4)
SIM = dict(sweep_dt=0.4, frames_per_scene=1, frame_stride=0.4, beams=8, azimuth_steps=90)
VOXEL = dict(z_min=0.0, z_max=1.2, z_res=0.4)


def rows(n: int = 30, step: int = 10, first: int = 0) -> list[str]:
    """Two pedestrians walking for ``n`` annotated steps."""
    out = []
    for f in range(n):
        for p in (1, 2):
            out.append(f"{first + step * f}\t{p}\t{0.1 * f:.2f}\t{float(p):.1f}")
    return out


def with_row(at: int, row: str) -> Callable[[], list[str]]:
    return lambda: [*rows()[:at], row, *rows()[at:]]


#: name -> (file lines, message fragment; ``{f}`` = the file's path)
BAD_FILES: dict[str, tuple[Callable[[], list[str]], str]] = {
    "off-lattice frame": (with_row(4, "25\t1\t0.2\t1.0"), "{f}:5: frame id 25 is not on the file's step 10"),
    "huge coordinate": (with_row(2, "10\t3\t1e15\t1.0"), "{f}:3: coordinate out of range"),
    "negative huge y": (with_row(0, "0\t3\t1.0\t-20000"), "{f}:1: coordinate out of range"),
    "nan coordinate": (with_row(2, "10\t3\tnan\t1.0"), "{f}:3: non-finite value"),
    "inf frame": (with_row(2, "inf\t3\t1.0\t1.0"), "{f}:3: non-finite value"),
    "duplicate row": (with_row(3, "10\t2\t5.0\t5.0"), "{f}:5: pedestrian 2 at frame 10 is already on line 4"),
    "frame id 1e9": (lambda: [*rows(), "1e9\t1\t0.0\t0.0"], "{f}:61: frame id 1e+09 makes the file span"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_a_bad_track_file_is_refused_naming_file_and_line(tmp_path: Path, case: str) -> None:
    make, fragment = BAD_FILES[case]
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(make()) + "\n")
    with pytest.raises(DataFileError) as err:
        load_tracks(path)
    msg = str(err.value)
    assert fragment.format(f=path) in msg and "\n" not in msg, msg
    with pytest.raises(DataFileError, match=r"bad\.txt"):  # the datamodule parses at construction
        _dm(tmp_path, files={"train": ["bad.txt"]})


def test_the_duplicate_names_both_lines(tmp_path: Path) -> None:
    path = tmp_path / "dup.txt"
    path.write_text("0 1 0 0\n10 1 1 0\n\n0 1 0.5 0\n")
    with pytest.raises(
        DataFileError, match=rf"{path}:4: pedestrian 1 at frame 0 is already on line 1"
    ):
        load_tracks(path)


def test_the_step_is_the_mode_of_each_pedestrians_gaps(tmp_path: Path) -> None:
    """A second pedestrian annotated between the first one's frames does not halve the step: its
    rows are off the file's lattice and refused; tracks with gaps keep step 10."""
    path = tmp_path / "gaps.txt"
    lines = rows(first=20)
    del lines[10:14]  # both pedestrians miss two annotations
    path.write_text("\n".join(lines) + "\n")
    tracks = load_tracks(path)
    assert tracks.step == 10 and tracks.dt == pytest.approx(0.4)
    assert tracks.pos.shape[:2] == (30, 2) and tracks.valid.sum() == 56


def _dm(root: Path, **kw: Any) -> UCYDataModule:
    args: dict[str, Any] = dict(
        spec=SPEC, voxel=VOXEL, sim=SIM, root=str(root), cache_dir=str(root / "cache"),
        files={"train": ["a.txt"], "val": ["a.txt"], "test": ["a.txt"]}, history_steps=2,
    )  # fmt: skip
    args.update(kw)
    return UCYDataModule(**args)


#: name -> (overrides, exception type, message fragment)
BAD_CONFIGS: dict[str, tuple[dict[str, Any], type[Exception], str]] = {
    "dt is not the file's step": (
        dict(spec={**SPEC, "dt": 0.5, "horizon": 5.0}), ValueError,
        "data.spec.dt=0.5 must equal the annotation step of",
    ),
    "horizon not a multiple of dt": (
        dict(spec={**SPEC, "horizon": 1.0}), ValueError, "must be a whole multiple of dt",
    ),
    "negative history": (dict(history_steps=-3), ValueError, "data.history_steps=-3: allowed"),
    "zero history": (dict(history_steps=0), ValueError, "data.history_steps=0: allowed"),
    "fractional history": (dict(history_steps=2.5), ValueError, "data.history_steps=2.5"),
    "no training files": (
        dict(files={"train": [], "test": ["a.txt"]}), ValueError, "data.files.train is empty",
    ),
    "no test files": (
        dict(files={"train": ["a.txt"], "test": []}), ValueError, "data.files.test is empty",
    ),
    "zero training scenes": (
        dict(splits={"train": [0, 0]}), ValueError, "data.splits.train=[0, 0]: count 0",
    ),
    "negative scene count": (
        dict(splits={"test": [0, -2]}), ValueError, "data.splits.test=[0, -2]",
    ),
    "files too short for a scene": (
        dict(files={"train": ["a.txt"], "test": ["short.txt"]}), DataFileError,
        "data.files.test=['short.txt'] yield no frame",
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_CONFIGS))
def test_a_bad_ucy_config_is_refused_at_construction(tmp_path: Path, case: str) -> None:
    (tmp_path / "a.txt").write_text("\n".join(rows()) + "\n")
    (tmp_path / "short.txt").write_text("\n".join(rows(n=3)) + "\n")
    overrides, exc, fragment = BAD_CONFIGS[case]
    with pytest.raises(exc) as err:
        _dm(tmp_path, **overrides)
    assert fragment in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_a_good_config_builds_and_an_empty_val_split_is_refused_when_loaded(tmp_path: Path) -> None:
    (tmp_path / "a.txt").write_text("\n".join(rows()) + "\n")
    dm = _dm(tmp_path, splits={"val": [0, 0]})
    tracks = load_tracks(tmp_path / "a.txt")
    assert len(scene_t0s(tracks.pos.shape[0], dm.sim_cfg, 0.4, 2)) > 0
    with pytest.raises(
        DataFileError, match=r"the val split has no frames \(check data\.files\.val"
    ):
        dm.load("val")


def test_scene_t0s_refuses_a_negative_history() -> None:
    from pedpnp.data.simtown import SimConfig

    with pytest.raises(ValueError, match=r"data\.history_steps=-3"):
        scene_t0s(100, SimConfig(**SPEC, **SIM), 0.4, -3)
