"""Every bad input of the adversarial review (``reliability-2026-12-15``, 131 attempts) against
the failure contract of docs/reliability.md ("Bad inputs, measured"): a config error exits 2 with
one stderr line naming key, value and what is allowed; a bad data file exits 4 naming the file
(and the line or record); NaN/Inf exits 3 naming the last good checkpoint.

``CASES`` is the whole table, one row per attempt id. A row either runs here (``entry``: the CLI's
own in-process entry point with a patched ``sys.argv``, or a subprocess for a few where the exit
path itself is the point), or says where it is tested (``elsewhere``), that it is accepted input
(``exit=None``: run here, it must finish and write ``metrics.json``), why it is not re-run here
(``not_rerun``), or that it still does not meet the contract (``still_open``: listed in the doc).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from tests.helpers.paths import UCY

PLACEHOLDER = "{tmp}"


@dataclass(frozen=True)
class Case:
    """One attempt: how to run it and what the contract says it gives."""

    id: str
    entry: str  # train, simulate, evaluate, import, tables, or proc:<module> (a subprocess);
    # or elsewhere / not_rerun / still_open (not run here)
    args: tuple[str, ...] = ()
    exit: int | None = None  # None: accepted, the command finishes (exit 0, metrics.json)
    fragments: tuple[str, ...] = ()
    one_line: bool = True  # stderr holds exactly the one error line
    setup: Callable[[Path], None] | None = None
    where: str = ""  # elsewhere: the test; accepted / not_rerun / still_open: why
    env: dict[str, str | None] = field(default_factory=dict)
    after: Callable[[Path], None] | None = None  # more checks of the outcome


# -- setups ------------------------------------------------------------------------------------

UCY_FILES = ("crowds_zara01.txt", "crowds_zara02.txt", "crowds_zara03.txt")
UCY_ARGS = (
    "data=ucy",
    "data.root={tmp}/ucy",
    "data.files.train=[a.txt]",
    "data.files.val=[b.txt]",
    "data.files.test=[c.txt]",
)


def _ucy(change: Callable[[dict[str, list[str]]], None] | None = None) -> Callable[[Path], None]:
    """The review's ``adv/ucy_ok`` (first 1500 rows of zara01, 02, 03 as a, b, c.txt), with
    ``change`` applied to the lines of ``{"a": [...], "b": [...], "c": [...]}``."""

    def setup(tmp: Path) -> None:
        root = tmp / "ucy"
        root.mkdir()
        lines = {
            name: (UCY / src).read_text().splitlines()[:1500]
            for name, src in zip("abc", UCY_FILES, strict=True)
        }
        if change is not None:
            change(lines)
        for name, rows in lines.items():
            (root / f"{name}.txt").write_text("\n".join(rows) + ("\n" if rows else ""))

    return setup


def _set(file: str, line: int, row: str) -> Callable[[dict[str, list[str]]], None]:
    def change(lines: dict[str, list[str]]) -> None:
        lines[file][line - 1] = row

    return change


def _append(file: str, row: str) -> Callable[[dict[str, list[str]]], None]:
    def change(lines: dict[str, list[str]]) -> None:
        lines[file].append(row)

    return change


def _ucy_bytes(tmp: Path) -> None:
    _ucy()(tmp)
    (tmp / "ucy" / "a.txt").write_bytes(bytes(range(256)) * 8)


def _ucy_empty_file(tmp: Path) -> None:
    _ucy()(tmp)
    (tmp / "ucy" / "a.txt").write_text("")


def _ucy_csv(tmp: Path) -> None:
    _ucy()(tmp)
    path = tmp / "ucy" / "a.txt"
    path.write_text(path.read_text().replace("\t", ","))


def _ucy_header(tmp: Path) -> None:
    _ucy()(tmp)
    a = tmp / "ucy" / "a.txt"
    a.write_bytes(a.read_bytes().replace(b"\n", b"\r\n"))  # CRLF is fine
    b = tmp / "ucy" / "b.txt"
    b.write_text("frame\tped\tx\ty\n" + b.read_text())


def _empty_dir(name: str) -> Callable[[Path], None]:
    return lambda tmp: (tmp / name).mkdir()


def _simtown_cache(tmp: Path) -> Path:
    """The smoke SimTown cache under ``tmp/cache`` (``pedpnp.simulate``, in process); returns
    the config's cache folder (holding ``train/``, ``val/``, ``test/``)."""
    import pedpnp.cli.simulate as simulate

    argv = sys.argv
    sys.argv = ["simulate", "scale=smoke", f"hydra.run.dir={tmp}/sim"]
    try:
        simulate.main()
    finally:
        sys.argv = argv
    (folder,) = (tmp / "cache" / "simtown").iterdir()
    return folder


def _damage(split: str, how: Callable[[Path], None], seed: int) -> Callable[[Path], None]:
    def setup(tmp: Path) -> None:
        how(_simtown_cache(tmp) / split / f"scene_{seed:06d}.npz")

    return setup


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _random_bytes(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))


def _zero_length(path: Path) -> None:
    path.write_bytes(b"")


def _rewrite(path: Path, **change: Callable[[np.ndarray], np.ndarray]) -> None:
    with np.load(path, allow_pickle=False) as npz:
        fields = {k: npz[k] for k in npz.files}
    for name, fn in change.items():
        fields[name] = fn(fields[name])
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **fields)


def _nan_boxes(path: Path) -> None:
    key = next(k for k in np.load(path).files if "gt_boxes" in k)
    _rewrite(path, **{key: lambda a: np.full_like(a, np.nan) if a.size else a})


def _map_key(path: Path) -> str:
    return next(k for k in np.load(path).files if k.endswith("map"))


def _small_map(path: Path) -> None:
    _rewrite(path, **{_map_key(path): lambda a: a[..., ::2, ::2].copy()})


def _float_map(path: Path) -> None:
    _rewrite(path, **{_map_key(path): lambda a: a.astype(np.float32) * 255})


def _swapped(tmp: Path) -> None:
    train = _simtown_cache(tmp) / "train"
    shutil.copyfile(train / "scene_000001.npz", train / "scene_000000.npz")


def _file_for_val(tmp: Path) -> None:
    val = _simtown_cache(tmp) / "val"
    shutil.rmtree(val)
    val.write_text("not a folder")


def _dir_for_scene(tmp: Path) -> None:
    scene = _simtown_cache(tmp) / "test" / "scene_200000.npz"
    scene.unlink()
    scene.mkdir()


def _not_a_checkpoint(tmp: Path) -> None:
    (tmp / "config.yaml").write_text("seed: 0\nmodel: fcn\n")


def _truncated_checkpoint(tmp: Path) -> None:
    import torch

    torch.save({"state_dict": {"w": torch.zeros(1000)}}, tmp / "full.ckpt")
    data = (tmp / "full.ckpt").read_bytes()
    (tmp / "trunc.ckpt").write_bytes(data[: len(data) // 2])


def _unsafe_checkpoint(tmp: Path) -> None:
    from tests.unit.core.test_checkpoint_file import malicious

    malicious(tmp)  # {tmp}/evil.ckpt, whose pickle would create {tmp}/ran


def _nothing_ran(tmp: Path) -> None:
    assert not (tmp / "ran").exists()


def _no_secret(tmp: Path) -> None:
    """The password is in no file pedpnp wrote under ``tmp`` (Hydra's own ``.hydra/`` of an
    evaluate run holds its command line, as any Hydra app's does)."""
    for path in tmp.rglob("*"):
        if (
            path.is_file()
            and ".hydra" not in path.parts
            and path.suffix in (".yaml", ".json", ".log", ".jsonl")
        ):
            assert "s3cret" not in path.read_text(errors="replace"), path


def _flipped_checkpoint(tmp: Path) -> None:
    import torch
    from tests.unit.core.test_checkpoint_file import flip_byte_in_tensor_data

    from pedpnp.core.checkpoint_file import save_checkpoint

    save_checkpoint({"state_dict": {"w": torch.randn(1000)}}, tmp / "flip.ckpt")
    flip_byte_in_tensor_data(tmp / "flip.ckpt")


def _foreign_checkpoints(tmp: Path) -> None:
    """Another Lightning model's checkpoint (its own hyper-parameters) and a pedpnp checkpoint
    of before hyper-parameters were saved, with no config.yaml beside it."""
    import torch

    weights = {"state_dict": {"w": torch.zeros(4)}, "global_step": 3}
    torch.save({**weights, "hyper_parameters": {"lr": 0.1}}, tmp / "foreign.ckpt")
    torch.save(weights, tmp / "legacy.ckpt")


def _empty_run_folder(tmp: Path) -> None:
    (tmp / "run").mkdir()


def _a_file(tmp: Path) -> None:
    (tmp / "afile").write_text("x")


GARBAGE_DB = b"this is not a SQLite database " * 200


def _corrupt_store(tmp: Path) -> None:
    (tmp / "mlflow.db").write_bytes(GARBAGE_DB)


def _store_untouched_run_offline(tmp: Path) -> None:
    assert (tmp / "mlflow.db").read_bytes() == GARBAGE_DB
    assert (tmp / "run_m03" / "mlflow_offline.jsonl").is_file()


def _finished_in_mlflow(tmp: Path) -> None:
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert [r.info.status for r in runs] == ["FINISHED"]


#: Folders made immutable by a setup; the ``isolated`` fixture clears the flag afterwards.
IMMUTABLE: list[Path] = []


def _immutable(name: str) -> Callable[[Path], None]:
    """A setup: ``<tmp>/<name>`` made immutable (``chattr +i``: not even root may write in it);
    skipped where ``chattr`` is missing or the file system has no such flag."""

    def setup(tmp: Path) -> None:
        folder = tmp / name
        folder.mkdir()
        chattr = shutil.which("chattr")
        if chattr is None:
            pytest.skip("needs chattr (e2fsprogs) to make a folder immutable")
        done = subprocess.run([chattr, "+i", str(folder)], capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"chattr +i is not possible here: {done.stderr.strip()}")
        IMMUTABLE.append(folder)

    return setup


T = ("scale=smoke", "model=fcn")
E = ("scale=smoke", "log_mlflow=false")
S = ("scale=smoke",)
CFG = "config error: "
OK = ("logger=csv", "trainer.max_epochs=1", "trainer.enable_progress_bar=false")
DATA = "data error: "

# -- the table ---------------------------------------------------------------------------------

CASES: list[Case] = [
    # config errors of pedpnp.train (refused before any data is generated)
    Case("c01", "train", (*T, "grid.resolution=0"), 2, (CFG + "grid.resolution = 0: must be > 0",)),
    Case("c02", "train", (*T, "actor_grid.height=0"), 2, (CFG + "actor_grid = ", "height, width >= 1")),
    Case("c03", "train", (*T, "data.batch_size=0"), 2, (CFG + "data.batch_size = 0: expected an int >= 1",)),
    Case("c04", "train", (*T, "data.batch_size=-1"), 2, (CFG + "data.batch_size = -1: expected an int >= 1",)),
    Case("c05", "train", (*T, "grid.horizon=2.2"), 2, (CFG + "grid.horizon = 2.2: must be a whole multiple of grid.dt",)),
    Case("c06", "proc:pedpnp.train", (*T, "model=nope"), 2, (CFG + "model = 'nope': no such option of model; available: drfnet, fcn",)),
    Case("c07", "train", (*T, "scale=huge"), 2, (CFG + "scale = 'huge': no such option of scale; available: cpu, paper, smoke",)),
    Case("c08", "train", (*T, "model.stat_channels=8"), 2, (CFG + "model.stat_channels = 8: unknown key; did you mean model.state_channels?",)),
    Case("c09", "train", (*T, "+model.foo=1"), 2, (CFG + "model.foo = 1: unknown key; ", "takes: actor_actor")),
    Case("c10", "train", (*T, "trainer.precision=16"), 2, (CFG + "trainer.precision = 16: allowed: 32-true",)),
    Case("c11", "train", (*T, "optim.lr=-1"), 2, (CFG + "optim.lr = -1: must be > 0",)),
    Case("c12", "train", (*T, "match_radius=-1"), 2, (CFG + "match_radius = -1: must be > 0 metres",)),
    Case("c13", "train", (*T, "metrics.recall_point=1.5"), 2, (CFG + "metrics.recall_point = 1.5: must lie in (0, 1)",)),
    Case("c14", "train", (*T, "seed=abc"), 2, (CFG + "seed = 'abc': expected int",)),
    Case("c15", "train", (*T, "trainer.max_epochs=abc"), 2, (CFG + "trainer.max_epochs = 'abc': expected int or null",)),
    Case("c16", "train", (*T, "curriculum=paper", "curriculum.warmup_steps=-5"), 2, (CFG + "curriculum.warmup_steps = -5: ", "warmup_steps >= 0")),
    Case("c17", "train", (*T, "metrics.ap_bins=0"), 2, (CFG + "metrics.ap_bins = 0: must be >= 2",)),
    Case("c18", "train", (*T, "seed=1.5"), 2, (CFG + "seed = 1.5: expected int",)),
    Case("c19", "train", (*T, "trainer.accelerator=gpu"), 2, (CFG + "trainer.accelerator = 'gpu': no GPU is visible",), env={"CUDA_VISIBLE_DEVICES": ""}),
    Case("c20", "train", (*T, "data.num_workers=-1"), 2, (CFG + "data.num_workers = -1: expected an int >= 0",)),
    Case("c21", "train", (*T, "detection.box_size=[0.6]"), 2, (CFG + "detection.box_size = [0.6]: needs 2 values [length, width]",)),
    Case("c22", "train", (*T, "loss.weights.scene=-1"), 2, (CFG + "loss.weights.scene = -1: ", "must be >= 0")),
    Case("c23", "train", (*T, "data.scene_stride=2"), 2, (CFG + "data.scene_stride = 2: scene grid mismatch", "set data.scene_stride to the backbone's stride (4)")),
    Case("c24", "train", (*T, "grid.dt=0.25"), 2, (CFG + "grid.dt = 0.25: ", "must be a positive multiple of the simulation step 0.1 s")),
    Case("c25", "train", (*T, "metrics.min_rmse_top_m=0"), 2, (CFG + "metrics.min_rmse_top_m = 0: must be >= 1",)),
    Case("c26", "train", (*T, "metrics.calibration_bins=0"), 2, (CFG + "metrics.calibration_bins = 0: must be >= 1",)),
    Case("c27", "train", (*T, "detection.min_points=-1", *OK), None, where="accepted: a minimum of -1 points keeps every box, as 0 does"),
    Case("c28", "train", (*T, "data.splits.train=[0,0]"), 2, (CFG + "data.splits.train=[0, 0]: the train split would have no scenes",)),
    Case("c29", "train", (*T, "resume=yes"), 2, (CFG + "resume = 'yes': allowed: true (the newest run of this config), false, auto",)),
    Case("c30", "train", (*T, "data.batch_size=abc"), 2, (CFG + "data.batch_size = 'abc': expected int",)),
    Case("c31", "train", (*T, "model=sagnn_no_s2a", "model.scene_actor=true"), 2, (CFG + "model.scene_actor = True: model=sagnn_no_s2a is defined by scene_actor=False", "use model=sagnn")),
    Case("c32", "train", (*T, "trainer.max_epochs=0"), 2, (CFG + "trainer.max_epochs = 0: expected an int >= 1",)),
    Case("c33", "train", (*T, "metrics.ap_bins=1"), 2, (CFG + "metrics.ap_bins = 1: must be >= 2",)),
    Case("c34", "train", (*T, "optimized_metric=val/nope"), 2, (CFG + "optimized_metric = 'val/nope': ", "allowed: val/<key>")),
    Case("c35", "train", (*T, "trainer.max_epochs=-1"), 2, (CFG + "trainer.max_epochs = -1: expected an int >= 1",)),
    Case("c36", "train", (*T, "trainer.devices=3"), 2, (CFG + "trainer.devices = 3: more than one process needs a DDP trainer",)),
    Case("c37", "train", (*T, "trainer.max_epochs=1", "trainer.enable_progress_bar=false", "optim.lr=1e6"), None, where="valid: huge but finite losses; a figure matplotlib cannot draw (FT_Render_Glyph raster overflow) is one warning naming it and the run finishes, FINISHED in MLflow", after=_finished_in_mlflow),
    Case("c38", "train", (*T, "grid.resolution=0.004"), 2, (CFG + "grid.resolution = 0.004: gives 6400 x 6400", "at most 4096 x 4096")),
    Case("c39", "train", (*T, "hydra.run.dir=/proc/x"), 2, (CFG + "hydra.run.dir = '/proc/x': cannot create or write the run folder there",)),
    Case("c39b", "train", (*T, "hydra.run.dir={tmp}/afile/run"), 2, (CFG + "hydra.run.dir = '{tmp}/afile/run': cannot create or write", "is not a folder"), setup=_a_file),
    Case("c40", "train", (*T, "hydra.run.dir={tmp}/ro/run"), 2, (CFG + "hydra.run.dir = '{tmp}/ro/run': cannot create or write the run folder there",), setup=_immutable("ro")),
    Case("c41", "train", (*T, "hydra.run.dir={tmp}/ro2"), 2, (CFG + "hydra.run.dir = '{tmp}/ro2': cannot create or write the run folder there",), setup=_immutable("ro2")),
    Case("c42", "train", (*T, "experiment_name="), 2, (CFG + "experiment_name = '': expected a non-empty MLflow experiment name",)),
    Case("c43", "train", (*T, "seed=-1"), 2, (CFG + "seed = -1: expected an int in [0, 4294967295]",)),
    Case("c44", "train", (*T, "grid.num_sweeps=0"), 2, (CFG + "grid.num_sweeps = 0: must be >= 1",)),
    Case("c45", "train", (*T, "metrics.num_panels=-1", *OK), None, where="accepted: no validation panels (as 0)"),
    Case("c46", "train", (*T, "curriculum=paper", "curriculum.start=1.5"), 2, (CFG + "curriculum.start = 1.5: ", "need 0 <= floor (0.0) <= start (1.5) <= 1")),
    Case("c47", "train", (*T, "model.state_channels=0"), 2, (CFG + "model.state_channels = 0: must be >= 1",)),
    Case("c48", "train", (*T, "data.splits.val=[100000,0]", "logger=csv"), 4, (DATA, "/val: the val split has no frames", "data.splits.val"), one_line=False),
    Case("c49", "train", (*T, "data.splits.test=[200000,0]", "logger=csv"), 4, (DATA, "/test: the test split has no frames", "data.splits.test"), one_line=False),
    Case("c50", "train", (*T, "detection.box_size=[0.6,0.6,0.6]"), 2, (CFG + "detection.box_size = [0.6, 0.6, 0.6]: needs 2 values",)),
    Case("rounds", "train", ("scale=smoke", "model=sagnn", "model.rounds=-1"), 2, (CFG + "model.rounds = -1: SAGNNHead: rounds must be >= 0, got -1",)),
    # the SimTown cache (a bad file: exit 4 naming it, kept)
    Case("d01", "elsewhere", where="tests/unit/data/test_cache.py::test_a_complete_read_only_cache_loads_without_writing"),
    Case("d02", "train", (*T, "logger=csv"), 4, (DATA, "train/scene_000001.npz", "not a readable SimTown scene file"), False, _damage("train", _truncate, 1)),
    Case("d03", "train", (*T, "logger=csv"), 4, (DATA, "val/scene_100000.npz"), False, _damage("val", _random_bytes, 100000)),
    Case("d04", "train", (*T, "logger=csv"), 4, (DATA, "test/scene_200000.npz"), False, _damage("test", _zero_length, 200000)),
    Case("d05", "train", (*T, "logger=csv"), 4, (DATA, "train/scene_000000.npz"), False, _damage("train", _nan_boxes, 0)),
    Case("d06", "train", (*T, "logger=csv"), 4, (DATA, "train/scene_000000.npz"), False, _damage("train", _small_map, 0)),
    Case("d07", "train", (*T, "logger=csv"), 4, (DATA, "train/scene_000000.npz"), False, _damage("train", _float_map, 0)),
    Case("d08", "train", (*T, "logger=csv"), 4, (DATA, "train/scene_000000.npz"), False, _swapped),
    Case("d09", "elsewhere", where="tests/unit/data/test_cache.py::test_a_leftover_file_without_an_entry_is_adopted_only_when_it_checks (a deleted manifest: files adopted when they check)"),
    Case("d10", "train", (*T, "logger=csv"), 4, (DATA, "/val: ", "move or delete it"), False, _file_for_val),
    Case("d11", "train", (*T, "logger=csv"), 4, (DATA, "test/scene_200000.npz"), False, _dir_for_scene),
    Case("d12", "train", (*T, "data.cache_dir=/etc/hostname"), 2, (CFG + "data.cache_dir = '/etc/hostname': /etc/hostname is a file",)),
    # ETH/UCY tracks
    Case("u01", "train", (*T, *UCY_ARGS[:1], "data.root={tmp}/nope", *UCY_ARGS[2:]), 2, (CFG + "data.files: {tmp}/nope/a.txt not found",)),
    Case("u02", "train", (*T, *UCY_ARGS), 2, (CFG + "data.files: {tmp}/ucy/a.txt not found",), setup=_empty_dir("ucy")),
    Case("u03", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:100: expected 4 fields",), setup=_ucy(_set("a", 100, "100\t1\t2.0\t3.0\t4.0"))),
    Case("u04", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/b.txt:200: non-finite value",), setup=_ucy(_set("b", 200, "1000\t1\tnan\t3.0"))),
    Case("u05", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/c.txt:300: not a number",), setup=_ucy(_set("c", 300, "1000\t1\tabc\t3.0"))),
    Case("u06", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:1501: pedestrian 1 at frame 0 is already on line 1",), setup=_ucy(_append("a", "0.0\t1.0\t9.5\t6.5"))),
    Case("u07", "train", (*T, *UCY_ARGS, *OK), None, setup=_ucy(_append("a", "1000\t999\t5.0\t5.0")), where="accepted: a track with a single row is valid input (one observation, no future)"),
    Case("u08", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:1501: frame id 105 is not on the file's step 10",), setup=_ucy(_append("a", "105\t1\t2.0\t3.0"))),
    Case("u09", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:1501: frame id 103 is not on the file's step 10",), setup=_ucy(_append("a", "103\t1\t2.0\t3.0"))),
    Case("u10", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:400: coordinate out of range",), setup=_ucy(_set("a", 400, "1000\t999\t1e15\t-1e15"))),
    Case("u11", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:1501: frame id 1e+09 makes the file span",), setup=_ucy(_append("a", "1e9\t1\t2.0\t3.0"))),
    Case("u12", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt: cannot read as an ETH/UCY text file",), setup=_ucy_bytes),
    Case("u13", "train", (*T, *UCY_ARGS, "data.files.train=[]"), 2, (CFG + "data.files.train is empty",), setup=_ucy()),
    Case("u14", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt: no observations",), setup=_ucy_empty_file),
    Case("u15", "train", (*T, *UCY_ARGS, "data.sim.dt=0.5", "data.sim.horizon=5.0"), 2, (CFG + "data.sim.dt = 0.5: unknown key; did you mean data.sim.sweep_dt?",), setup=_ucy()),
    Case("u15b", "train", (*T, *UCY_ARGS, "data.spec.dt=0.5", "data.spec.horizon=5.0"), 2, (CFG, "data.spec.dt=0.5 must equal the annotation step of"), setup=_ucy()),
    Case("u16", "train", (*T, *UCY_ARGS, "data.history_steps=-3"), 2, (CFG + "data.history_steps=-3: allowed an integer >= 1",), setup=_ucy()),
    Case("u17", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/a.txt:1: expected 4 fields",), setup=_ucy_csv),
    Case("u18", "train", (*T, *UCY_ARGS), 4, (DATA + "{tmp}/ucy/b.txt:1: not a number",), setup=_ucy_header),
    # nuScenes
    Case("n01", "train", (*T, "data=nuscenes"), 2, (CFG + "data.root is not set",), env={"PEDPNP_NUSCENES_ROOT": None}),
    Case("n02", "train", (*T, "data=nuscenes", "data.root={tmp}/nus_empty"), 4, (DATA + "{tmp}/nus_empty/v1.0-mini: no such nuScenes version folder", "found: none"), setup=_empty_dir("nus_empty")),
    Case("n04", "elsewhere", where="tests/integration/test_data_errors.py::test_simulate_exits_4_with_one_line_naming_file_and_record[malformed_table] (and [missing_table], [dangling_*])"),
    Case("n05", "elsewhere", where="tests/integration/test_data_errors.py::test_simulate_exits_4_with_one_line_naming_file_and_record[missing_blob] (a LiDAR file that cannot be read); train: test_train_exits_4_with_one_line"),
    Case("n06", "elsewhere", where="tests/integration/test_data_errors.py::test_simulate_exits_4_with_one_line_naming_file_and_record[broken_map] (and [map_without_polygons])"),
    # kill, resume, NaN
    Case("k01", "elsewhere", where="tests/integration/test_resume.py::test_sigkill_then_resume_matches_an_uninterrupted_run (slow)"),
    Case("k02", "elsewhere", where="tests/integration/test_resume.py::test_sigkill_then_resume_matches_an_uninterrupted_run (slow); tests/unit/training/test_reliability.py::test_mid_epoch_resume_is_exact"),
    Case("k03", "elsewhere", where="tests/unit/training/test_reliability.py::test_kill_between_checkpoint_and_logging_loses_no_metric"),
    Case("k04", "elsewhere", where="tests/integration/test_resume.py::test_kill_during_test_leaves_running_and_an_unreadable_last_ckpt_falls_back (slow): SIGKILL at the first test batch leaves the MLflow run RUNNING, no metrics.json; resume ends it FINISHED; tests/unit/runs/test_finish_and_fallback.py::test_a_held_finish_leaves_the_run_running_until_finish"),
    Case("k05", "elsewhere", where="tests/integration/test_resume.py::test_sigterm_saves_exits_143_and_resumes (slow)"),
    Case("k06", "elsewhere", where="tests/unit/training/test_reliability.py::test_checkpoint_writes_are_atomic"),
    Case("k07", "elsewhere", where="tests/integration/test_resume.py::test_sigterm_during_test_exits_143_failed_and_resumes"),
    Case("k08", "elsewhere", where="tests/integration/test_resume.py::test_ctrl_c_marks_the_run_killed_and_resumes_to_the_same_end (slow)"),
    Case("k09", "elsewhere", where="tests/integration/test_resume.py::test_a_second_live_process_in_the_run_folder_is_refused"),
    Case("k10", "elsewhere", where="tests/integration/test_resume.py::test_resuming_a_finished_run_says_so_and_changes_nothing"),
    Case("r01", "elsewhere", where="tests/integration/test_resume.py::test_resume_without_an_earlier_run_is_refused"),
    Case("r02", "elsewhere", where="tests/integration/test_resume.py::test_resume_without_an_earlier_run_is_refused (an empty folder)"),
    Case("r03", "elsewhere", where="tests/integration/test_resume.py::test_kill_during_test_leaves_running_and_an_unreadable_last_ckpt_falls_back (slow): exit 4 `data error: <out>/checkpoints/last.ckpt: not a readable checkpoint (…) … delete it or start without resume=true` while nothing is readable, else one warning and resume from the epoch checkpoint; tests/unit/runs/test_finish_and_fallback.py::test_an_unreadable_last_ckpt_falls_back_to_the_newest_readable_checkpoint"),
    Case("f01", "train", (*T, "loss.weights.pred=1e38", "logger=csv", "trainer.max_epochs=1"), 3, ("non-finite loss: term 'total' = inf at global step 0", "last good state: ", "nonfinite-step0.ckpt"), one_line=False),
    Case("f02", "elsewhere", where="tests/integration/test_failures.py::test_diverging_lr_exits_3_with_a_checkpoint_and_a_failed_run[stop]"),
    Case("f03", "train", (*T, "nan_policy=skip", "loss.weights.pred=1e38", "logger=csv", "trainer.max_epochs=1"), 3, ("non-finite loss: nan_policy=skip skipped all 2 training steps", "never updated"), one_line=False),
    # MLflow, concurrency
    Case("m01", "elsewhere", where="tests/unit/runs/test_mlflow_import.py::test_import_uploads_checkpoints_and_artifacts_and_is_idempotent"),
    Case("m02", "elsewhere", where="tests/unit/training/test_reliability.py::test_mlflow_locked_training_goes_on"),
    Case("m03", "train", (*T, "trainer.max_epochs=1", "trainer.enable_progress_bar=false"), None, setup=_corrupt_store, where="valid: MLflow unreachable (file is not a database) is a warning; the run logs offline and finishes, the store untouched", after=_store_untouched_run_offline),
    Case("m04", "elsewhere", where="tests/integration/test_resume.py::test_mlflow_down_from_the_start_kill_resume_from_the_folder_then_import (slow)"),
    Case("m06", "elsewhere", where="tests/integration/test_resume.py::test_mlflow_down_from_the_start_kill_resume_from_the_folder_then_import (slow; checkpoints imported, evaluate ckpt=<run id>)"),
    Case("m07", "elsewhere", where="tests/unit/training/test_reliability.py::test_mlflow_unreachable_training_goes_on_and_metrics_can_be_imported"),
    Case("p01", "elsewhere", where="tests/unit/core/test_mlflow_store.py::test_three_first_runs_at_once_on_a_new_store_all_reach_it (slow; fails without the store lock)"),
    Case("p02", "elsewhere", where="tests/integration/test_repeatable.py::test_two_runs_sharing_a_new_cache_both_finish_with_the_same_files (slow)"),
    # pedpnp-mlflow-import, pedpnp-tables
    Case("t01", "elsewhere", where="tests/unit/runs/test_mlflow_import.py::test_the_command_refuses_a_missing_log_and_a_broken_store"),
    Case("t02", "import", ("{tmp}/run",), 2, ("pedpnp-mlflow-import: error: ", "{tmp}/run/mlflow_offline.jsonl"), setup=_empty_run_folder),
    Case("t03", "import", ("{tmp}/nonexistent_dir",), 2, ("pedpnp-mlflow-import: error: ", "{tmp}/nonexistent_dir")),
    Case("t04", "elsewhere", where="tests/unit/runs/test_mlflow_import.py::test_a_truncated_last_line_is_skipped_with_a_warning"),
    Case("tab1", "tables", ("--eval", "{tmp}/noeval", "--out", "{tmp}/tables"), 2, ("tables: error: evaluation folder {tmp}/noeval does not exist",)),
    # pedpnp.evaluate
    Case("e01", "evaluate", (*E, "ckpt={tmp}/nope.ckpt"), 2, (CFG + "ckpt = '{tmp}/nope.ckpt': no such file",)),
    Case("e02", "elsewhere", where="tests/unit/training/test_checkpoint.py::test_evaluate_refuses_data_the_checkpoint_does_not_fit (EvaluateConfigError: exit 2)"),
    Case("e03", "evaluate", (*E, "ckpt={tmp}/trunc.ckpt"), 4, (DATA + "{tmp}/trunc.ckpt: not a readable checkpoint",), setup=_truncated_checkpoint),
    Case("e04", "evaluate", (*E, "ckpt=0123456789abcdef0123456789abcdef"), 2, (CFG + "ckpt = '0123456789abcdef0123456789abcdef': neither a checkpoint file nor a run id",), one_line=False),  # MLflow's store notices first
    Case("e05", "evaluate", (*E, "ckpt={tmp}/config.yaml"), 4, (DATA + "{tmp}/config.yaml: not a readable checkpoint",), setup=_not_a_checkpoint),
    Case("e06", "elsewhere", where="tests/integration/test_resume.py::test_mlflow_down_from_the_start_kill_resume_from_the_folder_then_import (evaluate ckpt=<imported run id>, slow)"),
    Case("e08", "proc:pedpnp.evaluate", ("scale=smoke",), 2, (CFG + "ckpt = ???: missing",)),
    Case("e04b", "evaluate", (*E, "ckpt=0123456789abcdef0123456789abcdef"), 1, ("run failed: StoreUnreachableError: ckpt = '0123456789abcdef0123456789abcdef' is no file, and the MLflow store at sqlite:///{tmp}/mlflow.db cannot be searched for a run of that id (", "pass the run's checkpoint file"), setup=_corrupt_store),
    Case("e09", "elsewhere", where="tests/unit/runs/test_finish_and_fallback.py::test_evaluate_with_a_locked_store_warns_and_keeps_its_files (slow; and ..._with_a_corrupt_store_...): one warning `evaluate: MLflow unreachable at … not logged to MLflow; the evaluation is in <out>`, metrics.json kept, exit 0"),
    # checkpoints that are not what they seem (third pass)
    Case("z01", "evaluate", (*E, "ckpt={tmp}/evil.ckpt"), 2, (CFG + "{tmp}/evil.ckpt: refused: its pickle needs io.open", "nothing of it was run"), setup=_unsafe_checkpoint, after=_nothing_ran),
    Case("z02", "evaluate", (*E, "ckpt={tmp}/flip.ckpt"), 4, (DATA + "{tmp}/flip.ckpt: content hash mismatch",), setup=_flipped_checkpoint),
    Case("z06", "evaluate", (*E, "ckpt={tmp}/foreign.ckpt"), 4, (DATA + "{tmp}/foreign.ckpt: not a pedpnp checkpoint: its hyper-parameters lack actor_grid, backbone",), setup=_foreign_checkpoints),
    Case("z07", "evaluate", (*E, "ckpt={tmp}/legacy.ckpt"), 2, (CFG + "{tmp}/legacy.ckpt is a legacy checkpoint (no hyper-parameters) and no training config.yaml was found", "allowed: the training run's config.yaml"), setup=_foreign_checkpoints),
    # paths, environment and secrets (third pass)
    Case("z03", "train", T, 2, (CFG + "PEDPNP_MLFLOW_DIR = '': set but empty; unset it or name a folder",), env={"PEDPNP_MLFLOW_DIR": ""}),
    Case("z04", "train", (*T, "logger.tracking_uri=http://ann:s3cret@localhost:5000"), 2, (CFG + "logger.tracking_uri = 'http://ann:***@localhost:5000': holds a password",), after=_no_secret),
    Case("z05", "evaluate", (*E, "ckpt={tmp}/evil.ckpt", "logger.tracking_uri=http://ann:s3cret@localhost:5000"), 2, (CFG + "logger.tracking_uri = 'http://ann:***@localhost:5000': holds a password",), setup=_unsafe_checkpoint, after=_no_secret),
    # pedpnp.simulate
    Case("s01", "elsewhere", where="tests/integration/test_repeatable.py::test_generation_killed_mid_way_resumes_to_identical_files[1-3]"),
    Case("s02", "elsewhere", where="tests/integration/test_repeatable.py::test_generation_killed_mid_way_resumes_to_identical_files[2-6] (a pool of 2; no orphaned worker)"),
    Case("s03", "simulate", (*S, "data.sim.num_pedestrians=-3"), 2, (CFG + "data.sim.num_pedestrians = -3: ", "must be a non-negative integer")),
    Case("s04", "proc:pedpnp.simulate", (*S, "workers=abc"), 2, (CFG + "workers = 'abc': expected an int >= 1",)),
    Case("s05", "simulate", (*S, "+data.sim.num_pedestrans=5"), 2, (CFG + "data.sim.num_pedestrans = 5: unknown key; allowed: ",)),
    # sweeps
    Case("w01", "elsewhere", where="tests/integration/test_sweep_failures.py::test_a_failing_job_is_recorded_and_the_sweep_goes_on"),
    Case("w02", "train", ("-m", *T, "model=nope,fcn"), 2, (CFG + "model = 'nope': no such option of model",)),
    Case("w03", "train", ("-m", *T, "+sweep=nope"), 2, (CFG + "sweep = 'nope': no such option of sweep",)),
    # disk, DVC
    Case("x01", "elsewhere", where="tests/integration/test_failures.py::test_a_full_disk_stops_with_one_line_and_resumes_once_there_is_space (slow; a 700 kB tmpfs, needs root)"),
    Case("v01", "elsewhere", where="tests/integration/test_pipeline.py::test_dvc_repro_after_a_killed_train_stage_resumes_it (slow) and tests/integration/test_resume.py::test_resume_auto_continues_reports_then_replaces_with_nothing_lost (slow)"),
]  # fmt: skip

#: The review's ids (the extra rows c39b, u15b, rounds, tab1 are not among them).
REVIEW_IDS = (
    [f"c{i:02d}" for i in range(1, 51)]
    + [f"d{i:02d}" for i in range(1, 13)]
    + [f"u{i:02d}" for i in range(1, 19)]
    + ["n01", "n02", "n04", "n05", "n06"]
    + [f"k{i:02d}" for i in range(1, 11)]
    + ["r01", "r02", "r03", "f01", "f02", "f03"]
    + ["m01", "m02", "m03", "m04", "m06", "m07", "p01", "p02"]
    + ["t01", "t02", "t03", "t04"]
    + ["e01", "e02", "e03", "e04", "e05", "e06", "e08", "e09"]
    + ["s01", "s02", "s03", "s04", "s05", "w01", "w02", "w03", "x01", "v01"]
)
NOT_RUN = ("elsewhere", "not_rerun", "still_open")


def test_the_table_holds_every_attempt_of_the_review_once():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))
    assert len(REVIEW_IDS) == 131
    assert set(REVIEW_IDS) <= set(ids), sorted(set(REVIEW_IDS) - set(ids))
    for case in CASES:
        if case.entry in NOT_RUN or case.exit is None:
            assert case.where, case.id  # where it is tested, why not here, or why it is valid


def _sub(text: str, tmp: Path) -> str:
    return text.replace(PLACEHOLDER, str(tmp))


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    """A working folder, cache and MLflow store of the test's own; the root logger's handlers
    restored afterwards (Hydra's in-process runs replace them)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PEDPNP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("PEDPNP_MLFLOW_DIR", str(tmp_path))
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield tmp_path
    while IMMUTABLE:
        subprocess.run(["chattr", "-i", str(IMMUTABLE.pop())], check=True)
    for h in root.handlers:
        if h not in handlers:
            h.close()
    root.handlers[:] = handlers
    root.setLevel(level)


def _in_process(entry: str, args: list[str], monkeypatch) -> int | None:
    """Run the CLI's entry point in this process; its exit status (``None``: it returned)."""
    if entry == "import":
        from pedpnp.cli.mlflow_import import main as run

        try:
            return run(args)
        except SystemExit as err:
            return err.code  # type: ignore[return-value]
    if entry == "tables":
        from pedpnp.cli.tables import main as run

        return run(args)
    if entry == "train":
        from pedpnp.cli.train import cli as run
    elif entry == "simulate":
        from pedpnp.cli.simulate import main as run
    elif entry == "evaluate":
        from pedpnp.cli.evaluate import main as run
    else:
        raise AssertionError(entry)
    monkeypatch.setattr(sys, "argv", [entry, *args])
    try:
        run()
    except SystemExit as err:
        return err.code  # type: ignore[return-value]
    return None


def _error_lines(stderr: str) -> list[str]:
    """stderr's lines without progress-bar redraws and Python warnings."""
    lines = [ln for ln in stderr.replace("\r", "\n").split("\n") if ln.strip()]
    return [
        ln
        for ln in lines
        if "scene/s]" not in ln and "Warning" not in ln and not ln.startswith("  ")
    ]


RUN = [c for c in CASES if c.entry not in NOT_RUN]


@pytest.mark.parametrize("case", RUN, ids=[c.id for c in RUN])
def test_bad_input(case: Case, isolated: Path, monkeypatch, capfd):
    tmp = isolated
    for key, value in case.env.items():
        if value is None:
            monkeypatch.delenv(key, raising=False)
        else:
            monkeypatch.setenv(key, value)
    if case.setup is not None:
        case.setup(tmp)
        capfd.readouterr()  # the setup's own output
    args = [_sub(a, tmp) for a in case.args]
    if case.entry in ("train", "simulate", "evaluate") and not any(
        a.startswith(("hydra.run.dir=", "-m")) for a in args
    ):
        args.append(f"hydra.run.dir={tmp}/run_{case.id}")
    if case.entry.startswith("proc:"):
        proc = subprocess.run(
            [sys.executable, "-m", case.entry[5:], *args],
            cwd=tmp, env={**os.environ, "OMP_NUM_THREADS": "1"},
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        code, out, err = proc.returncode, proc.stdout, proc.stderr
    else:
        code = _in_process(case.entry, args, monkeypatch)
        out, err = capfd.readouterr()
    assert code == case.exit, (code, err[-3000:], out[-2000:])
    assert "Traceback" not in err + out, (err + out)[-3000:]
    if case.exit is None:  # accepted input: the run finished and wrote its test metrics
        assert (tmp / f"run_{case.id}" / "metrics.json").is_file(), (err + out)[-3000:]
        if case.after is not None:
            case.after(tmp)
        return
    lines = _error_lines(err)
    wanted = [_sub(f, tmp) for f in case.fragments]
    if case.exit == 3:  # the NaN stop is logged (stdout and train.log) after Lightning's notices
        lines = [ln for ln in out.splitlines() if wanted[0] in ln]
    assert lines, (err, out)
    last = lines[-1]
    for fragment in wanted:
        assert fragment in last, (fragment, last)
    if case.one_line:
        assert len(lines) == 1, lines
    if case.exit == 2 and case.entry != "import" and case.entry != "tables":
        assert not (tmp / "cache").exists() or case.setup is not None  # refused before any data
    if case.exit == 2 and case.entry == "train":  # nothing written: no run folder either
        assert not (tmp / f"run_{case.id}").exists(), sorted((tmp / f"run_{case.id}").rglob("*"))
    if case.after is not None:
        case.after(tmp)


def test_counts_in_the_doc_match_the_table():
    """docs/reliability.md's "Bad inputs, measured" counts are this table's."""
    review = [c for c in CASES if c.id in REVIEW_IDS]
    counts = {
        "refused": sum(c.entry not in NOT_RUN and c.exit is not None for c in review),
        "accepted": sum(c.entry not in NOT_RUN and c.exit is None for c in review),
        "elsewhere": sum(c.entry == "elsewhere" for c in review),
        "not_rerun": sum(c.entry == "not_rerun" for c in review),
        "still_open": sum(c.entry == "still_open" for c in review),
    }
    assert sum(counts.values()) == 131
    doc = (Path(__file__).resolve().parents[2] / "docs" / "reliability.md").read_text()
    marker = "<!-- bad-inputs-counts: "
    assert marker in doc
    recorded = json.loads(doc.split(marker, 1)[1].split(" -->", 1)[0])
    assert recorded == counts, (recorded, counts)
