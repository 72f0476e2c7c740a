"""Sweep distortion: when each point of a scan was fired, and the scan moved to one pose.

A spinning lidar fires its columns one after the other over a sweep (100 ms at 10 Hz) while
the vehicle moves, so a raw scan holds every point in the sensor frame of its own firing
time. Deskewing moves them all into the sensor frame at the frame's timestamp, the middle
of the sweep, assuming the sensor moves at a constant velocity over the sweep (KISS-ICP's
model): a point fired at sweep fraction s is moved by ``Exp((s - 0.5) xi)``, with ``xi`` the
twist (:func:`unpwc_svdlo.geometry.se3_log`) of the sensor's motion over one frame, as
``inv(pose_{k-1}) @ pose_k`` gives it. Everything runs on the points' device with torch
ops.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from unpwc_svdlo.geometry import se3_log

__all__ = ["deskew", "sweep_times"]


def sweep_times(points):
    """(N,) firing time of each point of ``points`` (N, >=3) as a fraction of the sweep, from
    its azimuth, for a lidar that spins clockwise seen from above and faces forward (+x) at
    mid-sweep (0.5), as Velodyne and Ouster units do and the simulator's sensors do.
    A numpy array gives a float64 numpy array, a tensor a tensor of its dtype and device."""
    if isinstance(points, torch.Tensor):
        az = torch.atan2(points[:, 1], points[:, 0])
    else:
        az = np.arctan2(points[:, 1], points[:, 0])
    return (math.pi - az) / (2.0 * math.pi)


def deskew(points: torch.Tensor, motion, times: torch.Tensor | None = None) -> torch.Tensor:
    """``points`` (N, C >= 3) of one sweep moved into the sensor frame at mid-sweep.

    Args:
        points: the raw scan's points in the sensor frame of their firing times (further
            columns, such as intensity, are kept as they are).
        motion: (4, 4) the sensor's motion over one frame (``inv(pose_{k-1}) @ pose_k``,
            the sensor's pose at the next frame's timestamp in its frame at this one's;
            numpy or torch), assumed constant over the sweep.
        times: (N,) each point's firing time as a fraction of the sweep (default
            :func:`sweep_times` of the points).

    Returns:
        (N, C) points, the dtype and device of ``points``: ``p' = Exp((s - 0.5) xi) p`` for
        each point's xyz, ``xi`` the twist of ``motion``, in closed form (Rodrigues' formula
        and the SE(3) left Jacobian, per point, from cross products).
    """
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"deskew: points must have shape (N, >=3), got {tuple(points.shape)}")
    xi = se3_log(motion)
    w, v = xi[:3], xi[3:]
    th = float(w.norm())
    s = (sweep_times(points) if times is None else times).to(torch.float64) - 0.5
    x = s * th
    # Exp(s xi) p = p + a (w x p) + b w x (w x p) + s v + b (w x v) + c w x (w x v) with
    # a = sin(s th)/th, b = (1 - cos(s th))/th^2, c = (s th - sin(s th))/th^3 (their series
    # for small angles).
    if th < 1e-4:
        a, b, c = s, s * s / 2, s ** 3 / 6
    else:
        a = torch.sin(x) / th
        b = 2.0 * torch.sin(x / 2) ** 2 / th ** 2
        c = (x - torch.sin(x)) / th ** 3
    dev, dt = points.device, points.dtype
    wv = torch.linalg.cross(w, v)
    wwv = torch.linalg.cross(w, wv)
    p = points[:, :3].to(torch.float64)
    wd = w.to(dev)
    wp = torch.linalg.cross(wd.expand_as(p), p)
    wwp = torch.linalg.cross(wd.expand_as(p), wp)
    a, b, c, s = (t[:, None] for t in (a, b, c, s))
    moved = p + a * wp + b * wwp + s * v.to(dev) + b * wv.to(dev) + c * wwv.to(dev)
    out = points.clone()
    out[:, :3] = moved.to(dt)
    return out
