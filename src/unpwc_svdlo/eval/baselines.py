"""Model-based baselines (the paper's ICP-po2po, ICP-po2pl and GICP rows): frame-to-frame
registration of voxel-downsampled scans with a constant-velocity initial guess. po2po and
po2pl are built on our kernels (voxel_mean, knn, estimate_normals, p2pl_solve) and a Kabsch
solve; GICP goes through small_gicp, and KISS-ICP (a scan-to-map odometry, reported as a
reference, not one of the paper's rows) through kiss-icp: both optional extras."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data.deskew import sweep_times
from unpwc_svdlo.geometry import kabsch, pose_from_x

METHODS = ("po2po", "po2pl", "gicp")
ALL_METHODS = METHODS + ("kiss_icp",)


@dataclass
class IcpConfig:
    voxel_size: float = 0.3
    drop_lowest: float = 0.0          # fraction of points dropped by height (the paper's U)
    max_correspondence: float = 0.5   # m
    max_iterations: int = 50
    tolerance: float = 1e-6           # stop when the update is smaller (rad and m)
    normal_k: int = 16


def _prepare(scan: np.ndarray, cfg: IcpConfig) -> torch.Tensor:
    """Drop the lowest points (mostly ground, which holds point-to-point ICP in place), then
    voxel means."""
    pts = np.ascontiguousarray(scan[:, :3], dtype=np.float32)
    if cfg.drop_lowest > 0:
        keep = np.argsort(pts[:, 2], kind="stable")[int(len(pts) * cfg.drop_lowest):]
        pts = pts[np.sort(keep)]
    centres, _, _ = ops.voxel_mean(torch.from_numpy(pts), cfg.voxel_size)
    return centres.contiguous()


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


def run_icp_odometry(frames, method: str = "po2pl", cfg: IcpConfig | None = None):
    """Frame-to-frame ICP over an iterable of (N, >=3) scans.

    Returns ``(poses, seconds)``: (K, 4, 4) lidar-frame poses of every frame in the frame
    of the first (constant-velocity initial guess), and the seconds each frame took.
    """
    cfg = cfg or IcpConfig()
    poses, times = [np.eye(4)], [0.0]
    prev, motion = None, np.eye(4)    # motion: the last frame-to-frame transform k -> k+1
    for scan in frames:
        t0 = time.perf_counter()
        cur = _prepare(np.asarray(scan), cfg)
        if prev is not None:
            # T maps points of the previous frame into the current one; the sensor moved by
            # its inverse.
            t_k = icp(prev, cur, motion, method, cfg)
            motion = t_k
            poses.append(poses[-1] @ np.linalg.inv(t_k))
            times.append(time.perf_counter() - t0)
        prev = cur
    return np.stack(poses), np.asarray(times)


def run_kiss_icp(frames, max_range: float = 100.0, deskew: bool = False,
                 drop_lowest: float = 0.0, threads: int = 0):
    """KISS-ICP (Vizzo et al., 2023; ``pip install kiss-icp``, an optional extra) over an
    iterable of (N, >=3) scans, with its default adaptive configuration (the voxel size
    follows ``max_range``). ``deskew`` corrects each scan's sweep distortion with KISS-ICP's
    constant-velocity model, each point's time taken from its azimuth
    (:func:`sweep_times`); off by default, as KISS-ICP runs on KITTI's scans, which carry
    no per-point time. ``drop_lowest`` removes that fraction of each scan's lowest points
    first (the paper's U-drop; 0.5 is what the network sees). On the legacy simulator's flat
    ground the ring pattern of ground returns moves with the sensor, and point-to-point
    registration locks onto it at zero motion unless the ground is dropped
    (docs/results.md). ``threads``: KISS-ICP's worker threads (0: as many as it likes);
    its parallel reductions make runs with several threads differ from each other in the
    last bits, which a marginal registration can turn into a different trajectory, so
    ``threads=1`` is the reproducible choice for scoring.

    Returns ``(poses, seconds)`` as :func:`run_icp_odometry` does.
    """
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as err:
        raise ImportError("the kiss_icp baseline needs kiss-icp: pip install kiss-icp") from err
    cfg = KISSConfig()
    cfg.data.max_range, cfg.data.deskew = max_range, deskew
    cfg.mapping.voxel_size = max_range / 100.0
    cfg.registration.max_num_threads = int(threads)
    odo = KissICP(cfg)
    poses, times = [], []
    for scan in frames:
        t0 = time.perf_counter()
        pts = np.asarray(scan)[:, :3].astype(np.float64)
        if drop_lowest > 0:
            keep = np.argsort(pts[:, 2], kind="stable")[int(len(pts) * drop_lowest):]
            pts = pts[np.sort(keep)]
        odo.register_frame(pts, sweep_times(pts) if deskew else np.zeros(len(pts)))
        times.append(time.perf_counter() - t0)
        poses.append(np.array(odo.last_pose, dtype=np.float64))
    poses = np.stack(poses)
    poses = np.linalg.inv(poses[0]) @ poses      # in the first frame's lidar frame
    times[0] = 0.0
    return poses, np.asarray(times)
