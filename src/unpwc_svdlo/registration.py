"""Scan registration on our kernels: point-to-point and point-to-plane ICP (``knn``,
``estimate_normals``, ``p2pl_solve``, a Kabsch solve) and GICP through small_gicp (an
optional extra). The hybrid mode's refinement (:mod:`unpwc_svdlo.localmap`) and the
classical baselines (:mod:`unpwc_svdlo.eval.baselines`) both register with :func:`icp`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.geometry import kabsch, pose_from_x

__all__ = ["METHODS", "IcpConfig", "icp"]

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
    """The (4, 4) transform mapping src (N, 3) onto tgt (M, 3), refined from ``init``."""
    if method not in METHODS:
        raise ValueError(f"icp: method must be one of {METHODS}, got {method!r}")
    if method == "gicp":
        return _gicp(src, tgt, init, cfg)
    if method == "po2pl" and tgt_normals is None:
        tgt_normals = ops.estimate_normals(tgt[None], min(cfg.normal_k, tgt.shape[0]))[0]
    pose = torch.from_numpy(np.asarray(init, dtype=np.float64))
    src64 = src.double()
    for _ in range(cfg.max_iterations):
        moved = (src64 @ pose[:3, :3].T + pose[:3, 3]).float()
        d, nn = ops.knn(moved[None], tgt[None], 1)
        keep = d[0, :, 0] < cfg.max_correspondence ** 2
        if int(keep.sum()) < 6:
            break
        m, q = moved[keep][None], tgt[nn[0, keep, 0]][None]
        if method == "po2pl":
            x, _ = ops.p2pl_solve(m, q, tgt_normals[nn[0, keep, 0]][None])
            d_rot, d_t = pose_from_x(x.double())
            step = float(x.abs().max())
        else:
            d_rot, d_t = kabsch(m.double(), q.double())
            step = float((d_rot[0] - torch.eye(3, dtype=torch.float64)).abs().max() +
                         d_t.abs().max())
        delta = torch.eye(4, dtype=torch.float64)
        delta[:3, :3], delta[:3, 3] = d_rot[0], d_t[0]
        pose = delta @ pose
        if step < cfg.tolerance:
            break
    return pose.numpy()
