"""Greedy centre-distance matching of detections to ground truth (nuScenes-style).

Definition, per frame independently: detections are visited in descending score order (ties keep
their input order); each takes the nearest ground truth of the same frame that no earlier
detection has taken, provided its centre distance is strictly below ``threshold`` metres (as in the
nuScenes devkit, ``min_dist < dist_th``); ties in distance go to the lower truth index. A detection
with no such truth stays unmatched (``-1``).

Evaluation-time only: the work is done in numpy on the CPU, with one ``(d, g)`` distance matrix per
frame and a loop over that frame's detections.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def _np(x: Tensor, dtype: type) -> np.ndarray:
    return x.detach().to("cpu").numpy().astype(dtype, copy=False)


def greedy_match(
    pred_xy: Tensor,
    pred_scores: Tensor,
    pred_batch: Tensor,
    gt_xy: Tensor,
    gt_batch: Tensor,
    threshold: float,
) -> Tensor:
    """Match detections to truths greedily by score, within ``threshold`` metres, frame by frame.

    Args:
        pred_xy: ``(D, 2)`` detection centres (metres).
        pred_scores: ``(D,)`` confidences; higher is visited first.
        pred_batch: ``(D,)`` integer frame index of each detection.
        gt_xy: ``(G, 2)`` ground-truth centres.
        gt_batch: ``(G,)`` integer frame index of each truth.
        threshold: matching distance; a match needs centre distance ``< threshold``.

    Returns:
        ``(D,)`` long on ``pred_xy``'s device: the index into the ``G`` truths matched by each
        detection, ``-1`` for unmatched. Every truth is matched at most once.
    """
    D, G = int(pred_xy.shape[0]), int(gt_xy.shape[0])
    out = np.full(D, -1, dtype=np.int64)
    if D == 0 or G == 0:
        return torch.from_numpy(out).to(pred_xy.device)

    pxy, gxy = _np(pred_xy, np.float64).reshape(D, 2), _np(gt_xy, np.float64).reshape(G, 2)
    ps = _np(pred_scores, np.float64).reshape(D)
    pb, gb = _np(pred_batch, np.int64).reshape(D), _np(gt_batch, np.int64).reshape(G)

    # Detections sorted by (frame, -score, input index); truths by (frame, input index).
    p_order = np.lexsort((np.arange(D), -ps, pb))
    g_order = np.lexsort((np.arange(G), gb))
    p_frames, p_start = np.unique(pb[p_order], return_index=True)
    g_frames, g_start = np.unique(gb[g_order], return_index=True)
    p_end = np.append(p_start[1:], D)
    g_end = np.append(g_start[1:], G)
    g_lookup = {int(f): (int(s), int(e)) for f, s, e in zip(g_frames, g_start, g_end, strict=True)}

    for frame, ps_, pe_ in zip(p_frames, p_start, p_end, strict=True):
        span = g_lookup.get(int(frame))
        if span is None:
            continue
        pi = p_order[ps_:pe_]
        gi = g_order[span[0] : span[1]]
        dist = np.linalg.norm(pxy[pi, None, :] - gxy[None, gi, :], axis=-1)  # (d, g)
        dist[~(dist < threshold)] = np.inf  # only candidates can ever be taken
        candidate = np.isfinite(dist).any(axis=1)
        for i in np.flatnonzero(candidate):
            row = dist[i]
            j = int(np.argmin(row))
            if np.isfinite(row[j]):
                out[pi[i]] = gi[j]
                dist[:, j] = np.inf
    return torch.from_numpy(out).to(pred_xy.device)
