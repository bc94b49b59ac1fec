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


def _simulate(cache: Path) -> subprocess.Popen:
    env = dict(os.environ, PEDPNP_CACHE=str(cache))
    return subprocess.Popen(
        [sys.executable, "-m", "pedpnp.simulate", *SIMULATE, f"hydra.run.dir={cache}/hydra"],
        cwd=cache.parent,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def test_generation_killed_mid_way_resumes_to_identical_files(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    whole.mkdir()
    killed.mkdir()
    ref = _simulate(whole)
    proc = _simulate(killed)
    t0 = time.monotonic()
    while not list(killed.rglob("scene_*.npz")):  # the first scene is written
        assert proc.poll() is None and time.monotonic() - t0 < 240
        time.sleep(0.02)
    proc.kill()
    proc.wait(timeout=30)
    written = sorted(p.name for p in killed.rglob("scene_*.npz"))
    assert 1 <= len(written) < 3 and not list(killed.rglob("manifest.json"))
    assert not list(killed.rglob(".scene_*"))  # or only a temp file, never a half scene_*.npz
    assert ref.wait(timeout=240) == 0
    again = _simulate(killed)
    assert again.wait(timeout=240) == 0
    got, want = manifests(killed), manifests(whole)
    train = next(k for k in want if "/train/" in k)
    assert got == want and len(want[train]) == 3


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
