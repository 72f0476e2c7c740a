"""Validation: run the network over consecutive pairs, chain the motions, score with KITTI."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch

from unpwc_svdlo.eval import kitti_metrics
from unpwc_svdlo.geometry import accumulate, to_matrix
from unpwc_svdlo.model.passes import network_passes
from unpwc_svdlo.train.pairs import PreprocessedSequence

__all__ = ["estimate_trajectory", "validate"]


@torch.no_grad()
def estimate_trajectory(model: torch.nn.Module, seq: PreprocessedSequence, batch_size: int,
                        device: torch.device, amp: bool = False, passes: int = 1
                        ) -> np.ndarray:
    """(K, 4, 4) float64 sensor poses in the frame of frame 0 from the network's level-0
    motions of the K - 1 pairs, run ``batch_size`` pairs at a time (``passes`` network
    passes a pair: :func:`unpwc_svdlo.model.passes.network_passes`)."""
    k = len(seq)
    motions = []
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if amp and device.type == "cuda" \
        else contextlib.nullcontext()
    for a in range(0, k - 1, batch_size):
        b = min(a + batch_size, k - 1)
        args = [t.to(device, non_blocking=True) for t in
                (seq.points[a:b], seq.normals[a:b], seq.points[a + 1:b + 1],
                 seq.normals[a + 1:b + 1])]
        with autocast:
            R, T, _ = network_passes(model, *args, passes=passes)
        motions.append(to_matrix(R.float(), T.float()).cpu())
    return accumulate(torch.cat(motions)).numpy()


def validate(model: torch.nn.Module, sequences: list[PreprocessedSequence], batch_size: int,
             device: torch.device, amp: bool = False) -> dict:
    """KITTI figures of every sequence and their mean: ``{"t_rel", "r_rel", "per_sequence":
    {name: kitti_metrics(...)}}``. A sequence whose estimate is not finite scores NaN (with
    an ``error`` entry) instead of raising. The model is put back into training mode."""
    was_training = model.training
    model.eval()
    per = {}
    try:
        for seq in sequences:
            est = estimate_trajectory(model, seq, batch_size, device, amp)
            gt = np.linalg.inv(seq.poses[0]) @ seq.poses
            if not np.all(np.isfinite(est)):
                per[seq.name] = {"t_rel": math.nan, "r_rel": math.nan,
                                 "error": "non-finite estimated poses"}
                continue
            per[seq.name] = kitti_metrics(gt, est)
    finally:
        model.train(was_training)
    t = [m["t_rel"] for m in per.values()]
    r = [m["r_rel"] for m in per.values()]
    return {"t_rel": float(np.mean(t)) if t else math.nan,
            "r_rel": float(np.mean(r)) if r else math.nan, "per_sequence": per}
