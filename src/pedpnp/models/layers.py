"""The interaction graph: k-nearest neighbours within a radius, per frame, batched."""

from __future__ import annotations

import torch
from torch import Tensor


def knn_radius_graph(
    xy: Tensor, batch_idx: Tensor, k: int = 6, radius: float = 32.0
) -> tuple[Tensor, Tensor]:
    """Directed edges ``src -> dst``: ``src`` is among the ``k`` nearest actors of ``dst`` in the
    same frame and closer than ``radius`` metres (paper: k = 6, 32 m). No self-loops.

    ``xy (N, 2)``, ``batch_idx (N,)`` -> ``(src (E,), dst (E,))``, sorted by ``dst``. One ``(N, N)``
    distance matrix for the whole batch; frames are kept apart by masking.
    """
    n = xy.shape[0]
    empty = torch.zeros(0, dtype=torch.long, device=xy.device)
    if n < 2 or k < 1:
        return empty, empty
    d = torch.cdist(xy.float(), xy.float())
    other = batch_idx[:, None] != batch_idx[None, :]
    d = d.masked_fill(other | torch.eye(n, dtype=torch.bool, device=xy.device), float("inf"))
    kk = min(k, n - 1)
    dist, nbr = d.topk(kk, dim=1, largest=False)  # (N, kk) nearest per receiver
    keep = dist < radius
    dst = torch.arange(n, device=xy.device)[:, None].expand(-1, kk)[keep]
    return nbr[keep], dst
