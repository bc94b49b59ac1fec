"""SimTown throughput: simulated frames/s per worker, cache bytes per frame, DataModule loading fps.

    python benchmarks/simulate.py --scale cpu --scenes 4

Composes ``conf/`` like ``pedpnp.train`` (``scale=...``), simulates ``--scenes`` scenes in this one
process (one worker; the pool scales it by the number of workers), writes them with the cache's own
writer to measure bytes per frame, then loads them through the configured DataModule (its default
``num_workers``, batch size) and times a full pass of the loader. Writes JSON with machine info to
``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", default="cpu")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args()

    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from pedpnp.data.cache import save_scene
    from pedpnp.data.simtown import simulate_scene

    with initialize_config_dir(str(HERE.parent / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"scale={args.scale}"])
    with tempfile.TemporaryDirectory() as tmp:
        data = OmegaConf.to_container(cfg.data, resolve=True)
        data.update(cache_dir=tmp, splits={"train": [0, args.scenes]})
        dm = instantiate(data)
        seeds = dm.seeds("train")
        folder = dm.root / "train"
        folder.mkdir(parents=True)
        times, sizes, frames = [], [], 0
        for s in seeds:
            t0 = time.perf_counter()
            fr = simulate_scene(dm.sim_cfg, s)
            times.append(time.perf_counter() - t0)
            path = folder / f"scene_{s:06d}.npz"
            save_scene(fr, path)
            sizes.append(path.stat().st_size)
            frames += len(fr)
        dm.prepare_data()  # only the manifest: every scene exists
        t0 = time.perf_counter()
        ds = dm.load("train")
        t_read = time.perf_counter() - t0
        loader = dm.train_dataloader()
        t0 = time.perf_counter()
        n = sum(b.num_frames for b in loader)
        t_load = time.perf_counter() - t0
    result = {
        "scale": args.scale,
        "scenes": len(seeds),
        "frames": frames,
        "seconds_per_scene": sum(times) / len(times),
        "seconds_per_scene_each": times,
        "sim_frames_per_s_per_worker": frames / sum(times),
        "bytes_per_frame": sum(sizes) / frames,
        "scene_read_s": t_read,
        "loader_frames_per_s": n / t_load,
        "loader_num_workers": dm.num_workers,
        "loader_batch_size": dm.batch_size,
        "frames_in_dataset": len(ds),
    }
    out = {"machine": machine_info(), "results": [result]}
    print(json.dumps(out, indent=2))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d")
    path = Path(args.out) / f"{stamp}-simulate-{args.scale}-{platform.node() or 'host'}.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
