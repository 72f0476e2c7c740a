"""Pose heads: from a level's source points and predicted flow to a rigid motion.

(R, T) always maps source (frame k) points into the target (frame k+1): p' = R p + T.
"""

from __future__ import annotations

import torch
from torch import nn

from unpwc_svdlo import ops
from unpwc_svdlo.geometry import kabsch, pose_from_x
from unpwc_svdlo.model.layers import gather_points, mlp


def target_normals(generated: torch.Tensor, tgt: torch.Tensor, tgt_normals: torch.Tensor
                   ) -> torch.Tensor:
    """The paper's N^: each generated target point takes the normal of its nearest
    neighbour in the real target cloud. generated (B, N, 3), tgt (B, M, 3), tgt_normals
    (B, M, 3) -> (B, N, 3), no gradient (a nearest-neighbour pick is piecewise constant)."""
    with torch.no_grad():
        _, idx = ops.knn(generated.detach().float().contiguous(), tgt.float().contiguous(), 1)
        return gather_points(tgt_normals.float(), idx[..., 0])


def p2pl_pose(src: torch.Tensor, generated: torch.Tensor, normals: torch.Tensor):
    """The paper's linearised point-to-plane solve, x = A^+ b, turned into dR = Rz Ry Rx and
    dT. src, generated, normals (B, N, 3) -> (dR (B, 3, 3), dT (B, 3), eigvals (B, 6))."""
    x, eigvals = ops.p2pl_solve(src.float().contiguous(), generated.float().contiguous(),
                                normals.float().contiguous())
    dR, dT = pose_from_x(x)
    return dR, dT, eigvals


def po2po_pose(src: torch.Tensor, generated: torch.Tensor):
    """SVD point-to-point (Kabsch) on the flow's correspondences -> (R (B,3,3), T (B,3))."""
    return kabsch(src.float(), generated.float())


class MLPPoseHead(nn.Module):
    """The ablation's 'MLP' head: per-point [xyz, flow] -> shared MLP -> max-pool over the
    points -> fully connected layers -> x = [rx ry rz tx ty tz] -> (R, T).

    Initialised near the identity motion (a small last layer, not zero, so that gradients
    reach every layer from the first step)."""

    def __init__(self, width: float = 1.0):
        super().__init__()
        c = [max(8, int(round(v * width))) for v in (64, 128, 256, 128, 64)]
        self.point = mlp([6, c[0], c[1], c[2]])
        self.fc = mlp([c[2], c[3], c[4]])
        self.out = nn.Linear(c[4], 6)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)

    def forward(self, points: torch.Tensor, flow: torch.Tensor):
        g = self.point(torch.cat([points.to(flow.dtype), flow], -1)).amax(1)
        return pose_from_x(self.out(self.fc(g)).float())
