"""Heading error of the detections a motion head sees: is the actor frame aligned with the motion?

    python docs/results/ucy-holdout-cpu/heading.py <sweep or run folder>...

For every finished run (a folder with ``model.ckpt`` and ``.hydra/overrides.yaml``: a sweep's
jobs, or one run's folder), the checkpoint's detections at its operating point on the test split
its own overrides compose (UCY: its held-out file), matched to the truth as the metrics match them; per true
positive whose pedestrian moves (labelled speed >= 0.5 m/s) the absolute heading error
``|wrap(detected - true heading)|`` (the true heading is the direction of motion). Prints one
line per job: median error, share within 30 degrees, share beyond 150 (flipped), and n; a heading
that carries no direction has median 90 and 1/6 within 30.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
import yaml
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from pedpnp.core.geometry import wrap_angle
from pedpnp.core.paths import CONF_DIR
from pedpnp.metrics.suite import match_detections
from pedpnp.training.module import PnPModule


def heading_errors(job: Path) -> tuple[str, str, torch.Tensor]:
    """``(experiment or model, held-out file or data, errors in degrees)`` of one run folder."""
    overrides = yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text())
    task = [o for o in overrides if not o.lstrip("+").startswith(("hydra.", "sweep="))]
    opts = dict(o.lstrip("+").split("=", 1) for o in task)
    module = PnPModule.load_from_checkpoint(job / "model.ckpt", map_location="cpu").eval()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        cfg = compose("config", overrides=task)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    errs = []
    with torch.no_grad():
        for batch in dm.test_dataloader():
            det = module.net.predict(batch).detections
            gt = match_detections(det, batch, module.match_radius)
            tp = gt >= 0
            speed = torch.linalg.vector_norm(batch.gt_velocity[gt[tp]], dim=-1)
            moving = speed >= 0.5
            err = wrap_angle(det.boxes[tp, 2] - batch.gt_boxes[gt[tp], 2]).abs()
            errs.append(torch.rad2deg(err[moving]))
    name = opts.get("experiment", opts.get("model", "sagnn"))
    return name, opts.get("holdout", opts.get("data", "simtown")), torch.cat(errs)


def main() -> None:
    print(
        "| experiment | held-out file | moving TPs | median error (deg) | within 30 deg | beyond 150 deg |"
    )
    print("|---|---|---|---|---|---|")
    for folder in sys.argv[1:]:
        root = Path(folder)
        jobs = [root] if (root / "model.ckpt").is_file() else sorted(root.iterdir())
        for job in (j for j in jobs if (j / "model.ckpt").is_file()):
            exp, fold, e = heading_errors(job)
            if not e.numel():
                print(f"| {exp} | {fold} | 0 | n/a | n/a | n/a |")
                continue
            print(
                f"| {exp} | {fold} | {e.numel()} | {e.median().item():.1f} | "
                f"{(e <= 30).float().mean().item():.1%} | {(e >= 150).float().mean().item():.1%} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
