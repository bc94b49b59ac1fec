"""The on-disk scene cache shared by every dataset: one deterministic ``.npz`` per scene and a
``manifest.json`` per split.

A scene file holds the frames of one scene (:class:`~pedpnp.data.types.RawFrame` s, concatenated
with offset arrays); zip timestamps are fixed, so equal frames give equal bytes. Point coordinates
are snapped to :data:`POINT_QUANTUM` by the datasets (:func:`quantise_points`) so that the file can
store them exactly as int16. :func:`write_split` is the one "cache a split" loop: keep existing
files (resume after a kill), build the missing ones (in worker processes if asked), then write the
manifest with counts, every file's sha256 (``files``) and its size and mtime (``file_stats``).

Integrity: a file listed in its folder's manifest is trusted when its size and mtime match
``file_stats``; otherwise (or with an older manifest that has no ``file_stats``) its sha256 is
recomputed and a mismatch is refused with :class:`DataFileError`, both by :func:`load_scene` and by
:func:`write_split`, which never records a checksum for a file it did not build itself. Loaded
scenes are checked against the grid, map channels and horizon the manifest records
(:class:`SceneShape`). A complete cache needs no write, so a read-only one works.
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

from pedpnp.core.geometry import BEVGrid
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
#: Arrays a scene file may lack (written by later versions; an older file loads them as None).
OPTIONAL_ARRAYS = ("gt_velocity",)
_READ_ERRORS = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error)


class DataFileError(ValueError):
    """A data file that cannot be used: truncated, corrupt, the wrong format, a malformed row.
    The message names the file (and the row) and says what to do; nothing is overwritten."""


@dataclass(frozen=True)
class SceneShape:
    """What every frame of a cached split must look like (None: not checked): ``map (M, H, W)``
    with ``M = map_channels``, ``(H, W) = grid_shape``, and ``T = num_future`` label steps."""

    map_channels: int | None = None
    grid_shape: tuple[int, int] | None = None
    num_future: int | None = None


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def expected_shape(header: dict[str, Any]) -> SceneShape:
    """The :class:`SceneShape` a manifest (or a split header) describes: ``map_channels``, the
    grid (``grid = [x_min, x_max, y_min, y_max, resolution]`` or those keys of ``config``) and
    ``horizon / dt`` (top level or in ``config``); a part that is missing or malformed is None."""
    cfg = header.get("config")
    cfg = cfg if isinstance(cfg, dict) else {}
    channels = header.get("map_channels")
    m = len(channels) if isinstance(channels, list) else None
    keys = ("x_min", "x_max", "y_min", "y_max", "resolution")
    g = header.get("grid")
    values = list(g) if isinstance(g, list) and len(g) == 5 else [cfg.get(k) for k in keys]
    nums = [_number(v) for v in values]
    grid_shape = None
    if all(v is not None for v in nums):
        try:
            grid_shape = BEVGrid(*nums).shape  # type: ignore[arg-type]
        except (ValueError, ZeroDivisionError):
            grid_shape = None
    horizon = _number(header.get("horizon", cfg.get("horizon")))
    dt = _number(header.get("dt", cfg.get("dt")))
    t = round(horizon / dt) if horizon is not None and dt is not None and dt > 0 else None
    return SceneShape(m, None if grid_shape is None else tuple(grid_shape), t)  # type: ignore[arg-type]


def check_frames(frames: Sequence[RawFrame], source: str, expect: SceneShape | None = None) -> None:
    """Raise ``ValueError`` naming ``source``, the frame and the field unless every frame has the
    cache's dtypes (float boxes/futures, bool validity, integer point counts, a uint8 or bool map
    of 0/1) and, where ``expect`` says, its map shape and horizon."""
    expect = expect or SceneShape()
    for i, f in enumerate(frames):
        where = f"{source} frame {i}: field"
        kinds = (("gt_boxes", "f"), ("gt_future", "f"), ("gt_future_valid", "b"))
        for name, kind in (*kinds, ("gt_num_points", "iu")):
            dtype = getattr(f, name).dtype
            if dtype.kind not in kind:
                raise ValueError(f"{where} {name!r} has dtype {dtype}, not {_KIND[kind]}")
        m = f.map
        if m.dtype not in (np.uint8, np.bool_):
            raise ValueError(f"{where} 'map' has dtype {m.dtype}, expected uint8 (0/1)")
        if m.dtype == np.uint8 and m.size and int(m.max()) > 1:
            raise ValueError(f"{where} 'map' holds values up to {int(m.max())}, expected 0/1")
        want = (
            expect.map_channels if expect.map_channels is not None else m.shape[0],
            *(expect.grid_shape if expect.grid_shape is not None else m.shape[1:]),
        )
        if m.shape != tuple(want):
            raise ValueError(f"{where} 'map' has shape {m.shape}, expected {tuple(want)}")
        t = f.gt_future.shape[1]
        if expect.num_future is not None and t != expect.num_future:
            raise ValueError(f"{where} 'gt_future' has {t} steps, expected T = {expect.num_future}")


_KIND = {"f": "floating", "b": "bool", "iu": "integer"}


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

    packed = {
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
    if any(f.gt_velocity is not None for f in frames):  # optional: NaN rows where a frame has none
        packed["gt_velocity"] = np.concatenate(
            [
                np.full((f.gt_boxes.shape[0], 2), np.nan, np.float32)
                if f.gt_velocity is None
                else f.gt_velocity.astype(np.float32).reshape(-1, 2)
                for f in frames
            ],
            0,
        )
    return packed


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


def load_scene(
    path: str | os.PathLike[str], expect: SceneShape | None = None, verify: bool = True
) -> list[RawFrame]:
    """Read a scene file written by :func:`save_scene`; :class:`DataFileError` naming the file if
    it is truncated, corrupt, not a scene file, or (``verify``) does not match its folder's
    ``manifest.json`` (sha256; the map shape and horizon it records, unless ``expect`` is given).
    The file is left in place for inspection."""
    path = Path(path)
    try:
        frames = _load_scene(path)
        manifest = _folder_manifest(path.parent) if verify else None
        if manifest is not None:
            files, stats = manifest.get("files"), manifest.get("file_stats")
            if isinstance(files, dict) and isinstance(files.get(path.name), str):
                stat = stats.get(path.name) if isinstance(stats, dict) else None
                verify_file(path, files[path.name], stat)
            if expect is None:
                expect = expected_shape(manifest)
        check_frames(frames, str(path), expect)
    except DataFileError:
        raise
    except ValueError as e:
        raise DataFileError(
            f"{e}; kept for inspection: delete {path} to have it regenerated"
        ) from e
    return frames


#: ``(path, size, mtime_ns) -> sha256`` of the files this process has hashed.
_HASHED: dict[tuple[str, int, int], str] = {}
#: ``folder -> (manifest stat, manifest)`` of the manifests :func:`load_scene` has read.
_MANIFESTS: dict[str, tuple[tuple[int, int, int], dict[str, Any]]] = {}


def _stat_key(st: os.stat_result) -> tuple[int, int]:
    return int(st.st_size), int(st.st_mtime_ns)


def _file_stat(path: Path) -> dict[str, int]:
    size, mtime = _stat_key(path.stat())
    return {"size": size, "mtime_ns": mtime}


def _sha(path: Path) -> str:
    """``file_sha256`` of ``path``, hashed once per (size, mtime) in this process."""
    key = (str(path.resolve()), *_stat_key(path.stat()))
    if key not in _HASHED:
        _HASHED[key] = file_sha256(path)
    return _HASHED[key]


def verify_file(path: Path, sha256: str, stat: Any = None) -> str:
    """Check ``path`` against its manifest entry: trusted when ``stat`` (``{"size", "mtime_ns"}``)
    matches the file, else its sha256 must equal ``sha256`` (:class:`DataFileError` naming the
    file otherwise). Returns ``sha256``."""
    if isinstance(stat, dict) and _stat_key(path.stat()) == (
        stat.get("size"),
        stat.get("mtime_ns"),
    ):
        return sha256
    got = _sha(path)
    if got != sha256:
        raise DataFileError(
            f"{path}: sha256 {got} does not match manifest.json ({sha256}); delete it to regenerate"
        )
    return sha256


def _folder_manifest(folder: Path) -> dict[str, Any] | None:
    """``folder/manifest.json`` (None when there is none), re-read only when it changed."""
    path = folder / "manifest.json"
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    key, stamp = str(folder.resolve()), (int(st.st_ino), *_stat_key(st))
    cached = _MANIFESTS.get(key)
    if cached is None or cached[0] != stamp:
        cached = (stamp, read_manifest(folder))  # type: ignore[assignment]
        _MANIFESTS[key] = cached  # type: ignore[assignment]
    return cached[1]  # type: ignore[index]


def _load_scene(path: Path) -> list[RawFrame]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("format", "meta", *ARRAYS) if k not in z.files]
            if missing:
                raise ValueError(f"missing arrays {missing}")
            d = {k: z[k] for k in ("format", "meta", *ARRAYS)}
            opt = {k: z[k] for k in OPTIONAL_ARRAYS if k in z.files}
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
        (
            "gt_velocity" not in opt or opt["gt_velocity"].shape == (d["gt_boxes"].shape[0], 2),
            "gt_velocity is not (N, 2)",
        ),
    ]
    for ok, what in checks:
        if not ok:
            raise ValueError(f"{path}: {what}")
    xyz = d["points"]
    xyz = dequantise(xyz) if xyz.dtype == np.int16 else xyz.astype(np.float32)
    points = np.concatenate([xyz, d["points_sweep"][:, None].astype(np.float32)], 1)
    oo = d["occluder_offsets"]
    velocity = opt.get("gt_velocity")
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
            gt_velocity=None if velocity is None else velocity[a:b],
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


def _run_job(job: tuple[SceneJob, Path, SceneShape]) -> str:
    scene, path, expect = job
    twin = next((p for p in scene.copy_from if Path(p).is_file()), None)
    if twin is not None:
        load_scene(twin, expect)  # checked against its own manifest before it is copied
        atomic_write(path, lambda tmp: shutil.copyfile(twin, tmp))
    else:
        frames = scene.build(*scene.args)
        try:
            check_frames(frames, f"{path} (built, not written)", expect)
        except ValueError as e:
            raise DataFileError(str(e)) from e
        save_scene(frames, path)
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
    process, or with ``workers > 1`` in a spawn-context process pool, and checked against the
    :class:`SceneShape` of ``header`` before they are written. The manifest is ``header`` plus
    ``scene_count``, ``frame_count``, ``pedestrian_count``, ``files`` (each file's sha256) and
    ``file_stats`` (each file's ``size`` and ``mtime_ns``), written atomically and only when it
    changes: a complete cache is not written to. A kept file listed in the old manifest must match
    its sha256 (:func:`verify_file`); an unlisted one (a resumed run) is adopted only once it loads
    and checks. A file that cannot be read or does not match raises :class:`DataFileError` naming
    it, with the file and the manifest left as they were. Returns ``folder``.
    """
    folder = Path(folder)
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"write_split: the scenes of {folder} contain duplicates")
    old = read_manifest(folder) if (folder / "manifest.json").exists() else None
    old_files = old.get("files") if old is not None else None
    old_files = old_files if isinstance(old_files, dict) else {}
    old_stats = old.get("file_stats") if old is not None else None
    old_stats = old_stats if isinstance(old_stats, dict) else {}
    expect = expected_shape(header)
    todo = [(j, folder / j.name, expect) for j in jobs if not (folder / j.name).exists()]
    if todo:
        folder.mkdir(parents=True, exist_ok=True)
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
    built = {j.name for j, _, _ in todo}
    files, stats, frames, peds = {}, {}, 0, 0
    for name in names:
        path = folder / name
        f, p = scene_counts(path)
        frames, peds = frames + f, peds + p
        entry = old_files.get(name)
        if name in built:
            files[name] = file_sha256(path)
        elif isinstance(entry, str):
            files[name] = verify_file(path, entry, old_stats.get(name))
        else:  # left by a killed run before its manifest: adopted once it loads and checks
            load_scene(path, expect, verify=False)
            files[name] = file_sha256(path)
        stats[name] = _file_stat(path)
    manifest = {
        **header,
        "scene_count": len(names),
        "frame_count": frames,
        "pedestrian_count": peds,
        "files": files,
        "file_stats": stats,
    }
    if json.loads(json.dumps(manifest)) == old:
        return folder  # complete and unchanged: nothing is written (a read-only cache works)
    # Only the header or the stats of verified files differ (an older manifest, a copied cache):
    # a read-only cache is left as it is, and load_scene verifies its files by sha256 instead.
    upgrade = not built and old is not None and old.get("files") == files
    if upgrade and not os.access(folder, os.W_OK):
        return folder
    try:
        atomic_write_json(folder / "manifest.json", manifest)
    except OSError:
        if not upgrade:
            raise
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
