"""The PointPWC-style layers, channels last: features are (B, N, C), neighbourhoods
(B, M, k, C). Neighbour search and gathering go through the kernel core (``ops.knn``,
``ops.group``), so no (B, N, N) matrix is ever formed.

Learned from PointConv (Wu et al., CVPR 2019) and PointPWC-Net (Wu et al., ECCV 2020);
the code is ours.
"""

from __future__ import annotations

import torch
from torch import nn

from unpwc_svdlo import ops

LEAK = 0.1


def mlp(channels: list[int], last_act: bool = True) -> nn.Sequential:
    """Per-point Linear layers with LeakyReLU(0.1) between them (and after the last one
    when ``last_act``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(channels, channels[1:])):
        layers.append(nn.Linear(a, b))
        if last_act or i < len(channels) - 2:
            layers.append(nn.LeakyReLU(LEAK))
    return nn.Sequential(*layers)


def _xyz32(t: torch.Tensor) -> torch.Tensor:
    return t.float().contiguous()


def neighbours(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, M, k) of the k nearest points of ``ref`` (B, N, 3) to each of ``query``
    (B, M, 3) (k is capped at N). No gradient: the index set is piecewise constant."""
    k = min(k, ref.shape[1])
    with torch.no_grad():
        _, idx = ops.knn(_xyz32(query.detach()), _xyz32(ref.detach()), k)
    return idx


def gather(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``features`` (B, N, C) at ``idx`` (B, M, k) -> (B, M, k, C), differentiable."""
    if features.dtype != torch.float32 and features.dtype != torch.float64:
        features = features.float()
    return ops.group(features.contiguous(), idx)


def gather_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``features`` (B, N, C) at ``idx`` (B, M) -> (B, M, C)."""
    return torch.gather(features, 1, idx[..., None].expand(-1, -1, features.shape[-1]))


class WeightNet(nn.Module):
    """Relative positions (..., 3) -> continuous convolution weights (..., out)."""

    def __init__(self, out: int, hidden: tuple[int, ...] = (8, 8)):
        super().__init__()
        self.net = mlp([3, *hidden, out])

    def forward(self, rel: torch.Tensor) -> torch.Tensor:
        return self.net(rel)


class PointConv(nn.Module):
    """PointConv at ``query`` points over the k nearest ``points``: each neighbourhood's
    [relative xyz, features] (k, C+3) is weighted by a WeightNet of the relative xyz
    (k, W) and summed over neighbours into (C+3) x W values, then a Linear maps them to
    ``out`` channels.

    forward(points (B, N, 3), features (B, N, C), query (B, M, 3), idx (B, M, k) optional)
    -> (B, M, out).
    """

    def __init__(self, in_ch: int, out: int, k: int, weights: int = 16):
        super().__init__()
        self.k = k
        self.weightnet = WeightNet(weights)
        self.linear = nn.Linear((in_ch + 3) * weights, out)
        self.act = nn.LeakyReLU(LEAK)

    def forward(self, points, features, query, idx=None):
        if idx is None:
            idx = neighbours(query, points, self.k)
        rel = gather(points, idx) - query[:, :, None, :]
        grouped = torch.cat([rel, gather(features, idx).to(rel.dtype)], -1)   # (B, M, k, C+3)
        w = self.weightnet(rel)                                               # (B, M, k, W)
        out = (grouped.transpose(-1, -2) @ w.to(grouped.dtype)).flatten(2)     # (B, M, (C+3)W)
        return self.act(self.linear(out))


class CostVolume(nn.Module):
    """PointPWC's patch-to-patch cost volume between a (warped) source and the target.

    Point to patch: for each warped source point q, its k nearest target points t give
    [f1(q), f2(t), t - q] -> MLP, weighted by a WeightNet of t - q and summed over the k.
    Patch to patch: each source point sums the point-to-patch costs of its k nearest source
    neighbours, weighted by a WeightNet of their offsets.

    forward(src (B, N, 3) warped source positions, src_feat (B, N, C1), tgt (B, M, 3),
    tgt_feat (B, M, C2), src_idx (B, N, k) source neighbourhoods) -> (B, N, channels[-1]).
    """

    def __init__(self, in_ch: int, channels: list[int], k: int):
        super().__init__()
        self.k = k
        self.mlp = mlp([in_ch + 3, *channels])
        self.w_point = WeightNet(channels[-1])
        self.w_patch = WeightNet(channels[-1])

    def forward(self, src, src_feat, tgt, tgt_feat, src_idx):
        idx = neighbours(src, tgt, self.k)
        rel = gather(tgt, idx) - src[:, :, None, :]                              # (B, N, k, 3)
        f1 = src_feat[:, :, None, :].expand(-1, -1, idx.shape[-1], -1)
        cost = self.mlp(torch.cat([f1.to(rel.dtype), gather(tgt_feat, idx).to(rel.dtype), rel],
                                  -1))
        cost = (self.w_point(rel) * cost).sum(2)                                   # (B, N, C)
        rel_s = gather(src, src_idx) - src[:, :, None, :]
        return (self.w_patch(rel_s) * gather(cost, src_idx).to(rel_s.dtype)).sum(2)


def upsample(dense: torch.Tensor, sparse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation of ``values`` (B, M, C) given at ``sparse`` (B, M, 3)
    onto ``dense`` (B, N, 3) from the 3 nearest sparse points -> (B, N, C)."""
    k = min(3, sparse.shape[1])
    with torch.no_grad():
        d2, idx = ops.knn(_xyz32(dense.detach()), _xyz32(sparse.detach()), k)
        w = 1.0 / (d2.clamp(min=0).sqrt() + 1e-8)
        w = w / w.sum(-1, keepdim=True)
    return (gather(values, idx) * w[..., None].to(values.dtype)).sum(2)


class FlowPredictor(nn.Module):
    """PointPWC's scene-flow predictor: [source features, cost, carried flow] -> PointConv
    layers over the source neighbourhoods -> per-point MLP -> a 3-vector (the flow's
    update, clamped to +-``clamp`` metres).

    forward(points (B, N, 3), feats (B, N, Cf), cost (B, N, Cc), flow (B, N, 3) or None,
    idx (B, N, k)) -> (features (B, N, mlp[-1]), delta (B, N, 3)).
    """

    def __init__(self, feat_ch: int, cost_ch: int, with_flow: bool, channels: list[int],
                 mlp_ch: list[int], k: int, clamp: float):
        super().__init__()
        self.with_flow = with_flow
        self.clamp = clamp
        ch = feat_ch + cost_ch + (3 if with_flow else 0)
        convs = []
        for c in channels:
            convs.append(PointConv(ch, c, k))
            ch = c
        self.convs = nn.ModuleList(convs)
        self.mlp = mlp([ch, *mlp_ch])
        self.fc = nn.Linear(mlp_ch[-1] if mlp_ch else ch, 3)
        # Start near zero flow (the identity motion), not at PyTorch's default init's metres of
        # random flow; small rather than zero so gradients reach every layer from step one.
        nn.init.normal_(self.fc.weight, std=1e-3)
        nn.init.zeros_(self.fc.bias)

    def forward(self, points, feats, cost, flow, idx):
        parts = [feats, cost] + ([flow.to(feats.dtype)] if self.with_flow else [])
        x = torch.cat(parts, -1)
        for conv in self.convs:
            x = conv(points, x, points, idx)
        x = self.mlp(x)
        return x, self.fc(x).clamp(-self.clamp, self.clamp)
