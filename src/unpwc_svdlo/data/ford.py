"""Ford Campus Vision and Lidar Data Set (Pandey, McBride, Eustice, IJRR 2011).

Published layout of each of the two runs (``IJRR-Dataset-1``, ``IJRR-Dataset-2``): the
paper's data section and public loaders (pyLiDAR-SLAM's ``ford_dataset.py``) agree on
``SCANS/Scan0001.mat ...``, one MATLAB struct ``SCAN`` a Velodyne HDL-64E scan with
``XYZ`` (3 x N points, sensor frame), ``timestamp_laser`` and ``X_wv``, the 6-DoF vehicle
pose in the local world frame as ``x y z roll pitch yaw``. The Ford release also offers
the scans as ``.pcd``; which folder holds them could not be verified here.

``SCANS/*.mat`` are read with SciPy's MATLAB reader (``pip install scipy``; the optional
``ford`` extra), taking ``XYZ`` as the points (reflectance 0) and, unless a pose file is
given, ``X_wv`` and ``timestamp_laser`` of every scan as the poses and times (which reads
every file once when the sequence is opened). Otherwise the reader takes ``.pcd`` (or any
supported scan format) per frame:

```
<run>/PCD/*.pcd  or  <run>/SCANS/*.pcd     scans, sorted by file name
poses file (optional)                       one line a scan, either
    x y z roll pitch yaw                    (X_wv, exported from the SCAN structs)
    t x y z roll pitch yaw                  (the same with the laser timestamp first)
    12 numbers                              (a KITTI-format 3x4 matrix)
```

Angles in radians, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (the Smith-Self-Cheeseman
convention the Ford tools use; an assumption flagged here). ``X_wv`` is a vehicle pose;
pass ``Tr`` (lidar -> vehicle, (4, 4); identity by default, the real one is in the
release's ``PARAM.mat``) and ``poses`` becomes ``Tr^-1 @ X_wv @ Tr``, the lidar poses;
``poses_cam`` holds the vehicle poses as given. Timestamps: the 7-column file's first
column (Ford logs microseconds; values above 1e12 are taken as such and divided by 1e6),
else ``0.1 * i``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.base import ScanList
from unpwc_svdlo.data.poses import parse_numbers
from unpwc_svdlo.data.scans import SCAN_SUFFIXES

__all__ = ["FordCampusSequence", "rpy_to_matrix", "read_ford_poses"]


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """(..., 3) ``roll pitch yaw`` -> (..., 3, 3) rotations ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = np.moveaxis(np.asarray(rpy, dtype=np.float64), -1, 0)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ], axis=-1).reshape(np.shape(r) + (3, 3))


def read_ford_poses(path: str | os.PathLike) -> tuple[np.ndarray | None, np.ndarray]:
    """A pose file as above -> (timestamps (K,) or None, vehicle poses (K, 4, 4))."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such pose file")
    rows = [(n, parse_numbers(path, ln, n, None))
            for n, ln in enumerate(path.read_text().splitlines(), 1) if ln.strip()]
    widths = {len(r) for _, r in rows}
    if len(widths) > 1 or not widths <= {6, 7, 12}:
        raise ValueError(f"{path}: lines must all hold 6 (x y z roll pitch yaw), 7 (t and "
                         f"those) or 12 (KITTI) numbers; found {sorted(widths)}")
    arr = np.array([r for _, r in rows], dtype=np.float64)
    width = widths.pop() if widths else 6
    arr = arr.reshape(-1, width)
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    times = None
    if width == 12:
        poses[:, :3, :] = arr.reshape(-1, 3, 4)
    else:
        if width == 7:
            times = arr[:, 0] / (1e6 if np.all(np.abs(arr[:, 0]) > 1e12) else 1.0)
            arr = arr[:, 1:]
        poses[:, :3, :3] = rpy_to_matrix(arr[:, 3:6])
        poses[:, :3, 3] = arr[:, :3]
    return times, poses


class FordCampusSequence(ScanList):
    """``FordCampusSequence(".../IJRR-Dataset-1", poses="x_wv.txt", Tr=None)``."""

    def __init__(self, root: str | os.PathLike, poses: str | os.PathLike | None = None,
                 Tr: np.ndarray | None = None):
        self.root = Path(root)
        self.name = self.root.name
        self.files = []
        for sub in ("PCD", "SCANS"):
            d = self.root / sub
            if d.is_dir():
                self.files = sorted((p for p in d.iterdir()
                                     if p.suffix.lower() in SCAN_SUFFIXES), key=lambda p: p.name)
                if self.files:
                    break
        self._mat = False
        if not self.files:
            scans_dir = self.root / "SCANS"
            mats = sorted(scans_dir.glob("*.mat"), key=lambda p: p.name) \
                if scans_dir.is_dir() else []
            if not mats:
                raise FileNotFoundError(f"{self.root}: no scans under PCD/ or SCANS/")
            self.files, self._mat = mats, True
        self.Tr = np.eye(4) if Tr is None else np.asarray(Tr, dtype=np.float64)
        if self.Tr.shape != (4, 4):
            raise ValueError(f"Tr must be (4, 4), got {self.Tr.shape}")
        times = None
        if poses is None and self._mat:
            structs = [_load_scan_struct(f) for f in self.files]
            x_wv = np.stack([_field(st, "X_wv", f).reshape(-1)[:6] for st, f in
                             zip(structs, self.files)]).astype(np.float64)
            self.poses_cam = np.tile(np.eye(4), (len(x_wv), 1, 1))
            self.poses_cam[:, :3, :3] = rpy_to_matrix(x_wv[:, 3:6])
            self.poses_cam[:, :3, 3] = x_wv[:, :3]
            stamps = np.array([float(np.asarray(_field(st, "timestamp_laser", f)).reshape(-1)[0])
                               for st, f in zip(structs, self.files)])
            times = stamps / 1e6 if np.all(stamps > 1e12) else stamps
            self.poses = np.linalg.inv(self.Tr) @ self.poses_cam @ self.Tr
        elif poses is None:
            self.poses = self.poses_cam = None
        else:
            times, self.poses_cam = read_ford_poses(poses)
            self.poses = np.linalg.inv(self.Tr) @ self.poses_cam @ self.Tr
        self.timestamps = (times if times is not None
                           else 0.1 * np.arange(len(self.files), dtype=np.float64))
        self._check_counts(self.root)

    def _read(self, path: Path) -> np.ndarray:
        if not self._mat:
            return super()._read(path)
        xyz = np.asarray(_field(_load_scan_struct(path), "XYZ", path), dtype=np.float64)
        if xyz.ndim != 2 or 3 not in xyz.shape:
            raise ValueError(f"{path}: SCAN.XYZ must be 3 x N, got shape {xyz.shape}")
        xyz = xyz.T if xyz.shape[0] == 3 and xyz.shape[1] != 3 else xyz
        if not np.all(np.isfinite(xyz)):
            raise ValueError(f"{path}: SCAN.XYZ holds NaN or inf")
        return np.c_[xyz, np.zeros(len(xyz))].astype(np.float32)


def _load_scan_struct(path: Path):
    """The ``SCAN`` struct of a Ford ``ScanNNNN.mat`` (MATLAB v5/v7, through SciPy)."""
    try:
        from scipy.io import loadmat
    except ImportError as err:
        raise ImportError(f"{path}: reading Ford .mat scans needs SciPy "
                          "(pip install scipy, or the 'ford' extra)") from err
    with open(path, "rb") as f:
        if b"MATLAB 7.3" in f.read(128):
            raise ValueError(f"{path}: MATLAB v7.3 (HDF5) files are not supported")
    try:
        data = loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as err:  # noqa: BLE001 - any parse failure is a corrupt file to the user
        raise ValueError(f"{path}: not a readable MATLAB file ({err})") from None
    if "SCAN" not in data:
        raise ValueError(f"{path}: no SCAN struct (variables: {sorted(k for k in data if not k.startswith('__'))})")
    return data["SCAN"]


def _field(struct, name: str, path: Path):
    if not hasattr(struct, name):
        raise ValueError(f"{path}: SCAN has no field {name}")
    return getattr(struct, name)
