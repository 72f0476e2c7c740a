"""The paper's unsupervised loss: point-to-plane ICP residuals of every level's pose.

For each level i that has a pose, each source point s of frame k's loss cloud is moved by
``(R_i, T_i)``; its match s' is the nearest neighbour of the moved point in frame k+1's loss
cloud and n' the target normal there; the residual is ``|(R_i s + T_i - s') . n'|``. No
ground truth is involved.

Loss clouds (RANSAC ground removal + voxel means, :func:`unpwc_svdlo.data.prepare_for_loss`)
have a different size in every frame. A batch holds them padded to the longest: padding
repeats the cloud's last point (and its normal), and a (B, M) mask marks the real points.
Repeated target points change no nearest neighbour (a copy sits exactly on a real point with
that point's normal); padded source points are masked out of the mean.

Reduction (see docs/training.md): the residuals of one sample are averaged over its valid
source points, the samples are averaged over the batch, and the levels are summed, as the
paper's outer sum over i = 0..3.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from unpwc_svdlo import ops
from unpwc_svdlo._device import to_device

__all__ = ["LossResult", "loss_normals", "pad_clouds", "point_to_plane_residuals",
           "unsupervised_loss"]


def loss_normals(points: torch.Tensor, k: int = 16) -> torch.Tensor:
    """Unit normals (M, 3) of one loss cloud (M, 3), by plane fitting on min(k, M)
    neighbours (oriented toward the sensor). Needs M >= 3."""
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"loss_normals: points must have shape (M, 3), got "
                         f"{tuple(points.shape)}")
    m = points.shape[0]
    if m < 3:
        raise ValueError(f"loss_normals: a loss cloud needs at least 3 points for normals, "
                         f"got {m}")
    if k < 3:
        raise ValueError(f"loss_normals: k must be >= 3, got {k}")
    return ops.estimate_normals(points[None].contiguous(), min(k, m))[0]


def pad_clouds(clouds: list[torch.Tensor], *others: list[torch.Tensor]):
    """Pad clouds of different sizes into one batch.

    Args:
        clouds: B tensors (M_b, C), M_b >= 1.
        others: further lists of B tensors (M_b, C') padded the same way (e.g. normals).

    Returns:
        ``(padded, *padded_others, mask)``: (B, M, C) tensors with M = max M_b, each row
        past M_b a copy of row M_b - 1, and the (B, M) bool mask of real rows.
    """
    if not clouds:
        raise ValueError("pad_clouds: no clouds given")
    for o in others:
        if len(o) != len(clouds):
            raise ValueError("pad_clouds: every list must hold one tensor per cloud")
    sizes = [c.shape[0] for c in clouds]
    if min(sizes) < 1:
        raise ValueError("pad_clouds: an empty cloud cannot be padded")
    m = max(sizes)
    device = clouds[0].device
    lengths = to_device(torch.tensor(sizes), device)
    rows = torch.arange(m, device=device)
    mask = rows[None, :] < lengths[:, None]
    out = []
    for group in (clouds, *others):
        padded = []
        for t, n in zip(group, sizes):
            if t.shape[0] != n:
                raise ValueError(f"pad_clouds: tensors of one sample differ in length "
                                 f"({t.shape[0]} vs {n})")
            padded.append(t[rows.clamp(max=n - 1)])
        out.append(torch.stack(padded))
    return (*out, mask)


def point_to_plane_residuals(R: torch.Tensor, T: torch.Tensor, src: torch.Tensor,
                             tgt: torch.Tensor, tgt_normals: torch.Tensor) -> torch.Tensor:
    """``|(R s + T - s') . n'|`` for every source point.

    Args:
        R: (B, 3, 3) rotations, T: (B, 3) translations mapping source into target.
        src: (B, M, 3) source points; tgt, tgt_normals: (B, N, 3) target points and normals.

    Returns:
        (B, M) residuals, computed in float32 (float64 inputs stay float64); differentiable
        with respect to R and T (the match is the nearest neighbour, a piecewise constant
        choice).
    """
    dtype = torch.float64 if R.dtype == torch.float64 else torch.float32
    R, T = R.to(dtype), T.to(dtype)
    src, tgt, tgt_normals = src.to(dtype), tgt.to(dtype), tgt_normals.to(dtype)
    moved = src @ R.transpose(1, 2) + T[:, None, :]
    _, idx = ops.knn(moved.detach().contiguous(), tgt.contiguous(), 1)
    gather = idx.expand(-1, -1, 3)
    match = torch.gather(tgt, 1, gather)
    normal = torch.gather(tgt_normals, 1, gather)
    return ((moved - match) * normal).sum(-1).abs()


@dataclass
class LossResult:
    """``total``: scalar, the sum of ``per_level``; ``per_level``: {level: scalar}."""

    total: torch.Tensor
    per_level: dict[int, torch.Tensor]


def unsupervised_loss(rotations: list[torch.Tensor], translations: list[torch.Tensor],
                      levels: list[int], src: torch.Tensor, tgt: torch.Tensor,
                      tgt_normals: torch.Tensor, src_mask: torch.Tensor | None = None
                      ) -> LossResult:
    """The paper's loss over every level that has a pose.

    Args:
        rotations, translations: per level (B, 3, 3) and (B, 3), as the network returns them.
        levels: the level index of each pose.
        src: (B, M, 3) padded source loss clouds (frame k); src_mask: (B, M) bool, True on
            real points (None: all real).
        tgt, tgt_normals: (B, N, 3) padded target loss clouds (frame k+1) and their normals
            (padding must repeat real points, as :func:`pad_clouds` does).

    Returns:
        :class:`LossResult`: per level, the mean over the batch of each sample's mean residual
        over its valid points; the total sums the levels.
    """
    if not (len(rotations) == len(translations) == len(levels)) or not levels:
        raise ValueError(f"unsupervised_loss: need one rotation, translation and level index "
                         f"per pose level, got {len(rotations)}, {len(translations)} and "
                         f"{len(levels)}")
    b, m = src.shape[:2]
    if src_mask is None:
        src_mask = torch.ones(b, m, dtype=torch.bool, device=src.device)
    if src_mask.shape != (b, m):
        raise ValueError(f"unsupervised_loss: src_mask must have shape {(b, m)}, got "
                         f"{tuple(src_mask.shape)}")
    count = src_mask.sum(1)
    if bool((count == 0).any()):
        raise ValueError("unsupervised_loss: a sample has no valid source point")
    per_level = {}
    for R, T, level in zip(rotations, translations, levels):
        res = point_to_plane_residuals(R, T, src, tgt, tgt_normals)
        per_sample = res.where(src_mask, 0.0).sum(1) / count.to(res.dtype)
        per_level[int(level)] = per_sample.mean()
    total = torch.stack(list(per_level.values())).sum()
    return LossResult(total, per_level)
