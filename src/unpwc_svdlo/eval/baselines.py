"""Model-based baselines (the paper's ICP-po2po, ICP-po2pl and GICP rows): frame-to-frame
registration of voxel-downsampled scans with a constant-velocity initial guess. po2po and
po2pl are built on our kernels (voxel_mean, knn, estimate_normals, p2pl_solve) and a Kabsch
solve; GICP goes through small_gicp, and KISS-ICP (a scan-to-map odometry, reported as a
reference, not one of the paper's rows) through kiss-icp: both optional extras."""

from __future__ import annotations

import time

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data.deskew import sweep_times
from unpwc_svdlo.registration import METHODS, IcpConfig, icp

__all__ = ["ALL_METHODS", "METHODS", "IcpConfig", "icp", "run_icp_odometry", "run_kiss_icp"]

ALL_METHODS = METHODS + ("kiss_icp",)


def _prepare(scan: np.ndarray, cfg: IcpConfig) -> torch.Tensor:
    """Drop the lowest points (mostly ground, which holds point-to-point ICP in place), then
    voxel means."""
    pts = np.ascontiguousarray(scan[:, :3], dtype=np.float32)
    if cfg.drop_lowest > 0:
        keep = np.argsort(pts[:, 2], kind="stable")[int(len(pts) * cfg.drop_lowest):]
        pts = pts[np.sort(keep)]
    centres, _, _ = ops.voxel_mean(torch.from_numpy(pts), cfg.voxel_size)
    return centres.contiguous()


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
                 drop_lowest: float = 0.0, threads: int = 0, sparse: bool = False):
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
    ``threads=1`` is the reproducible choice for scoring. ``sparse``: register the frame's
    first downsampling (voxel/2) instead of KISS-ICP's second, coarser one (voxel x 1.5),
    the configuration its maintainers give for 16- and 32-beam sensors, on which the double
    downsampling leaves too few points (kiss-icp issues 128, 239, 240).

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
    if sparse:
        class _SingleDownsample(KissICP):
            def voxelize(self, iframe):
                _, frame_downsample = super().voxelize(iframe)
                return frame_downsample, frame_downsample

        odo = _SingleDownsample(cfg)
    else:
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
