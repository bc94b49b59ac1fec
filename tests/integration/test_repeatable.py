"""Same seed, same data: two generations give byte-identical scene files, and a generation killed
mid-way (SIGKILL) then rerun ends with exactly the files of an uninterrupted one. (Identical
training metrics across runs: tests/test_resume.py and tests/lit/test_reliability.py.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tests.helpers.config import compose_config

from pedpnp.data.simtown import SimConfig, write_split

SMALL = dict(x_min=-12.0, x_max=12.0, y_min=-12.0, y_max=12.0, resolution=0.5, num_sweeps=2)
SMALL.update(horizon=1.0, dt=0.5, frames_per_scene=2, num_pedestrians=10, beams=8)
SMALL.update(azimuth_steps=180)
# scale=smoke, one worker so that the kill lands between scenes, three train scenes only
SIMULATE = ["scale=smoke", "data.generate_workers=1", "data.splits.train=[0,3]"]
SIMULATE += ["data.splits.val=[100000,0]", "data.splits.test=[200000,0]"]


def manifests(cache: Path) -> dict[str, dict[str, str]]:
    return {
        str(m.relative_to(cache)): json.loads(m.read_text())["files"]
        for m in sorted(cache.rglob("manifest.json"))
    }


def test_same_seed_gives_byte_identical_scene_files(tmp_path):
    cfg = SimConfig(**SMALL)
    a = write_split(cfg, tmp_path / "a", "train", [3, 4], progress=False)
    b = write_split(cfg, tmp_path / "b", "train", [3, 4], progress=False)
    files_a = json.loads((a / "manifest.json").read_text())["files"]
    files_b = json.loads((b / "manifest.json").read_text())["files"]
    assert files_a == files_b and len(files_a) == 2
    for name in files_a:
        assert (a / name).read_bytes() == (b / name).read_bytes()
    c = write_split(cfg, tmp_path / "c", "train", [5, 4], progress=False)  # other seed differs
    assert json.loads((c / "manifest.json").read_text())["files"]["scene_000005.npz"] not in (
        files_a.values()
    )


def _simulate(cache: Path, workers: int = 1, scenes: int = 3) -> subprocess.Popen:
    env = dict(os.environ, PEDPNP_CACHE=str(cache))
    args = [a for a in SIMULATE if not a.startswith(("data.generate_workers", "data.splits.train"))]
    args += [f"data.generate_workers={workers}", f"data.splits.train=[0,{scenes}]"]
    return subprocess.Popen(
        [sys.executable, "-m", "pedpnp.simulate", *args, f"hydra.run.dir={cache}/hydra"],
        cwd=cache.parent,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _children(pid: int) -> list[int]:
    """The PIDs whose parent is ``pid`` (``/proc/<pid>/stat`` field 4); [] without ``/proc``."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):  # gone meanwhile
            continue
    return kids


def _alive(pids: list[int]) -> list[int]:
    return [p for p in pids if Path(f"/proc/{p}").exists()]


@pytest.mark.parametrize(("workers", "scenes"), [(1, 3), (2, 6)])
def test_generation_killed_mid_way_resumes_to_identical_files(tmp_path, workers, scenes):
    """s01 (one process) and s02 (a pool of 2: the parent SIGKILLed; each worker finishes the
    scene it is writing, atomically, and exits: none is left running): complete scene files only,
    then a rerun gives exactly the files of an uninterrupted generation."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    whole.mkdir()
    killed.mkdir()
    ref = _simulate(whole, workers, scenes)
    proc = _simulate(killed, workers, scenes)
    t0 = time.monotonic()
    while not list(killed.rglob("scene_*.npz")):  # the first scene is written
        assert proc.poll() is None and time.monotonic() - t0 < 240
        time.sleep(0.02)
    workers_seen = _children(proc.pid)
    proc.kill()
    proc.wait(timeout=30)
    if workers > 1 and Path("/proc/self/stat").is_file():
        assert len(workers_seen) >= workers, workers_seen  # the pool was running
        t0 = time.monotonic()
        while _alive(workers_seen) and time.monotonic() - t0 < 120:
            time.sleep(0.2)
        assert _alive(workers_seen) == []  # no orphaned worker goes on
    written = sorted(p.name for p in killed.rglob("scene_*.npz"))
    assert 1 <= len(written) < scenes and not list(killed.rglob("manifest.json"))
    assert not list(killed.rglob(".scene_*"))  # or only a temp file, never a half scene_*.npz
    assert ref.wait(timeout=240) == 0
    again = _simulate(killed, workers, scenes)
    assert again.wait(timeout=240) == 0
    got, want = manifests(killed), manifests(whole)
    train = next(k for k in want if "/train/" in k)
    assert got == want and len(want[train]) == scenes


@pytest.mark.slow  # two smoke trainings at once and one generation: about 60 s on 2 cores
def test_two_runs_sharing_a_new_cache_both_finish_with_the_same_files(tmp_path):
    """p02: two trainings started together on one empty data cache both generate into it (each
    scene file written atomically, the manifests compared to a separate generation's), both
    finish, and their runs stay apart."""
    shared, alone = tmp_path / "shared", tmp_path / "alone"
    env = dict(os.environ, PEDPNP_CACHE=str(shared), PEDPNP_MLFLOW_DIR=str(tmp_path))
    env["OMP_NUM_THREADS"] = "1"
    smoke = ["scale=smoke", "trainer.max_epochs=1", "trainer.enable_progress_bar=false"]
    runs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pedpnp.train",
                *smoke,
                f"seed={i}",
                f"hydra.run.dir={tmp_path}/run{i}",
            ],
            cwd=tmp_path,
            env=env,
            stdout=open(tmp_path / f"run{i}.log", "w"),  # noqa: SIM115 (a pipe could fill)
            stderr=subprocess.STDOUT,
        )
        for i in (0, 1)
    ]
    codes = [r.wait(timeout=600) for r in runs]
    logs = [(tmp_path / f"run{i}.log").read_text()[-2000:] for i in (0, 1)]
    assert codes == [0, 0], logs
    for i in (0, 1):
        assert (tmp_path / f"run{i}" / "metrics.json").is_file()
    ref = subprocess.run(
        [sys.executable, "-m", "pedpnp.simulate", "scale=smoke", f"hydra.run.dir={alone}/hydra"],
        cwd=tmp_path, env={**env, "PEDPNP_CACHE": str(alone)}, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert ref.returncode == 0, ref.stderr[-2000:]
    got, want = manifests(shared), manifests(alone)
    assert got == want and len(want) == 3  # train, val, test: same files, same checksums
    assert not list(shared.rglob(".scene_*"))
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    found = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert sorted(r.data.tags["seed"] for r in found) == ["0", "1"]
    assert {r.info.status for r in found} == {"FINISHED"}


def _index_backward(src: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The gradient of ``x[idx]`` (index_put_ with accumulate, what every gather by actor or by
    edge does in the backward pass)."""
    x = torch.zeros(int(idx.max()) + 1, src.shape[1], requires_grad=True)
    (x[idx] * src).sum().backward()
    return x.grad


def test_default_trainer_makes_index_backward_deterministic():
    """Without ``trainer.deterministic`` the CPU kernel accumulates with atomic adds on several
    threads, and two runs of one seed at scale=cpu drifted apart after five steps."""
    from hydra.utils import instantiate

    cfg = compose_config("scale=smoke")
    was = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    try:
        instantiate(cfg.trainer, logger=False, enable_progress_bar=False)
        assert torch.are_deterministic_algorithms_enabled()
        gen = torch.Generator().manual_seed(0)
        src = torch.randn(200_000, 16, generator=gen)
        idx = torch.randint(0, 50, (200_000,), generator=gen)
        ref = _index_backward(src, idx)
        assert all(torch.equal(_index_backward(src, idx), ref) for _ in range(5))
    finally:
        torch.use_deterministic_algorithms(was[0], warn_only=was[1])
