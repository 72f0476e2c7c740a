"""What :class:`~unpwc_svdlo.Odometry` returns: per-frame information and trajectories."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from unpwc_svdlo.data.poses import write_kitti_poses, write_tum_poses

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

    def save_kitti(self, path) -> None:
        """Write the poses as a KITTI pose file (lidar frame, 12 numbers a line)."""
        write_kitti_poses(path, self._numpy())

    def save_tum(self, path) -> None:
        """Write ``timestamp tx ty tz qx qy qz qw`` lines (TUM format)."""
        write_tum_poses(path, self.timestamps, self._numpy())
