"""Validation: the trajectory of each validation sequence as :class:`~unpwc_svdlo.Odometry`
computes it (the network alone), scored with the KITTI metric.

The poses come from the odometry core (:class:`~unpwc_svdlo.estimator.Estimator`, the code
``Odometry(refine=None)`` runs): the same motions in float64, projected onto SE(3), with
the same constant-velocity guess for a pair whose network output is not finite. A
checkpoint's validation figure is therefore the figure a user gets from ``Odometry`` on the
same preprocessed clouds and batch size.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from unpwc_svdlo.estimator import Estimator, PreparedScan
from unpwc_svdlo.eval import kitti_metrics
from unpwc_svdlo.model.graphed import graphed_or_eager
from unpwc_svdlo.train.pairs import PreprocessedSequence

__all__ = ["estimate_trajectory", "validate"]


def estimate_trajectory(model: torch.nn.Module, seq: PreprocessedSequence, batch_size: int,
                        device: torch.device, passes: int = 1, with_skipped: bool = False):
    """(K, 4, 4) float64 sensor poses in the frame of frame 0 of the preprocessed ``seq``,
    through the odometry core, ``batch_size`` pairs a network call and ``passes`` network
    passes a pair. ``with_skipped``: also return the indices of the frames whose pair the
    network could not estimate (they got the constant-velocity guess)."""
    est = Estimator(graphed_or_eager(model, device, False), None, device, passes=passes)
    preps = [PreparedScan(seq.points[i].to(device, non_blocking=True),
                          seq.normals[i].to(device, non_blocking=True))
             for i in range(len(seq))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")           # skipped frames are counted instead
        poses, infos = est.trajectory(preps, batch_size)
    if with_skipped:
        return poses, [i.index for i in infos if i.skipped]
    return poses


def validate(model: torch.nn.Module, sequences: list[PreprocessedSequence], batch_size: int,
             device: torch.device) -> dict:
    """KITTI figures of every sequence and their mean: ``{"t_rel", "r_rel", "per_sequence":
    {name: kitti_metrics(...) with "skipped", the frames the network could not estimate}}``.
    The network runs in float32 in eval mode, as ``Odometry`` runs it, and is put back into
    its training mode after."""
    was_training = model.training
    model.eval()
    per = {}
    try:
        for seq in sequences:
            est, skipped = estimate_trajectory(model, seq, batch_size, device, with_skipped=True)
            gt = np.linalg.inv(seq.poses[0]) @ seq.poses
            per[seq.name] = dict(kitti_metrics(gt, est), skipped=len(skipped))
    finally:
        model.train(was_training)
    t = [m["t_rel"] for m in per.values()]
    r = [m["r_rel"] for m in per.values()]
    return {"t_rel": float(np.mean(t)) if t else math.nan,
            "r_rel": float(np.mean(r)) if r else math.nan, "per_sequence": per}
