"""The on-disk scene cache shared by every dataset: one deterministic ``.npz`` per scene and a
``manifest.json`` per split.

A scene file holds the frames of one scene (:class:`~pedpnp.data.types.RawFrame` s, concatenated
with offset arrays); zip timestamps are fixed, so equal frames give equal bytes. Point coordinates
are snapped to :data:`POINT_QUANTUM` by the datasets (:func:`quantise_points`) so that the file can
store them exactly as int16. :func:`write_split` is the one "cache a split" loop: keep existing
files (resume after a kill), build the missing ones (in worker processes if asked), then write the
manifest with counts and every file's sha256.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pedpnp.core.io import atomic_write, atomic_write_json, file_sha256
from pedpnp.data.types import RawFrame

FILE_FORMAT = 2
#: Point coordinates are snapped to this grid (m), far below the range noise, so that the cache can
#: store them exactly as int16 (``|coordinate| < 163 m``; beyond that, as float32).
POINT_QUANTUM = 0.005
ARRAYS = (
    "points",
    "points_sweep",
    "points_offsets",
    "map",
    "gt_boxes",
    "gt_future",
    "gt_future_valid",
    "gt_num_points",
    "actor_offsets",
    "behaviour",
    "track_id",
    "occluders",
    "occluder_offsets",
)
_READ_ERRORS = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error)


class DataFileError(ValueError):
    """A data file that cannot be used: truncated, corrupt, the wrong format, a malformed row.
    The message names the file (and the row) and says what to do; nothing is overwritten."""


def dequantise(q: np.ndarray) -> np.ndarray:
    """Quantised coordinates (integers, any dtype) to float32 metres; the one formula used both
    when building frames and when loading, so a cached scene round-trips bit for bit."""
    return (q.astype(np.float64) * POINT_QUANTUM).astype(np.float32)


def quantise(xyz: np.ndarray) -> np.ndarray:
    """Metric coordinates snapped to :data:`POINT_QUANTUM`, as float32 (the division runs in
    ``xyz``'s own dtype)."""
    return dequantise(np.round(xyz / POINT_QUANTUM))


def quantise_points(points: np.ndarray) -> np.ndarray:
    """Points ``(P, >=3)`` as float32 with x, y, z snapped to :data:`POINT_QUANTUM` (other columns
    kept)."""
    out = points.astype(np.float32)
    out[:, :3] = quantise(points[:, :3].astype(np.float64))
    return out


def _pack_points(points: np.ndarray) -> np.ndarray:
    """``(P, 3)`` int16 multiples of :data:`POINT_QUANTUM` when exact, else float32 x, y, z."""
    q = np.round(points[:, :3].astype(np.float64) / POINT_QUANTUM)
    if q.size and (np.abs(q).max() > 32767 or not np.array_equal(dequantise(q), points[:, :3])):
        return np.ascontiguousarray(points[:, :3], np.float32)
    return q.astype(np.int16)


def _pack(frames: list[RawFrame]) -> dict[str, np.ndarray]:
    def offsets(sizes: list[int]) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    return {
        "format": np.array(FILE_FORMAT, np.int64),
        "meta": np.array(json.dumps([f.meta for f in frames], sort_keys=True)),
        "points": _pack_points(np.concatenate([f.points for f in frames], 0)),
        "points_sweep": np.concatenate([f.points[:, 3] for f in frames]).astype(np.uint8),
        "points_offsets": offsets([f.points.shape[0] for f in frames]),
        "map": np.stack([f.map for f in frames], 0),
        "gt_boxes": np.concatenate([f.gt_boxes for f in frames], 0),
        "gt_future": np.concatenate([f.gt_future for f in frames], 0),
        "gt_future_valid": np.concatenate([f.gt_future_valid for f in frames], 0),
        "gt_num_points": np.concatenate([f.gt_num_points for f in frames], 0),
        "actor_offsets": offsets([f.gt_boxes.shape[0] for f in frames]),
        "behaviour": np.concatenate([f.extras["behaviour"] for f in frames]).astype(np.uint8),
        "track_id": np.concatenate([f.extras["track_id"] for f in frames]).astype(np.int32),
        "occluders": np.concatenate([f.extras["occluders"] for f in frames], 0).astype(np.float32),
        "occluder_offsets": offsets([f.extras["occluders"].shape[0] for f in frames]),
    }


def save_scene(frames: list[RawFrame], path: str | os.PathLike[str]) -> None:
    """Write ``frames`` to ``path`` atomically as a byte-reproducible compressed ``.npz``.

    The archive is written to a hidden temporary file in the same folder (which no
    ``scene_*.npz`` glob matches) and renamed into place; zip timestamps are fixed.
    """

    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key, arr in _pack(frames).items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, arr, allow_pickle=False)

    atomic_write(path, write)


def _unreadable(path: Path, e: BaseException) -> str:
    return f"{path}: not a readable SimTown scene file ({type(e).__name__}: {e})"


def load_scene(path: str | os.PathLike[str]) -> list[RawFrame]:
    """Read a scene file written by :func:`save_scene`; :class:`DataFileError` naming the file if
    it is truncated, corrupt or not a scene file (the file is left in place for inspection)."""
    try:
        return _load_scene(Path(path))
    except DataFileError:
        raise
    except ValueError as e:
        raise DataFileError(
            f"{e}; kept for inspection: delete {path} to have it regenerated"
        ) from e


def _load_scene(path: Path) -> list[RawFrame]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("format", "meta", *ARRAYS) if k not in z.files]
            if missing:
                raise ValueError(f"missing arrays {missing}")
            d = {k: z[k] for k in ("format", "meta", *ARRAYS)}
    except _READ_ERRORS as e:
        raise ValueError(_unreadable(path, e)) from e
    fmt = d["format"]
    if fmt.shape != () or int(fmt) != FILE_FORMAT:
        raise ValueError(f"{path}: file format {fmt.tolist()}, expected {FILE_FORMAT}")
    try:
        metas = json.loads(str(d["meta"][()]))
        if not isinstance(metas, list):
            raise ValueError("meta is not a list of frame dicts")
    except (json.JSONDecodeError, ValueError, IndexError) as e:
        raise ValueError(f"{path}: meta is not valid JSON ({e})") from e
    po, ao = d["points_offsets"], d["actor_offsets"]
    nf = len(metas)
    checks = [
        (po.shape == (nf + 1,) and ao.shape == (nf + 1,), "offsets do not match the frame count"),
        (d["map"].ndim == 4 and d["map"].shape[0] == nf, "map is not (F, M, H, W)"),
        (bool(np.all(np.diff(po) >= 0)) and bool(np.all(np.diff(ao) >= 0)), "offsets decrease"),
        (d["points"].ndim == 2 and d["points"].shape[1] == 3, "points are not (P, 3)"),
        (d["points_sweep"].shape == d["points"].shape[:1], "points_sweep does not match points"),
        (po[-1] == d["points"].shape[0] if nf else True, "points_offsets do not cover points"),
        (ao[-1] == d["gt_boxes"].shape[0] if nf else True, "actor_offsets do not cover actors"),
        (d["behaviour"].shape == d["gt_num_points"].shape, "behaviour does not match actors"),
        (d["track_id"].shape == d["gt_num_points"].shape, "track_id does not match actors"),
        (d["occluder_offsets"].shape == (nf + 1,), "occluder_offsets do not match frames"),
    ]
    for ok, what in checks:
        if not ok:
            raise ValueError(f"{path}: {what}")
    xyz = d["points"]
    xyz = dequantise(xyz) if xyz.dtype == np.int16 else xyz.astype(np.float32)
    points = np.concatenate([xyz, d["points_sweep"][:, None].astype(np.float32)], 1)
    oo = d["occluder_offsets"]
    frames = []
    for i in range(nf):
        a, b = int(ao[i]), int(ao[i + 1])
        frame = RawFrame(
            points=points[po[i] : po[i + 1]],
            map=d["map"][i],
            gt_boxes=d["gt_boxes"][a:b],
            gt_future=d["gt_future"][a:b],
            gt_future_valid=d["gt_future_valid"][a:b],
            gt_num_points=d["gt_num_points"][a:b],
            meta=metas[i],
            extras={
                "behaviour": d["behaviour"][a:b],
                "track_id": d["track_id"][a:b],
                "occluders": d["occluders"][oo[i] : oo[i + 1]],
            },
        )
        frame.validate(f"{path} frame {i}")
        frames.append(frame)
    return frames


def scene_counts(path: str | os.PathLike[str]) -> tuple[int, int]:
    """``(frames, pedestrians)`` of a scene file, from its offsets only; :class:`DataFileError`
    naming the file when it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            ao = z["actor_offsets"]
    except _READ_ERRORS as e:
        raise DataFileError(
            f"{_unreadable(Path(path), e)}; kept for inspection: delete it to have it regenerated"
        ) from e
    return len(ao) - 1, int(ao[-1])


# ----------------------------------------------------------------------------- splits


@dataclass(frozen=True)
class SceneJob:
    """One scene file of a split: ``build(*args)`` gives its frames.

    With worker processes ``build`` must be a module-level function and ``args`` picklable. When
    one of ``copy_from`` exists (the same scene cached for another split), it is copied instead.
    """

    name: str
    build: Callable[..., list[RawFrame]]
    args: tuple[Any, ...] = ()
    copy_from: tuple[Path, ...] = field(default=())


def _run_job(job: tuple[SceneJob, Path]) -> str:
    scene, path = job
    twin = next((p for p in scene.copy_from if Path(p).is_file()), None)
    if twin is not None:
        atomic_write(path, lambda tmp: shutil.copyfile(twin, tmp))
    else:
        save_scene(scene.build(*scene.args), path)
    return scene.name


def write_split(
    folder: str | os.PathLike[str],
    jobs: Sequence[SceneJob],
    header: dict[str, Any],
    workers: int = 1,
    progress: bool = True,
    desc: str = "scenes",
) -> Path:
    """Cache the scenes ``jobs`` into ``folder`` and write ``folder/manifest.json``.

    Existing scene files are kept (resume after a kill); the missing ones are built in this
    process, or with ``workers > 1`` in a spawn-context process pool. The manifest is ``header``
    plus ``scene_count``, ``frame_count``, ``pedestrian_count`` and ``files`` (each file's
    sha256), written atomically. A file that cannot be read raises :class:`DataFileError` naming
    it (it is left in place). Returns ``folder``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"write_split: the scenes of {folder} contain duplicates")
    todo = [(j, folder / j.name) for j in jobs if not (folder / j.name).exists()]
    bar = tqdm(
        total=len(jobs),
        initial=len(jobs) - len(todo),
        desc=desc,
        unit="scene",
        disable=not progress,
    )
    with bar:
        if workers > 1 and len(todo) > 1:
            with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
                for _ in pool.imap_unordered(_run_job, todo):
                    bar.update(1)
        else:
            for job in todo:
                _run_job(job)
                bar.update(1)
    files, frames, peds = {}, 0, 0
    for name in names:
        f, p = scene_counts(folder / name)
        frames, peds = frames + f, peds + p
        files[name] = file_sha256(folder / name)
    manifest = {
        **header,
        "scene_count": len(names),
        "frame_count": frames,
        "pedestrian_count": peds,
        "files": files,
    }
    atomic_write_json(folder / "manifest.json", manifest)
    return folder


def read_manifest(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """``folder/manifest.json`` as a dict; :class:`DataFileError` naming it when unreadable."""
    path = Path(folder) / "manifest.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise DataFileError(f"{path}: not a readable manifest ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict):
        raise DataFileError(f"{path}: not a manifest (a JSON object expected)")
    return data
