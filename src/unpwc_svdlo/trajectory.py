"""What :class:`~unpwc_svdlo.Odometry` returns: per-frame information and trajectories."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from unpwc_svdlo.data.poses import write_kitti_cam0_poses, write_kitti_poses, write_tum_poses

__all__ = ["FrameInfo", "Trajectory"]


@dataclass
class FrameInfo:
    """What the last :meth:`Odometry.step` found: the frame's index, seconds taken,
    degeneracy score (NaN without a solve: the first frame, skipped frames), flag, whether it
    was skipped (constant-velocity guess) and why."""

    index: int
    runtime: float
    score: float = float("nan")
    degenerate: bool = False
    skipped: bool = False
    reason: str = ""


@dataclass
class Trajectory:
    """Poses (K, 4, 4) float64 of every frame in the first frame's lidar frame (numpy or
    torch, as the scans were), with per-frame numpy arrays (K,): ``timestamps`` (s),
    ``runtime`` (s), degeneracy ``score``, ``degenerate`` and ``skipped`` flags.
    ``partial``: the run stopped early and these are the frames done before it stopped."""

    poses: np.ndarray | torch.Tensor
    timestamps: np.ndarray
    runtime: np.ndarray
    score: np.ndarray
    degenerate: np.ndarray
    skipped: np.ndarray
    reasons: dict = field(default_factory=dict)   # frame index -> why it was skipped
    partial: bool = False

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def skipped_frames(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(self.skipped)]

    def _numpy(self) -> np.ndarray:
        p = self.poses
        return p.detach().cpu().numpy() if isinstance(p, torch.Tensor) else np.asarray(p)

    def save_kitti(self, path, frame: str = "lidar", tr=None) -> None:
        """Write the poses as a KITTI pose file (12 numbers a line) in ``frame``:
        ``"lidar"`` (the poses as they are, the first frame's lidar frame) or ``"cam0"`` (as
        KITTI's ground truth and ``unpwc-svdlo run``'s ``NAME.txt`` are), which needs ``tr``,
        the velo -> cam0 calibration (KITTI calib.txt's ``Tr``, (3, 4) or (4, 4);
        ``unpwc_svdlo.data.read_calib`` reads it)."""
        if frame == "lidar":
            if tr is not None:
                raise ValueError("save_kitti: tr is for frame='cam0'; lidar-frame poses need "
                                 "no calibration")
            write_kitti_poses(path, self._numpy())
        elif frame == "cam0":
            if tr is None:
                raise ValueError("save_kitti: frame='cam0' needs tr, the velo -> cam0 "
                                 "calibration (KITTI calib.txt's Tr)")
            write_kitti_cam0_poses(path, self._numpy(), tr)
        else:
            raise ValueError(f"save_kitti: frame must be 'lidar' or 'cam0', got {frame!r}")

    def save_tum(self, path) -> None:
        """Write ``timestamp tx ty tz qx qy qz qw`` lines (TUM format)."""
        write_tum_poses(path, self.timestamps, self._numpy())
