"""Rotations and poses as the paper writes them, and their float64 composition.

Products of rotations that are orthonormal only to float32 precision (the network's) drift
further from orthonormal with every frame: :func:`nearest_rigid` projects a motion or a pose
back onto SE(3), and :func:`compose` and :func:`accumulate` apply it at every step, so that
every pose holds a rotation to float64 precision however long the drive.
"""

from __future__ import annotations

import numpy as np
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
    ``pose_{k+1} = pose_k @ inv(M_k)``, in float64, each inverted motion and each pose
    projected onto SE(3) (:func:`compose`); non-finite motions give non-finite poses.
    """
    if motions.dim() != 3 or motions.shape[1:] != (4, 4):
        raise ValueError(f"accumulate: motions must be (K, 4, 4), got {tuple(motions.shape)}")
    m = motions.detach().to(torch.float64).cpu()
    inv = nearest_rigid(torch.linalg.inv(m).numpy())
    poses = np.empty((m.shape[0] + 1, 4, 4), dtype=np.float64)
    poses[0] = np.eye(4) if start is None else \
        nearest_rigid(start.detach().to("cpu", torch.float64).numpy())
    for k in range(m.shape[0]):
        poses[k + 1] = compose(poses[k], inv[k])
    return torch.from_numpy(poses)


def nearest_rigid(m: np.ndarray) -> np.ndarray:
    """The rigid transforms nearest to (..., 4, 4) matrices ``m``, float64: each rotation
    block replaced by the rotation nearest to it in the Frobenius norm (``U Vᵀ`` of its SVD
    ``U S Vᵀ``, with the last column of U negated where that has determinant -1), the
    translation kept, the last row ``[0, 0, 0, 1]``. A rotation stays itself to float64
    rounding; matrices holding NaN or inf are returned as they are."""
    m = np.array(m, dtype=np.float64)          # a copy
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"nearest_rigid: m must have shape (..., 4, 4), got {m.shape}")
    ok = np.isfinite(m).all(axis=(-2, -1))
    if not ok.any():
        return m
    rot = m[..., :3, :3][ok]                   # (n, 3, 3)
    u, _, vt = np.linalg.svd(rot)
    u[..., :, 2] *= np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)[..., None]
    rigid = m[ok]
    rigid[..., :3, :3] = u @ vt
    rigid[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    m[ok] = rigid
    return m


def compose(pose: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """``pose @ motion`` of two (4, 4) transforms, projected onto SE(3) in float64
    (:func:`nearest_rigid`): how poses accumulate without drifting from rigid."""
    return nearest_rigid(np.asarray(pose, dtype=np.float64) @
                         np.asarray(motion, dtype=np.float64))


def se3_log(m) -> torch.Tensor:
    """The twist ``[w, v]`` (6,) float64 of a rigid transform (4, 4) (numpy or torch): the
    matrix logarithm, so that ``Exp(xi) = expm([[skew(w), v], [0, 0]])`` gives ``m`` back;
    ``w`` is the rotation vector (angle below pi), ``v = V(w)^-1 t``."""
    m = torch.as_tensor(np.asarray(m, dtype=np.float64) if not isinstance(m, torch.Tensor)
                        else m.detach().to("cpu", torch.float64))
    if m.shape != (4, 4):
        raise ValueError(f"se3_log: m must have shape (4, 4), got {tuple(m.shape)}")
    w = rotation_vector(m[:3, :3])
    th = float(w.norm())
    k = _skew(w)
    if th < 0.05:      # the series of (1 - th sin th / (2 (1 - cos th))) / th^2
        t2 = th * th
        gamma = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 ** 3 / 1209600.0
    else:
        gamma = (1.0 - th * np.sin(th) / (2.0 * (1.0 - np.cos(th)))) / (th * th)
    v_inv = torch.eye(3, dtype=torch.float64) - 0.5 * k + gamma * (k @ k)
    return torch.cat([w, v_inv @ m[:3, 3]])


def _skew(w: torch.Tensor) -> torch.Tensor:
    """The (3, 3) cross-product matrix of a vector (3,)."""
    z = torch.zeros((), dtype=w.dtype)
    return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]),
                        torch.stack([-w[1], w[0], z])])
