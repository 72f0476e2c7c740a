"""The PointPWC-style layers, channels last: features are (B, N, C), neighbourhoods
(B, M, k, C). Neighbour search and gathering go through the kernel core (``ops.knn``,
``ops.group``), so no (B, N, N) matrix is ever formed.

Learned from PointConv (Wu et al., CVPR 2019) and PointPWC-Net (Wu et al., ECCV 2020);
the code is ours.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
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
            layers.append(nn.LeakyReLU(LEAK, inplace=True))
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


def relative(points: torch.Tensor, query: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Offsets ``points[idx] - query`` (B, M, k, 3) of each query's neighbours."""
    return gather(points, idx) - query[:, :, None, :]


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

    The [relative xyz, features] block is never concatenated (docs/decisions.md #63): the
    Linear of the flattened (C+3) x W values is the sum of its xyz columns applied to the
    3 x W part and its feature columns applied to the C x W part, the same parameters and
    the same function without the (B, M, k, C+3) copy.

    forward(points (B, N, 3), features (B, N, C), query (B, M, 3), idx (B, M, k) optional,
    rel (B, M, k, 3) optional: ``points[idx] - query`` when the caller has it) -> (B, M, out).
    """

    def __init__(self, in_ch: int, out: int, k: int, weights: int = 16):
        super().__init__()
        self.k = k
        self.weightnet = WeightNet(weights)
        self.linear = nn.Linear((in_ch + 3) * weights, out)
        self.act = nn.LeakyReLU(LEAK, inplace=True)

    def forward(self, points, features, query, idx=None, rel=None):
        if idx is None:
            idx = neighbours(query, points, self.k)
        if rel is None:
            rel = relative(points, query, idx)
        w = self.weightnet(rel).to(rel.dtype)                                   # (B, M, k, W)
        xyz = (rel.transpose(-1, -2) @ w).flatten(2)                            # (B, M, 3W)
        feat = (gather(features, idx).to(rel.dtype).transpose(-1, -2) @ w).flatten(2)
        n = xyz.shape[-1]                                                       # (B, M, CW)
        # Contiguous copies of the two column blocks: a strided weight makes the CPU's
        # backward matmuls several times slower.
        weight = self.linear.weight
        w_feat, w_xyz = weight[:, n:].contiguous(), weight[:, :n].contiguous()
        return self.act(F.linear(feat, w_feat, self.linear.bias) + F.linear(xyz, w_xyz))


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
        rel = relative(tgt, src, idx)                                              # (B, N, k, 3)
        # The first Linear of [f1(q), f2(t), t - q] is W1 f1(q) + W2 f2(t) + W3 (t - q) + b:
        # its target part is computed once per target point and gathered, its source part
        # once per source point and broadcast, so no (B, N, k, C1+C2+3) block is built
        # (the same parameters and function as the Linear of the concatenation).
        first, c1, c2, dt = self.mlp[0], src_feat.shape[-1], tgt_feat.shape[-1], rel.dtype
        w1, w2, w3 = (first.weight[:, a:b].contiguous()
                      for a, b in ((0, c1), (c1, c1 + c2), (c1 + c2, None)))
        at_tgt = F.linear(tgt_feat.to(dt), w2) + F.linear(tgt.to(dt), w3)          # (B, M, C0)
        at_src = F.linear(src_feat.to(dt), w1, first.bias) - F.linear(src.to(dt), w3)
        cost = self.mlp[1:](gather(at_tgt, idx) + at_src[:, :, None, :].to(dt))
        cost = (self.w_point(rel) * cost).sum(2)                                   # (B, N, C)
        rel_s = relative(src, src, src_idx)
        return (self.w_patch(rel_s) * gather(cost, src_idx).to(rel_s.dtype)).sum(2)


def interpolation(dense: torch.Tensor, sparse: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse-distance weights from the 3 nearest ``sparse`` (B, M, 3) points to each
    ``dense`` (B, N, 3) point: ``(idx, w)``, (B, N, 3) each, ``w`` summing to 1 (no
    gradient). Computed once, applied to any number of value tensors by :func:`interpolate`."""
    k = min(3, sparse.shape[1])
    with torch.no_grad():
        d2, idx = ops.knn(_xyz32(dense.detach()), _xyz32(sparse.detach()), k)
        w = 1.0 / (d2.clamp(min=0).sqrt() + 1e-8)
        w = w / w.sum(-1, keepdim=True)
    return idx, w


def interpolate(values: torch.Tensor, weights: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``values`` (B, M, C) at the sparse points -> (B, N, C) at the dense ones, by the
    ``(idx, w)`` of :func:`interpolation`."""
    idx, w = weights
    return (gather(values, idx) * w[..., None].to(values.dtype)).sum(2)


def upsample(dense: torch.Tensor, sparse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation of ``values`` (B, M, C) given at ``sparse`` (B, M, 3)
    onto ``dense`` (B, N, 3) from the 3 nearest sparse points -> (B, N, C)."""
    return interpolate(values, interpolation(dense, sparse))


class FlowPredictor(nn.Module):
    """PointPWC's scene-flow predictor: [source features, cost, carried flow] -> PointConv
    layers over the source neighbourhoods -> per-point MLP -> a 3-vector (the flow's
    update, clamped to +-``clamp`` metres).

    forward(points (B, N, 3), feats (B, N, Cf), cost (B, N, Cc), flow (B, N, 3) or None,
    idx (B, N, k) the predictor's neighbourhoods) -> (features (B, N, mlp[-1]), delta (B, N, 3)).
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
        rel = relative(points, points, idx) if self.convs else None   # shared by the convs
        for conv in self.convs:
            x = conv(points, x, points, idx, rel)
        x = self.mlp(x)
        return x, self.fc(x).clamp(-self.clamp, self.clamp)
