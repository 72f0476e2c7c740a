"""One scan on its way into the odometry: the checks :class:`~unpwc_svdlo.Odometry` and
:func:`unpwc_svdlo.adapt.adapt` share.

:func:`as_tensor` refuses what is not a scan at all (wrong type, dtype or shape: always an
error, whatever the bad-frame policy); :func:`finite_points` raises :class:`BadFrame` for
a scan that is one but cannot be used (empty, no finite points, too few), which the
bad-frame policy then skips or raises.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["BadFrame", "as_tensor", "finite_points"]


class BadFrame(Exception):
    """A scan (or the network's answer for it) that cannot be used; the message says why."""


def as_tensor(scan) -> tuple[torch.Tensor, object]:
    """A scan -> ((N, C) tensor, how to return poses: "numpy" or a torch.device). Wrong
    types, dtypes and shapes raise ``TypeError`` / ``ValueError``."""
    if isinstance(scan, np.ndarray):
        if not np.issubdtype(scan.dtype, np.floating):
            raise TypeError(f"Odometry: a scan must hold floating-point numbers, got {scan.dtype}")
        kind, scan = "numpy", torch.from_numpy(np.ascontiguousarray(scan))
    elif isinstance(scan, torch.Tensor):
        if not scan.is_floating_point():
            raise TypeError(f"Odometry: a scan must hold floating-point numbers, got {scan.dtype}")
        kind = scan.device
    else:
        raise TypeError(f"Odometry: a scan must be a numpy array or a torch tensor, got "
                        f"{type(scan).__name__}")
    if scan.dim() != 2 or scan.shape[1] < 3:
        raise ValueError(f"Odometry: a scan must have shape (N, 3) or (N, 4), got "
                         f"{tuple(scan.shape)}")
    return scan, kind


def finite_points(scan: torch.Tensor, device: torch.device, min_points: int) -> torch.Tensor:
    """The finite points (N, 3) float32 of a scan (N, C) on ``device``, or a
    :class:`BadFrame` saying why it is not usable: empty, no finite point, or fewer than
    ``min_points`` of them."""
    if scan.shape[0] == 0:
        raise BadFrame("empty scan (0 points)")
    pts = scan[:, :3].to(device, torch.float32)
    pts = pts[torch.isfinite(pts).all(1)]
    if pts.shape[0] == 0:
        raise BadFrame(f"no finite points among {scan.shape[0]} (all NaN or inf)")
    if pts.shape[0] < min_points:
        raise BadFrame(f"{pts.shape[0]} finite points, fewer than min_points="
                       f"{min_points} for the network")
    return pts
