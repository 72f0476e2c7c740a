"""Scan registration on our kernels: point-to-point and point-to-plane ICP (``knn``,
``estimate_normals``, ``p2pl_solve``, a Kabsch solve) and GICP through small_gicp (an
optional extra). The hybrid mode's refinement (:mod:`unpwc_svdlo.localmap`) and the
classical baselines (:mod:`unpwc_svdlo.eval.baselines`) both register with :func:`icp`."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.geometry import kabsch, pose_from_x

__all__ = ["METHODS", "IcpConfig", "RadiusIndex", "icp"]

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


@functools.lru_cache(maxsize=None)
def _cell_offsets(device: torch.device) -> torch.Tensor:
    """The (27, 3) offsets from a grid cell to itself and its 26 neighbours, on ``device``."""
    grid = torch.meshgrid(*(torch.arange(-1, 2),) * 3, indexing="ij")
    return torch.stack(grid, -1).reshape(27, 3).to(device)


class RadiusIndex:
    """The nearest point of a fixed cloud within a radius, on a grid of cells as wide as the
    radius: a point within ``radius`` of a query lies in the query's cell or one of its 26
    neighbours, so the answer is exact (the same as ``knn`` with k=1 and the distance test).

    Built from the cloud's points sorted by cell (one sort, one sync for the cell count); a
    query is a few tensor operations on the cloud's device with no host synchronisation, so
    ICP on CUDA runs its iterations without the brute-force scan of ``knn``, whose cost grows
    with both clouds. Memory of a query: ``27 * densest cell`` candidates a query point,
    taken in chunks of queries.
    """

    CHUNK = 1 << 23      # candidates at a time (query points x 27 x densest cell)

    def __init__(self, points: torch.Tensor, radius: float):
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise ValueError(f"RadiusIndex: points must be (M, 3) with M > 0, got "
                             f"{tuple(points.shape)}")
        if not radius > 0:
            raise ValueError(f"RadiusIndex: radius must be positive, got {radius}")
        self.points, self.radius = points, float(radius)
        # A margin cell below the cloud, so that every neighbour of an occupied cell has
        # non-negative coordinates; cells of queries beyond the grid may share a key with
        # an occupied cell, which only adds candidates that the distance test drops.
        self.origin = points.min(0).values - self.radius
        cells = torch.floor((points - self.origin) / self.radius).long()
        self.dims = cells.max(0).values + 2
        key, self.order = torch.sort(self._key(cells))
        self.keys, self.counts = torch.unique_consecutive(key, return_counts=True)
        self.starts = torch.cumsum(self.counts, 0) - self.counts
        self.densest = int(self.counts.max())
        self.slots = torch.arange(self.densest, device=points.device)
        self.offsets = _cell_offsets(points.device)

    def _key(self, cells: torch.Tensor) -> torch.Tensor:
        return (cells[..., 0] * self.dims[1] + cells[..., 1]) * self.dims[2] + cells[..., 2]

    def nearest(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For queries (N, 3): the squared distance (N,) to the nearest point closer than the
        radius (inf where there is none) and its index (N,) into the cloud (0 there)."""
        size = max(1, self.CHUNK // (27 * self.densest))
        parts = [self._nearest(query[a:a + size]) for a in range(0, query.shape[0], size)]
        if not parts:
            return (query.new_zeros(0), torch.zeros(0, dtype=torch.long, device=query.device))
        if len(parts) == 1:
            return parts[0]
        return torch.cat([d for d, _ in parts]), torch.cat([i for _, i in parts])

    def _nearest(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cell = torch.floor((query - self.origin) / self.radius).long()
        key = self._key(cell[:, None, :] + self.offsets)                # (n, 27)
        pos = torch.searchsorted(self.keys, key).clamp_(max=self.keys.shape[0] - 1)
        count = torch.where(self.keys[pos] == key, self.counts[pos], 0)
        valid = self.slots < count[..., None]                           # (n, 27, densest)
        idx = self.order[torch.where(valid, self.starts[pos][..., None] + self.slots, 0)]
        d2 = (self.points[idx] - query[:, None, None, :]).square().sum(-1)
        d2 = torch.where(valid & (d2 < self.radius ** 2), d2, torch.inf).flatten(1)
        best, arg = d2.min(1)
        found = torch.isfinite(best)
        return best, torch.where(found, idx.flatten(1).gather(1, arg[:, None])[:, 0], 0)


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
        cfg: IcpConfig, tgt_normals: torch.Tensor | None = None) -> np.ndarray:
    """The (4, 4) transform mapping src (N, 3) onto tgt (M, 3), refined from ``init``.

    Runs on the clouds' device. Correspondences are each moved source point's nearest
    target point closer than ``cfg.max_correspondence``: from ``ops.knn`` on the CPU, from a
    :class:`RadiusIndex` of the target on CUDA (the same neighbours, without a scan of the
    whole target per point)."""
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
    # The pose and its updates stay on the CPU in float64 (a 6-vector a step comes back);
    # the clouds stay on their device.
    pose = torch.from_numpy(np.asarray(init, dtype=np.float64))
    src64 = src.double()
    index = RadiusIndex(tgt, cfg.max_correspondence) if tgt.is_cuda else None
    for _ in range(cfg.max_iterations):
        p = pose.to(dev)                       # one copy of the pose a step
        moved = (src64 @ p[:3, :3].T + p[:3, 3]).float()
        if index is None:
            d, nn = ops.knn(moved[None], tgt[None], 1)
            d, nn = d[0, :, 0], nn[0, :, 0]
        else:
            d, nn = index.nearest(moved)
        sel = torch.nonzero(d < cfg.max_correspondence ** 2)[:, 0]
        if sel.shape[0] < 6:
            break
        m, pick = moved[sel][None], nn[sel]
        q = tgt[pick][None]
        if method == "po2pl":
            n = tgt_normals[pick][None]
            w = None
            if cfg.kernel is not None:
                r2 = ((q - m) * n).sum(-1).square()
                w = (cfg.kernel ** 2 / (cfg.kernel ** 2 + r2)).square()
            x, _ = ops.p2pl_solve(m, q, n, w)
            x = x.double().cpu()
            d_rot, d_t = pose_from_x(x)
            step = float(x.abs().max())
        else:
            d_rot, d_t = (r.cpu() for r in kabsch(m.double(), q.double()))
            step = float((d_rot[0] - torch.eye(3, dtype=torch.float64)).abs().max() +
                         d_t.abs().max())
        delta = torch.eye(4, dtype=torch.float64)
        delta[:3, :3], delta[:3, 3] = d_rot[0], d_t[0]
        pose = delta @ pose
        if step < cfg.tolerance:
            break
    return pose.numpy()
