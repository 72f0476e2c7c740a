"""Preprocessing, as the paper's data-processing section and implementation details give it.

Network side (:func:`preprocess`): drop the U % lowest points by z (U = 50), voxel means with
cells of side D (0.3 m), fix the count to C0 (8192): with too many cells, the cells holding
the fewest points go first; with too few, existing points are repeated; then normals by
plane fitting (estimated on the distinct cell means, before any repetition).

Loss side (:func:`prepare_for_loss`): RANSAC ground-plane removal, then voxel downsampling.

Everything runs on the tensor's device through the kernel core (CPU or CUDA).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from unpwc_svdlo import ops


@dataclass
class PreprocessConfig:
    drop_lowest: float = 0.5       # U: the fraction of points dropped by height
    voxel_size: float = 0.3        # D, metres
    num_points: int = 8192         # C0
    normal_k: int = 16
    # Loss side: RANSAC ground removal (the paper's; False keeps the ground in the loss clouds),
    # then voxel downsampling.
    loss_remove_ground: bool = True
    ground_threshold: float = 0.2  # m from the plane counts as ground
    ransac_iterations: int = 64
    ransac_sample: int = 4096      # points scoring the hypotheses
    max_ground_tilt_deg: float = 20.0
    loss_voxel_size: float = 0.3
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.drop_lowest < 1.0:
            raise ValueError(f"PreprocessConfig: drop_lowest must be in [0, 1), got "
                             f"{self.drop_lowest}")
        if not self.voxel_size > 0 or not self.loss_voxel_size > 0:
            raise ValueError("PreprocessConfig: voxel sizes must be positive")
        if not isinstance(self.loss_remove_ground, bool):
            raise TypeError(f"PreprocessConfig: loss_remove_ground must be True or False, got "
                            f"{self.loss_remove_ground!r}")
        if self.num_points < max(3, self.normal_k):
            raise ValueError(f"PreprocessConfig: num_points must be >= max(3, normal_k), got "
                             f"{self.num_points}")


def _raw(scan, what: str) -> torch.Tensor:
    """The scan as an (N, >=3) tensor, float32 unless float64, without copying when it can."""
    if isinstance(scan, np.ndarray):
        scan = torch.from_numpy(np.ascontiguousarray(scan))
    if not isinstance(scan, torch.Tensor):
        raise TypeError(f"{what}: scan must be a numpy array or a torch tensor, got "
                        f"{type(scan).__name__}")
    if scan.dim() != 2 or scan.shape[1] < 3:
        raise ValueError(f"{what}: scan must have shape (N, >=3), got {tuple(scan.shape)}")
    return scan


def _as_points(scan, what: str) -> torch.Tensor:
    return _raw(scan, what)[:, :3].to(torch.float32).contiguous()


def drop_lowest(pts: torch.Tensor, fraction: float) -> torch.Tensor:
    """The xyz of the points without the ``fraction`` lowest by z, in their original order:
    exactly what a stable sort by z and dropping its first floor(N * fraction) entries keeps
    (:func:`unpwc_svdlo.ops.drop_lowest`: a selection, O(N), instead of a sort)."""
    return ops.drop_lowest(pts, int(pts.shape[0] * fraction))


def most_filled(counts: torch.Tensor, m: int) -> torch.Tensor:
    """Indices (ascending) of the m cells holding the most points, ties to the earlier cell:
    ``sort(argsort(-counts, stable=True)[:m])``, found by a count histogram in O(V) (the
    threshold count c: all cells above it, and the earliest of those at it)."""
    ge = torch.bincount(counts).flip(0).cumsum(0).flip(0)     # ge[c]: cells holding >= c
    c = int((ge >= m).nonzero()[-1])
    above = counts > c
    tied = counts == c
    keep = above | (tied & (tied.cumsum(0) <= m - int(above.sum())))
    return keep.nonzero()[:, 0]


def preprocess(scan, cfg: PreprocessConfig | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A raw scan (N, >=3) -> what the network eats: points (C0, 3) and unit normals (C0, 3),
    float32, on the scan's device."""
    cfg = cfg or PreprocessConfig()
    raw = _raw(scan, "preprocess")
    n = raw.shape[0]
    drop = int(n * cfg.drop_lowest)
    if n - drop < 3:
        raise ValueError(f"preprocess: {n} points leave fewer than 3 after dropping the lowest "
                         f"{cfg.drop_lowest:.0%}")
    try:   # on the CPU one C++ pass: xyz, finiteness and the U-drop together
        pts = ops.drop_lowest(raw.to(torch.float32), drop)
    except ValueError as err:
        raise ValueError(f"preprocess: scan has non-finite coordinates ({err})") from None
    try:
        centres, counts, _ = ops.voxel_mean(pts, cfg.voxel_size)
    except ValueError as err:   # the kernel checks finiteness on the way
        raise ValueError(f"preprocess: scan has non-finite coordinates ({err})") from None
    v = centres.shape[0]
    if v < 3:
        raise ValueError(f"preprocess: only {v} occupied voxels; a plane fit needs 3")
    k = min(cfg.normal_k, v)
    if v > cfg.num_points:
        # Keep the cells holding the most points (ties: the earlier cell), in cell order;
        # their normals still come from the neighbourhoods among all v cells.
        if counts.device.type == "cpu":
            pick = most_filled(counts, cfg.num_points)
        else:   # the same cells by two sorts (no host sync; the path run on GPUs so far)
            pick = torch.sort(torch.sort(-counts, stable=True).indices[:cfg.num_points]).values
        normals = ops.estimate_normals_at(centres[None], pick[None], k)[0]
        return centres[pick].contiguous(), normals
    normals = ops.estimate_normals(centres[None], k)[0]
    pick = torch.arange(cfg.num_points, device=centres.device) % v
    return centres[pick].contiguous(), normals[pick].contiguous()


def remove_ground(points: torch.Tensor, cfg: PreprocessConfig) -> torch.Tensor:
    """RANSAC plane fit among near-horizontal planes; returns the points farther than
    ``ground_threshold`` from it (all points when no plane is found)."""
    pts = points.to(torch.float64)
    n = pts.shape[0]
    if n < 3:
        return points
    g = torch.Generator(device="cpu").manual_seed(cfg.seed)
    sample = pts[torch.randint(0, n, (min(n, cfg.ransac_sample),), generator=g).to(pts.device)]
    tri = pts[torch.randint(0, n, (cfg.ransac_iterations, 3), generator=g).to(pts.device)]
    normal = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1)
    norm = normal.norm(dim=1, keepdim=True)
    normal = normal / norm.clamp(min=1e-12)
    normal = normal * torch.sign(normal[:, 2:3] + 1e-12)          # upward
    cos_tilt = np.cos(np.radians(cfg.max_ground_tilt_deg))
    valid = (norm[:, 0] > 1e-9) & (normal[:, 2] >= cos_tilt)
    if not bool(valid.any()):
        return points
    offset = (normal * tri[:, 0]).sum(1)
    dist = (sample @ normal.T - offset).abs()                     # (S, H)
    score = (dist < cfg.ground_threshold).sum(0).where(valid, torch.zeros_like(valid,
                                                                                 dtype=torch.long))
    best = int(torch.argmax(score))
    # Refine by least squares on the best hypothesis' inliers of the whole cloud.
    inl = (pts @ normal[best] - offset[best]).abs() < cfg.ground_threshold
    if int(inl.sum()) >= 3:
        q = pts[inl]
        centre = q.mean(0)
        _, _, vh = torch.linalg.svd(q - centre, full_matrices=False)
        nrm = vh[-1] * torch.sign(vh[-1, 2] + 1e-12)
        if float(nrm[2]) >= cos_tilt:
            normal_b, offset_b = nrm, float(nrm @ centre)
        else:
            normal_b, offset_b = normal[best], float(offset[best])
    else:
        normal_b, offset_b = normal[best], float(offset[best])
    keep = (pts @ normal_b - offset_b).abs() >= cfg.ground_threshold
    return points[keep]


def prepare_for_loss(scan, cfg: PreprocessConfig | None = None) -> torch.Tensor:
    """A raw scan -> the loss's cloud: RANSAC ground removal (unless
    ``cfg.loss_remove_ground`` is False), then voxel means, (M, 3)."""
    cfg = cfg or PreprocessConfig()
    pts = _as_points(scan, "prepare_for_loss")
    if not bool(torch.isfinite(pts).all()):
        raise ValueError("prepare_for_loss: scan has non-finite coordinates")
    if cfg.loss_remove_ground:
        pts = remove_ground(pts, cfg)
    if pts.shape[0] == 0:
        raise ValueError("prepare_for_loss: nothing is left after ground removal")
    centres, _, _ = ops.voxel_mean(pts.contiguous(), cfg.loss_voxel_size)
    return centres
