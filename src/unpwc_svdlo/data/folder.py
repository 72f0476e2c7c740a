"""A folder of scans in any supported format, read in sorted file-name order.

```
path/000.pcd, path/001.pcd ...   (.bin, .npy, .ply, .pcd; formats may be mixed)
path/times.txt                   optional (or beside the folder); else 0.1 s a frame
poses file                       optional, KITTI format (12 numbers a line), lidar frame
```

The poses are taken as lidar poses (there is no camera): ``Tr`` is the identity and
``poses_cam`` is the same array as ``poses``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.base import ScanList, read_times
from unpwc_svdlo.data.poses import read_kitti_poses
from unpwc_svdlo.data.scans import SCAN_SUFFIXES

__all__ = ["FolderSequence"]


class FolderSequence(ScanList):
    """``FolderSequence("scans/", poses="poses.txt")``; see the module docstring."""

    def __init__(self, path: str | os.PathLike, poses: str | os.PathLike | None = None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path}: no such folder of scans")
        self.name = self.path.name
        self.files = sorted((p for p in self.path.iterdir()
                             if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES),
                            key=lambda p: p.name)
        if not self.files:
            raise ValueError(f"{self.path}: no scans ({', '.join(SCAN_SUFFIXES)})")
        self.Tr = np.eye(4)
        times = next((t for t in (self.path / "times.txt", self.path.parent / "times.txt")
                      if t.is_file()), None)
        self.timestamps = (read_times(times) if times is not None
                           else 0.1 * np.arange(len(self.files), dtype=np.float64))
        self.poses = None if poses is None else read_kitti_poses(poses)
        self.poses_cam = self.poses
        self._check_counts(self.path)
