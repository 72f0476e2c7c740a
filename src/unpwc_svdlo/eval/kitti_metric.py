"""The KITTI odometry metric, as the devkit defines it, and ATE.

For every start frame a multiple of 10 and every length L in 100, 200, ..., 800 m (measured
along the ground truth), the segment ends at the first frame whose ground-truth path length
from the start exceeds L. The error of a segment is ``E = inv(inv(est_a) est_b) @
inv(gt_a) gt_b``; its translational error is ``|t(E)| / L`` and its rotational error
its rotation angle / L. The devkit takes the angle as ``acos((trace(R) - 1) / 2)``; we take
the same angle as ``atan2(|R - R^T| / (2 sqrt 2), (trace(R) - 1) / 2)``, which agrees
wherever acos is well conditioned and does not turn rounding near the identity into
spurious error (acos of 1 - 1e-12 is 1.4e-6 rad). A sequence's figures pool all its
segments: ``t_rel`` in percent and ``r_rel`` in degrees per 100 m (what papers report).

Sequences shorter than the shortest segment (100 m) fall back to frame-to-frame relative
errors (each consecutive pair is a segment of its own ground-truth length), reported with
``mode = "frame_to_frame"`` so that the figures are never mistaken for the KITTI ones.
"""

from __future__ import annotations

import math

import numpy as np

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP = 10


def _as_poses(name: str, a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"kitti_metrics: {name} must have shape (K, 4, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"kitti_metrics: {name} has non-finite entries")
    return a


def _inv(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    r = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = r
    out[..., :3, 3] = -(r @ t[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Path length from frame 0 to every frame, (K,)."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _segment_errors(gt: np.ndarray, est: np.ndarray, pairs: list[tuple[int, int, float]]):
    """(t_err / L, r_err / L, L) of each (first, last, L)."""
    if not pairs:
        return np.zeros((0, 3))
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    length = np.array([p[2] for p in pairs])
    d_gt = _inv(gt[a]) @ gt[b]
    d_est = _inv(est[a]) @ est[b]
    err = _inv(d_est) @ d_gt
    t_err = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = err[:, :3, :3]
    cos = 0.5 * (np.trace(rot, axis1=1, axis2=2) - 1.0)
    sin = np.linalg.norm(rot - rot.transpose(0, 2, 1), axis=(1, 2)) / (2.0 * np.sqrt(2.0))
    r_err = np.arctan2(sin, cos)
    return np.stack([t_err / length, r_err / length, length], axis=1)


def kitti_segments(gt: np.ndarray) -> list[tuple[int, int, float]]:
    """The devkit's segments of a ground-truth trajectory: (first, last, length)."""
    dist = trajectory_distances(gt)
    out = []
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            beyond = np.nonzero(dist[first:] > dist[first] + length)[0]
            if len(beyond):
                out.append((first, first + int(beyond[0]), length))
    return out


def ate(gt: np.ndarray, est: np.ndarray) -> float:
    """RMSE of positions after the least-squares SE(3) alignment of est onto gt (no scale)."""
    p, q = est[:, :3, 3], gt[:, :3, 3]
    mp, mq = p.mean(0), q.mean(0)
    h = (p - mp).T @ (q - mq)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    aligned = (p - mp) @ r.T + mq
    return float(np.sqrt(np.mean(np.sum((aligned - q) ** 2, axis=1))))


def _summary(errs: np.ndarray) -> tuple[float, float]:
    if len(errs) == 0:
        return math.nan, math.nan
    return float(errs[:, 0].mean() * 100.0), float(np.degrees(errs[:, 1].mean()) * 100.0)


def _errors(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, str]:
    errs = _segment_errors(gt, est, kitti_segments(gt))
    if len(errs):
        return errs, "kitti"
    dist = trajectory_distances(gt)
    pairs = [(i, i + 1, dist[i + 1] - dist[i]) for i in range(len(gt) - 1)
             if dist[i + 1] - dist[i] > 1e-9]
    return _segment_errors(gt, est, pairs), "frame_to_frame"


def sequence_metrics(gt, est) -> tuple[dict, np.ndarray]:
    """:func:`kitti_metrics` of one sequence and the segment errors behind them: (S, 3) rows
    of translation error (fraction of the length), rotation error (rad per m) and segment
    length (m)."""
    gt, est = _as_poses("gt", gt), _as_poses("est", est)
    if gt.shape != est.shape:
        raise ValueError(f"kitti_metrics: gt has {len(gt)} poses but est has {len(est)}")
    if len(gt) < 2:
        raise ValueError("kitti_metrics: need at least two poses")
    errs, mode = _errors(gt, est)
    t_rel, r_rel = _summary(errs)
    return ({"t_rel": t_rel, "r_rel": r_rel, "segments": int(len(errs)), "mode": mode,
             "ate": ate(gt, est), "length": float(trajectory_distances(gt)[-1]),
             "frames": int(len(gt))}, errs)


def kitti_metrics(gt, est) -> dict:
    """The KITTI odometry figures of one sequence.

    Args:
        gt, est: (K, 4, 4) poses of the same K frames in one frame of reference (KITTI's
            devkit uses cam0; the lidar frame works the same way, with slightly different
            numbers).

    Returns:
        dict with ``t_rel`` (%), ``r_rel`` (deg / 100 m), ``segments`` (how many),
        ``mode`` ("kitti", or "frame_to_frame" for sequences under 100 m), ``ate`` (m, after
        SE(3) alignment), ``length`` (m of ground-truth path) and ``frames``.
    """
    return sequence_metrics(gt, est)[0]


def kitti_metrics_multi(sequences: dict) -> dict:
    """Figures over several sequences: ``{name: (gt, est)}`` ->
    ``{"per_sequence": {name: metrics}, "mean": {...}, "pooled": {...}, "mode": ...}``.
    ``mean`` averages the per-sequence t_rel / r_rel (as papers report a "mean on 07-10");
    ``pooled`` averages over all segments of all sequences (as the devkit does over a whole
    submission)."""
    if not sequences:
        raise ValueError("kitti_metrics_multi: no sequences given")
    results = {name: sequence_metrics(gt, est) for name, (gt, est) in sequences.items()}
    per = {name: r[0] for name, r in results.items()}
    modes = {m["mode"] for m in per.values()}
    t_pool, r_pool = _summary(np.concatenate([r[1] for r in results.values()]))
    return {
        "per_sequence": per,
        "mean": {"t_rel": float(np.mean([m["t_rel"] for m in per.values()])),
                 "r_rel": float(np.mean([m["r_rel"] for m in per.values()]))},
        "pooled": {"t_rel": t_pool, "r_rel": r_pool,
                   "segments": int(sum(m["segments"] for m in per.values()))},
        "mode": modes.pop() if len(modes) == 1 else "mixed",
    }


def frame_error_transforms(a, b) -> np.ndarray:
    """(K-1, 4, 4) ``inv(rel_a) @ rel_b`` for every consecutive pair of two trajectories of
    the same K frames, where ``rel = inv(pose_k) @ pose_k+1``: what :func:`frame_errors`
    measures, as transforms."""
    a, b = _as_poses("a", a), _as_poses("b", b)
    if a.shape != b.shape:
        raise ValueError(f"frame_errors: {len(a)} poses against {len(b)}")
    return _inv(_inv(a[:-1]) @ a[1:]) @ (_inv(b[:-1]) @ b[1:])


def frame_errors(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame disagreement of two trajectories of the same K frames: for every
    consecutive pair, the translation (m) and rotation (deg) of ``inv(rel_a) @ rel_b`` where
    ``rel = inv(pose_k) @ pose_k+1``; (K-1,) each. Against ground truth it is the per-frame
    error; between two estimates it is how far they agree (no ground truth needed)."""
    e = frame_error_transforms(a, b)
    r = e[:, :3, :3]
    skew = np.linalg.norm(r - np.swapaxes(r, 1, 2), axis=(1, 2)) / (2.0 * math.sqrt(2.0))
    angle = np.arctan2(skew, (np.trace(r, axis1=1, axis2=2) - 1.0) / 2.0)
    return np.linalg.norm(e[:, :3, 3], axis=1), np.degrees(angle)
