"""One gloo rank for the DDP metric test: ``python _ddp_worker.py RANK PORT DATA.pt OUT.json``.

A separate process started fresh (no fork of a process whose OpenMP threads already ran).
"""

import json
import sys

import torch
import torch.distributed as dist

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics import (
    DetectionAP,
    MotionAtRecall,
    MotionNLL,
    OccupancyAP,
    OccupancyCalibration,
    UndetectedOccupancy,
)

GRID = BEVGrid.centred(6, 8, 0.5)


def make_new():
    """The new metrics, with their key prefixes (used by the test too)."""
    return {
        "cal_": OccupancyCalibration(2, 10),
        "mar_": MotionAtRecall(3, GRID, recall=0.3, top_m=5),
        "und_": UndetectedOccupancy(3, GRID),
    }


def main() -> None:
    rank, port, data_path, out_path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    data = torch.load(data_path, weights_only=False)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        det, occ, nll = DetectionAP(thresholds=(0.5, 1.0)), OccupancyAP(2, 100), MotionNLL(3)
        if rank == 0:  # rank 1 gets no detection batch at all (the empty-rank corner case)
            for b in data["det"]:
                det.update(*b)
        occ.update(*data["occ"][rank])
        nll.update(*data["nll"][rank])
        out = {**det.compute(), **occ.compute(), **nll.compute()}
        new = make_new()
        new["cal_"].update(*data["occ"][rank])
        for b in data["mar"][rank::2]:  # uneven: rank 0 gets 2 batches, rank 1 one
            new["mar_"].update(*b)
        new["und_"].update(*data["und"][rank])
        for prefix, metric in new.items():
            out.update({prefix + k: v for k, v in metric.compute().items()})
        with open(out_path, "w") as f:
            json.dump({k: v.tolist() for k, v in out.items()}, f)
    finally:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
