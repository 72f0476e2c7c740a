"""Apollo-SouthBay (Baidu; Lu et al., "L3-Net", CVPR 2019), one driving session.

Layout, as public loaders of the dataset read it (not checked against a download; none
can be made here):

```
Apollo-SouthBay/{MapData,TrainData,TestData}/<route>/<date>[/<part>]/
    pcds/1.pcd 2.pcd ...       one scan a frame, numbered (sorted numerically, not by name)
    poses/gt_poses.txt         one line a frame: index timestamp x y z qx qy qz qw
```

``index`` names the ``.pcd`` of the frame (``<index>.pcd``); ``x y z`` and the unit
quaternion ``qx qy qz qw`` (scalar last) give the pose of the lidar in the world (UTM-like,
large coordinates), the scans being in the lidar frame. Sources: the README tree and pose
parser of the ApolloSouthBay handlers in public LiDAR place-recognition code (a 9-column
check on gt_poses.txt, numeric sort of ``pcds/``); some copies name the files ``000000.pcd``,
which the numeric sort also covers. Uncertain: whether ``index`` starts at 0 or 1 (both are
accepted: frames are matched by index when the indices are exactly the file numbers, else
by order when the counts agree) and the PCD field types (any SIZE/TYPE is read).

``poses`` are the lidar poses as given; ``Tr`` is the identity and ``poses_cam`` equals
``poses`` (no camera frame is involved). Without the pose file ``poses`` is ``None``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.base import ScanList
from unpwc_svdlo.data.poses import parse_numbers, quat_to_matrix

__all__ = ["ApolloSouthBaySequence", "quat_to_matrix", "read_apollo_poses"]


def read_apollo_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``gt_poses.txt`` -> (indices (K,) int64, timestamps (K,) float64, poses (K, 4, 4))."""
    path = Path(path)
    rows = [parse_numbers(path, ln, n, 9)
            for n, ln in enumerate(path.read_text().splitlines(), 1) if ln.strip()]
    arr = np.array(rows, dtype=np.float64).reshape(-1, 9)
    if np.any(arr[:, 0] != np.round(arr[:, 0])):
        raise ValueError(f"{path}: the first column (frame index) is not integral")
    norms = np.linalg.norm(arr[:, 5:9], axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        k = int(np.argmax(np.abs(norms - 1.0)))
        raise ValueError(f"{path}: quaternion on data row {k + 1} has norm {norms[k]:.6f}, "
                         "not 1")
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, :3] = quat_to_matrix(arr[:, 5:9])
    poses[:, :3, 3] = arr[:, 2:5]
    return arr[:, 0].astype(np.int64), arr[:, 1].copy(), poses


class ApolloSouthBaySequence(ScanList):
    """One session folder holding ``pcds/`` and ``poses/gt_poses.txt``."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        pcds = self.path / "pcds"
        if not pcds.is_dir():
            raise FileNotFoundError(f"{pcds}: no such folder (expected an Apollo-SouthBay "
                                    "session with pcds/ and poses/gt_poses.txt)")
        files = [p for p in pcds.iterdir() if p.suffix.lower() == ".pcd"]
        try:
            files.sort(key=lambda p: int(p.stem))
        except ValueError:
            raise ValueError(f"{pcds}: scan names must be frame numbers like 1.pcd") from None
        if not files:
            raise ValueError(f"{pcds}: no .pcd scans")
        self.files = files
        self.name = "/".join(self.path.parts[-2:])
        self.Tr = np.eye(4)
        gt = self.path / "poses" / "gt_poses.txt"
        if not gt.is_file():
            self.poses = self.poses_cam = None
            self.timestamps = 0.1 * np.arange(len(files), dtype=np.float64)
            return
        idx, times, poses = read_apollo_poses(gt)
        numbers = np.array([int(p.stem) for p in files])
        if len(idx) == len(files) and np.array_equal(np.sort(idx), numbers):
            order = np.argsort(idx)
        elif len(idx) == len(files):
            order = np.arange(len(idx))
        else:
            raise ValueError(f"{gt}: {len(idx)} poses for {len(files)} scans in {pcds}")
        self.timestamps = times[order]
        self.poses = poses[order]
        self.poses_cam = self.poses
        self._check_counts(self.path)
