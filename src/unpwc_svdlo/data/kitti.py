"""The KITTI odometry layout.

```
root/sequences/XX/velodyne/000000.bin ...   scans, x y z reflectance float32
root/sequences/XX/calib.txt                  'P0: 12 numbers' .. 'Tr: 12 numbers' (velo -> cam0)
root/sequences/XX/times.txt                  one timestamp (s) a scan
root/poses/XX.txt                            one 3x4 cam0 pose a scan (00-10 only)
```

The ground truth gives the pose of the left grey camera (cam0) of each frame in the
cam0 frame of frame 0. ``Tr`` maps lidar points into cam0, so the lidar poses are
``Tr^-1 @ P @ Tr``: the motion of the lidar in the lidar frame of frame 0.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.base import ScanList, read_times
from unpwc_svdlo.data.poses import calibration, parse_numbers, read_kitti_poses

__all__ = ["KittiSequence", "read_calib", "seq_name"]


def seq_name(seq: str | int) -> str:
    """``3`` -> ``'03'``; a string is kept as given."""
    if isinstance(seq, (int, np.integer)) and not isinstance(seq, bool):
        return f"{int(seq):02d}"
    return str(seq)


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A KITTI ``calib.txt`` as ``{key: (3, 4) array}``; ``Tr`` must be there."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no calib.txt")
    out = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise ValueError(f"{path}: line {n} is not 'KEY: numbers'")
        out[key.strip()] = np.reshape(parse_numbers(path, rest, n, 12), (3, 4))
    if "Tr" not in out:
        raise ValueError(f"{path}: no 'Tr:' line (the velodyne -> cam0 transform)")
    return out


class KittiSequence(ScanList):
    """One KITTI odometry sequence, e.g. ``KittiSequence("/data/kitti", "00")``.

    ``poses_cam`` (K, 4, 4) as in ``poses/XX.txt``; ``poses`` (K, 4, 4) in the lidar
    frame; both ``None`` when the pose file is absent (sequences 11-21). Without
    ``times.txt`` the timestamps are ``0.1 * i``.
    """

    def __init__(self, root: str | os.PathLike, seq: str | int):
        self.root = Path(root)
        self.name = seq_name(seq)
        self.path = self.root / "sequences" / self.name
        velo = self.path / "velodyne"
        if not velo.is_dir():
            raise FileNotFoundError(f"{velo}: no such folder (expected the KITTI layout "
                                    "root/sequences/XX/velodyne/*.bin)")
        self.files = sorted(p for p in velo.iterdir() if p.suffix.lower() == ".bin")
        if not self.files:
            raise ValueError(f"{velo}: no .bin scans")
        calib = read_calib(self.path / "calib.txt")
        self.calib = calib
        self.Tr = calibration(calib["Tr"])
        if abs(np.linalg.det(self.Tr[:3, :3]) - 1.0) > 1e-3:
            raise ValueError(f"{self.path / 'calib.txt'}: Tr is not a rigid transform "
                             f"(det of its rotation {np.linalg.det(self.Tr[:3, :3]):.4f})")
        times = self.path / "times.txt"
        self.timestamps = (read_times(times) if times.is_file()
                           else 0.1 * np.arange(len(self.files), dtype=np.float64))
        pose_file = self.root / "poses" / f"{self.name}.txt"
        if pose_file.is_file():
            self.poses_cam = read_kitti_poses(pose_file)
            self.poses = np.linalg.inv(self.Tr) @ self.poses_cam @ self.Tr
        else:
            self.poses_cam = None
            self.poses = None
        self._check_counts(self.path)
