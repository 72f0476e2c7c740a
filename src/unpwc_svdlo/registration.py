"""Scan registration on our kernels: point-to-point and point-to-plane ICP (``knn``,
``estimate_normals``, ``p2pl_solve``, a Kabsch solve) and GICP through small_gicp (an
optional extra). The hybrid mode's refinement (:mod:`unpwc_svdlo.localmap`) and the
classical baselines (:mod:`unpwc_svdlo.eval.baselines`) both register with :func:`icp`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo._device import to_device
from unpwc_svdlo.geometry import kabsch, pose_from_x

__all__ = ["METHODS", "IcpConfig", "RadiusIndex", "icp", "to_device"]

METHODS = ("po2po", "po2pl", "gicp")


@dataclass
class IcpConfig:
    """Settings of :func:`icp` (and of the frame-to-frame baselines, which also use
    ``voxel_size`` and ``drop_lowest`` to prepare each scan)."""

    voxel_size: float = 0.3
    drop_lowest: float = 0.0          # fraction of points dropped by height (the paper's U)
    max_correspondence: float = 0.5   # m
    max_iterations: int = 50
    tolerance: float = 1e-6           # stop when the update is smaller (rad and m)
    normal_k: int = 16
    # po2pl only: a Geman-McClure kernel of this scale (m) on the point-to-plane residual
    # (row weights (s^2 / (s^2 + r^2))^2, iteratively reweighted); None: every
    # correspondence within max_correspondence counts fully.
    kernel: float | None = None

    def __post_init__(self):
        if self.kernel is not None and not self.kernel > 0:
            raise ValueError(f"IcpConfig: kernel must be positive or None, got {self.kernel}")


class RadiusIndex:
    """The nearest point of a fixed cloud within a radius, on a grid of cells as wide as the
    radius: a point within ``radius`` of a query lies in the query's cell or one of its 26
    neighbours, so the answer is exact (the same as ``knn`` with k=1 and the distance test,
    ties to the lower index).

    Built from the cloud's points sorted by their cells' keys (torch ops on the cloud's
    device, no host synchronisation); a query is one kernel (``radius_nearest``,
    csrc/radius/radius_core.h: per query a binary search of each neighbouring column of
    cells, then the distances to their points), so ICP on CUDA runs its iterations without
    the brute-force scan of ``knn``, whose cost grows with both clouds, and without waiting
    for the device.
    """

    def __init__(self, points: torch.Tensor, radius: float):
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise ValueError(f"RadiusIndex: points must be (M, 3) with M > 0, got "
                             f"{tuple(points.shape)}")
        if not points.is_floating_point():
            raise TypeError(f"RadiusIndex: points must be float32 or float64, got "
                            f"{points.dtype}")
        if not (radius > 0 and radius < float("inf")):
            raise ValueError(f"RadiusIndex: radius must be positive and finite, got {radius}")
        self.points, self.radius = points, float(radius)
        # A margin cell below the cloud, so that every neighbour of an occupied cell has
        # non-negative coordinates. The cells as the kernel computes a query's:
        # floor((p - origin) * inv), inv = 1 / radius rounded to the points' dtype.
        self.origin = (points.min(0).values - self.radius).contiguous()
        cells = torch.floor((points - self.origin) * (1.0 / self.radius)).long()
        self.dims = (cells.max(0).values + 2).contiguous()
        key = (cells[:, 0] * self.dims[1] + cells[:, 1]) * self.dims[2] + cells[:, 2]
        self.keys, self.order = torch.sort(key)
        self.sorted_points = points[self.order].contiguous()

    def nearest(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For queries (N, 3) of the cloud's dtype and device: the squared distance (N,) to
        the nearest point closer than the radius (inf where there is none) and its index
        (N,) into the cloud (0 there)."""
        return torch.ops.unpwc_svdlo.radius_nearest(
            query.contiguous(), self.sorted_points, self.keys, self.order, self.origin,
            self.dims, self.radius)


def _gicp(src: torch.Tensor, tgt: torch.Tensor, init: np.ndarray, cfg: IcpConfig) -> np.ndarray:
    """Generalized ICP through small_gicp (an optional extra: ``pip install small_gicp``)."""
    try:
        import small_gicp
    except ImportError as err:
        raise ImportError("the gicp baseline needs small_gicp: pip install small_gicp") from err
    res = small_gicp.align(tgt.double().numpy(), src.double().numpy(),
                           np.asarray(init, dtype=np.float64), registration_type="GICP",
                           downsampling_resolution=cfg.voxel_size,
                           max_correspondence_distance=cfg.max_correspondence,
                           max_iterations=cfg.max_iterations, num_threads=torch.get_num_threads())
    return np.asarray(res.T_target_source)


def icp(src: torch.Tensor, tgt: torch.Tensor, init: np.ndarray, method: str,
        cfg: IcpConfig, tgt_normals: torch.Tensor | None = None,
        index: "RadiusIndex | None" = None) -> np.ndarray:
    """The (4, 4) transform mapping src (N, 3) onto tgt (M, 3), refined from ``init``.

    Runs on the clouds' device. Correspondences are each moved source point's nearest
    target point closer than ``cfg.max_correspondence``, from a :class:`RadiusIndex` of the
    target (the neighbours of ``ops.knn`` with the distance test, bit for bit, without a
    search of the whole target per point); ``index``: that index, built once by the caller
    (``RadiusIndex(tgt, cfg.max_correspondence)``) for a target registered against more
    than once."""
    if method not in METHODS:
        raise ValueError(f"icp: method must be one of {METHODS}, got {method!r}")
    if method == "gicp":
        return _gicp(src, tgt, init, cfg)
    if src.device != tgt.device:
        raise ValueError(f"icp: src and tgt must be on one device, got {src.device} and "
                         f"{tgt.device}")
    if method == "po2pl" and tgt_normals is None:
        tgt_normals = ops.estimate_normals(tgt[None], min(cfg.normal_k, tgt.shape[0]))[0]
    dev = src.device
    # The pose and its updates stay on the CPU in float64 (one small read-back a step: the
    # 6-vector, or the Kabsch pose, with the count of correspondences); the clouds stay on
    # their device. Correspondences enter the solve as 0/1 row weights, not as a selection,
    # so that no step waits for the device to learn how many there are.
    pose = torch.from_numpy(np.asarray(init, dtype=np.float64))
    src64 = src.double()
    if index is None:
        index = RadiusIndex(tgt, cfg.max_correspondence)
    elif index.points is not tgt or index.radius != float(cfg.max_correspondence):
        raise ValueError("icp: index must be a RadiusIndex of tgt with radius "
                         "cfg.max_correspondence")
    r2 = cfg.max_correspondence ** 2
    for _ in range(cfg.max_iterations):
        p = to_device(pose, dev)               # one copy of the pose a step
        moved = (src64 @ p[:3, :3].T + p[:3, 3]).to(tgt.dtype)
        d, nn = index.nearest(moved)
        w = (d < r2).to(moved.dtype)
        count = w.sum().double()[None]
        q = tgt[nn]
        if method == "po2pl":
            n = tgt_normals[nn]
            if cfg.kernel is not None:
                r = ((q - moved) * n).sum(-1).square()
                w = w * (cfg.kernel ** 2 / (cfg.kernel ** 2 + r)).square()
            x, _ = ops.p2pl_solve(moved[None], q[None], n[None], w[None])
            got = torch.cat([x[0].double(), count]).cpu()
            if got[6] < 6:
                break
            d_rot, d_t = pose_from_x(got[None, :6])
            step = float(got[:6].abs().max())
        else:
            d_rot, d_t = kabsch(moved[None].double(), q[None].double(), w[None].double())
            got = torch.cat([d_rot.flatten(), d_t.flatten(), count]).cpu()
            if got[12] < 6:
                break
            d_rot, d_t = got[:9].reshape(1, 3, 3), got[9:12].reshape(1, 3)
            step = float((d_rot[0] - torch.eye(3, dtype=torch.float64)).abs().max() +
                         d_t.abs().max())
        delta = torch.eye(4, dtype=torch.float64)
        delta[:3, :3], delta[:3, 3] = d_rot[0], d_t[0]
        pose = delta @ pose
        if step < cfg.tolerance:
            break
    return pose.numpy()
