"""Rotations and poses as the paper writes them."""

from __future__ import annotations

import torch


def euler_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``Rz(rz) @ Ry(ry) @ Rx(rx)`` from angles ``r`` of shape (..., 3).

    ``r = [rx, ry, rz]`` in radians, the paper's convention for the solved ``x[:3]``.
    Returns (..., 3, 3).
    """
    if r.shape[-1] != 3:
        raise ValueError(f"euler_to_matrix: r must have shape (..., 3), got {tuple(r.shape)}")
    cx, cy, cz = torch.cos(r).unbind(-1)
    sx, sy, sz = torch.sin(r).unbind(-1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1)
    shape = r.shape[:-1] + (3, 3)
    return rz.reshape(shape) @ ry.reshape(shape) @ rx.reshape(shape)


def rotation_vector(R: torch.Tensor) -> torch.Tensor:
    """The rotation vectors (..., 3) (axis times angle, radians, angle below pi) of rotation
    matrices (..., 3, 3): the inverse of ``torch.linalg.matrix_exp`` of their skew matrices."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation_vector: R must have shape (..., 3, 3), got "
                         f"{tuple(R.shape)}")
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], -1) / 2
    sin = w.norm(dim=-1, keepdim=True)
    th = torch.atan2(sin, (R.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1) / 2)
    return w * torch.where(sin > 1e-12, th / sin.clamp(min=1e-12), torch.ones_like(th))


def pose_from_x(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dR, dT)`` from the solved ``x = [rx, ry, rz, tx, ty, tz]`` of shape (..., 6)."""
    if x.shape[-1] != 6:
        raise ValueError(f"pose_from_x: x must have shape (..., 6), got {tuple(x.shape)}")
    return euler_to_matrix(x[..., :3]), x[..., 3:]


def to_matrix(R: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Homogeneous (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    if R.shape[-2:] != (3, 3) or T.shape[-1] != 3 or R.shape[:-2] != T.shape[:-1]:
        raise ValueError(f"to_matrix: R must be (..., 3, 3) and T (..., 3) with the same batch "
                         f"shape, got {tuple(R.shape)} and {tuple(T.shape)}")
    out = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    out[..., :3, :3] = R
    out[..., :3, 3] = T
    out[..., 3, 3] = 1
    return out


def accumulate(motions: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
    """Sensor poses from frame-to-frame point motions.

    ``motions[k]`` (4, 4) maps points of frame k into frame k+1 (``p_{k+1} = M_k p_k``), as
    the network's ``(R, T)`` do; the sensor's own motion is its inverse. Returns (K+1, 4, 4)
    poses of every frame in the frame of the first one (``start``, default the identity):
    ``pose_{k+1} = pose_k @ inv(M_k)``, in float64.
    """
    if motions.dim() != 3 or motions.shape[1:] != (4, 4):
        raise ValueError(f"accumulate: motions must be (K, 4, 4), got {tuple(motions.shape)}")
    m = motions.detach().to(torch.float64).cpu()
    poses = torch.empty((m.shape[0] + 1, 4, 4), dtype=torch.float64)
    poses[0] = torch.eye(4, dtype=torch.float64) if start is None else start.to(poses)
    inv = torch.linalg.inv(m)
    for k in range(m.shape[0]):
        poses[k + 1] = poses[k] @ inv[k]
    return poses
