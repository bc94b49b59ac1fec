"""One gloo rank for the DDP metric test: ``python _ddp_worker.py RANK PORT DATA.pt OUT.json``.

A separate process started fresh (no fork of a process whose OpenMP threads already ran).
"""

import json
import sys

import torch
import torch.distributed as dist

from pedpnp.metrics import DetectionAP, MotionNLL, OccupancyAP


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
        with open(out_path, "w") as f:
            json.dump({k: v.tolist() for k, v in out.items()}, f)
    finally:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
