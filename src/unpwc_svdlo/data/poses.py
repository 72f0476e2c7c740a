"""Pose files: KITTI format (12 numbers a line, the 3x4 row-major [R | t]) and TUM format
(``timestamp tx ty tz qx qy qz qw``), and the change of frame between the lidar and cam0.

KITTI ground truth is given in the cam0 frame; with ``Tr`` (velo -> cam0, from calib.txt)
lidar-frame poses are ``inv(Tr) @ P @ Tr`` and back ``Tr @ P_lidar @ inv(Tr)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def parse_numbers(path: Path, line: str, lineno: int, count: int | None) -> list[float]:
    """The numbers of one line of a text file; ValueError naming the file and line."""
    try:
        vals = [float(v) for v in line.split()]
    except ValueError:
        raise ValueError(f"{path}: line {lineno} holds a value that is not a number") from None
    if count is not None and len(vals) != count:
        raise ValueError(f"{path}: line {lineno} has {len(vals)} values, expected {count}")
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{path}: line {lineno} holds NaN or inf")
    return vals


def _rows(path, count: int, skip_comments: bool = False) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such pose file")
    rows = [parse_numbers(path, ln, n, count)
            for n, ln in enumerate(path.read_text().splitlines(), 1)
            if ln.strip() and not (skip_comments and ln.lstrip().startswith("#"))]
    if not rows:
        raise ValueError(f"{path}: no poses")
    return np.asarray(rows, dtype=np.float64)


def _poses(a, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{what}: poses must have shape (K, 4, 4), got {a.shape}")
    return a


def read_kitti_poses(path) -> np.ndarray:
    """(K, 4, 4) poses from a KITTI pose file (one row-major 3x4 matrix, 12 numbers, a line)."""
    rows = _rows(path, 12)
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :] = rows.reshape(-1, 3, 4)
    return out


def write_kitti_poses(path, poses) -> None:
    """Write (K, 4, 4) poses as a KITTI pose file (written atomically)."""
    poses = _poses(poses, "write_kitti_poses")
    lines = [" ".join(f"{v:.9e}" for v in p[:3, :].reshape(-1)) for p in poses]
    _atomic_write(Path(path), "\n".join(lines) + "\n")


def quat_to_matrix(q) -> np.ndarray:
    """(..., 4) quaternions ``qx qy qz qw`` (normalised here) -> (..., 3, 3) rotations."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def _matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations -> (K, 4) [qx, qy, qz, qw], qw >= 0 (Shepperd's method)."""
    out = np.empty((len(r), 4))
    for i, m in enumerate(r):
        tr = np.trace(m)
        k = np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]])
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
        q = np.asarray(q)
        out[i] = q if q[3] >= 0 else -q
    return out


def read_tum_poses(path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (K,), poses (K, 4, 4)) from a TUM trajectory file (# lines skipped)."""
    a = _rows(path, 8, skip_comments=True)
    if np.any(np.linalg.norm(a[:, 4:], axis=1) < 1e-12):
        raise ValueError(f"{path}: a zero quaternion")
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :3] = quat_to_matrix(a[:, 4:])
    poses[:, :3, 3] = a[:, 1:4]
    return a[:, 0], poses


def write_tum_poses(path, timestamps, poses) -> None:
    """Write a TUM trajectory file (written atomically)."""
    poses = _poses(poses, "write_tum_poses")
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(timestamps) != len(poses):
        raise ValueError(f"write_tum_poses: {len(timestamps)} timestamps for {len(poses)} poses")
    q = _matrix_to_quat(poses[:, :3, :3])
    lines = [f"{t:.9f} " + " ".join(f"{v:.9e}" for v in (*p[:3, 3], *qq))
             for t, p, qq in zip(timestamps, poses, q)]
    _atomic_write(Path(path), "\n".join(lines) + "\n")


def lidar_to_cam(poses, tr) -> np.ndarray:
    """Lidar-frame poses -> cam0-frame poses: ``Tr @ P @ inv(Tr)``."""
    poses, tr = _poses(poses, "lidar_to_cam"), np.asarray(tr, dtype=np.float64)
    return tr @ poses @ np.linalg.inv(tr)


def calibration(tr) -> np.ndarray:
    """``Tr`` (velo -> cam0) as a (4, 4) float64 matrix, from (4, 4) or KITTI's (3, 4);
    ValueError for another shape or a non-finite value."""
    tr = np.asarray(tr, dtype=np.float64)
    if tr.shape == (3, 4):
        tr = np.vstack([tr, [0.0, 0.0, 0.0, 1.0]])
    if tr.shape != (4, 4) or not np.all(np.isfinite(tr)):
        raise ValueError(f"Tr must be a finite (4, 4) or (3, 4) matrix, got shape {tr.shape}")
    return tr


def write_kitti_cam0_poses(path, poses_lidar, tr) -> None:
    """Write lidar-frame poses (K, 4, 4) as a KITTI pose file in the cam0 frame, as KITTI's
    ground truth is: ``Tr @ P @ inv(Tr)``, made exactly rigid again (a calibration's ``Tr``
    is orthonormal only to the digits it was written with)."""
    from unpwc_svdlo.geometry import nearest_rigid

    write_kitti_poses(path, nearest_rigid(lidar_to_cam(poses_lidar, calibration(tr))))


def cam_to_lidar(poses, tr) -> np.ndarray:
    """cam0-frame poses -> lidar-frame poses: ``inv(Tr) @ P @ Tr``."""
    poses, tr = _poses(poses, "cam_to_lidar"), np.asarray(tr, dtype=np.float64)
    return np.linalg.inv(tr) @ poses @ tr


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
