"""UnPWC-SVDLO: the PointConv feature pyramid, PointPWC's coarse-to-fine flow and the pose
heads (the paper's "Network Architecture" section).

Shapes: B frame pairs, level sizes C0..C3 = ``cfg.num_points``. Level 0 is the
preprocessed cloud; S^{i+1} = FPS(S^i). The pose (R_i, T_i) of level i maps source points
into the target frame: S~^i = R_{i+1} S^i + T_{i+1} (refine), S^^i = S~^i + F^i,
(dR_i, dT_i) = p2pl(S~^i, S^^i, N^^i), R_i = dR_i R_{i+1}, T_i = dR_i T_{i+1} + dT_i.

Carrying the coarser flow down (docs/decisions.md #20): with refinement, the flow handed to
level i is the coarser level's *non-rigid residual* S^^{i+1} - (R_{i+1} S^{i+1} + T_{i+1}),
interpolated onto S^i, because the refined source S~^i already contains the coarser rigid
motion; handing down the full flow would count that motion twice. Without refinement
(every other head) the full flow is handed down, as in PointPWC.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from unpwc_svdlo import ops
from unpwc_svdlo.model.config import ModelConfig
from unpwc_svdlo.model.heads import MLPPoseHead, p2pl_pose, po2po_pose, target_normals
from unpwc_svdlo.model.layers import (CostVolume, FlowPredictor, PointConv, gather_points,
                                      interpolate, interpolation, mlp, neighbours)


@dataclass
class ModelOutput:
    """What the network returns for B frame pairs.

    rotations / translations: per level that has a pose, finest first ((B, 3, 3), (B, 3));
    levels: their level indices; flows: (B, C_i, 3) for every level 0..3, finest first
    (the flow from the level's refined source S~^i to the generated target);
    points: the source levels S^i (B, C_i, 3); eigvals: (B, 6) ascending eigenvalues of the
    level-0 point-to-plane system (None for heads without one)."""

    rotations: list[torch.Tensor]
    translations: list[torch.Tensor]
    levels: list[int]
    flows: list[torch.Tensor]
    points: list[torch.Tensor]
    eigvals: torch.Tensor | None

    @property
    def R(self) -> torch.Tensor:
        return self.rotations[0]

    @property
    def T(self) -> torch.Tensor:
        return self.translations[0]


@dataclass
class Pyramid:
    points: list[torch.Tensor]    # (B, C_i, 3)
    normals: list[torch.Tensor]   # (B, C_i, 3)
    feats: list[torch.Tensor]     # (B, C_i, F_i)
    context: list[torch.Tensor]   # (B, C_i, F_i + G_i): features with the coarser level's
    idx: list[torch.Tensor]       # (B, C_i, k) neighbourhoods within the level, nearest
                                  # first (k = max(cost_k, predictor_k), capped at C_i)
    interp: list[tuple[torch.Tensor, torch.Tensor]]  # level i+1 -> level i weights, i < 3


def _ch(v: int, width: float) -> int:
    return max(4, int(round(v * width)))


class Encoder(nn.Module):
    """The PointConv pyramid: E^0 = MLP(N^0), E^1 = PointConv(E^0) at FPS(S^0), E^i =
    PointConv(E^{i-1}) at FPS(S^{i-1}); plus each level's context (its features joined with
    the coarser level's, interpolated and reduced), as PointPWC feeds its cost volumes."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w = cfg.width
        self.cfg = cfg
        f = [_ch(32, w), _ch(64, w), _ch(128, w), _ch(256, w)]
        self.feat_ch = f
        self.level0 = mlp([3, f[0], f[0]])
        self.levels = 4 + (cfg.context_points > 0)
        f.append(_ch(256, w))                         # level 4: context only (PointPWC's)
        pre = [_ch(64, w), _ch(128, w), _ch(256, w), _ch(512, w)]
        self.pre = nn.ModuleList([mlp([f[0], pre[0]])] + [mlp([f[i], f[i], pre[i]])
                                                          for i in range(1, self.levels - 1)])
        self.down = nn.ModuleList([PointConv(pre[i], f[i + 1], cfg.conv_k)
                                   for i in range(self.levels - 1)])
        g = [_ch(32, w), _ch(32, w), _ch(64, w), _ch(64, w)]  # context from the coarser level
        self.ctx_ch = g[:self.levels - 1] + [0] * (5 - self.levels)
        self.deconv = nn.ModuleList([mlp([f[i + 1], g[i]]) for i in range(self.levels - 1)])

    def forward(self, points: torch.Tensor, normals: torch.Tensor) -> Pyramid:
        pts, nrm = [points], [normals]
        sizes = list(self.cfg.num_points[1:]) + ([self.cfg.context_points]
                                                  if self.levels == 5 else [])
        for m in sizes:
            idx = ops.farthest_point_sample(pts[-1].contiguous(), m)
            pts.append(gather_points(pts[-1], idx))
            nrm.append(gather_points(nrm[-1], idx))
        feats = [self.level0(normals)]
        for i in range(self.levels - 1):
            feats.append(self.down[i](pts[i], self.pre[i](feats[i]), pts[i + 1]))
        context, interp = [], []
        for i in range(4):
            if i < self.levels - 1:
                interp.append(interpolation(pts[i], pts[i + 1]))
                up = self.deconv[i](interpolate(feats[i + 1], interp[i]))
                context.append(torch.cat([feats[i], up.to(feats[i].dtype)], -1))
            else:
                context.append(feats[i])
        # One search serves both the cost volume (cost_k) and the flow predictor
        # (predictor_k): knn returns neighbours nearest first, so each takes a prefix.
        k = max(self.cfg.cost_k, self.cfg.predictor_k)
        idx = [neighbours(p, p, k) for p in pts[:4]]
        return Pyramid(pts[:4], nrm[:4], feats[:4], context, idx, interp[:3])


class UnPWCSVDLO(nn.Module):
    """The network. forward(src_pts, src_nrm, tgt_pts, tgt_nrm), each (B, C0, 3) float32
    (frame k and frame k+1 from :func:`unpwc_svdlo.data.preprocess.preprocess`) ->
    :class:`ModelOutput`."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        w = cfg.width
        self.encoder = Encoder(cfg)
        f, g = self.encoder.feat_ch, self.encoder.ctx_ch   # per level 0..3 (f also has 4)
        cost = [_ch(32, w), _ch(64, w), _ch(128, w), _ch(256, w)]
        pred = [_ch(32, w), _ch(64, w), _ch(64, w), _ch(64, w)]   # predictor output features
        self.costs = nn.ModuleList(
            [CostVolume(2 * (f[i] + g[i]), [cost[i], cost[i]], cfg.cost_k) for i in range(4)])
        preds = []
        for i in range(4):
            up = pred[i + 1] if i < 3 else 0
            chans = [_ch(128, w), _ch(128, w)] if i > 0 else [_ch(32, w), _ch(32, w)]
            mlp_ch = [_ch(128, w), pred[i]] if i > 0 else [_ch(32, w), pred[i]]
            preds.append(FlowPredictor(f[i] + up, cost[i], i < 3, chans, mlp_ch,
                                       cfg.predictor_k, cfg.flow_clamp))
        self.predictors = nn.ModuleList(preds)
        self.mlp_head = MLPPoseHead(w) if cfg.head == "mlp" else None

    def _check(self, *clouds, names=("src_pts", "src_nrm", "tgt_pts", "tgt_nrm")):
        c0 = self.cfg.num_points[0]
        first = clouds[0]
        for name, t in zip(names, clouds):
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"UnPWCSVDLO: {name} must be a torch tensor, got "
                                f"{type(t).__name__}")
            if t.dim() != 3 or t.shape[1] != c0 or t.shape[2] != 3:
                raise ValueError(f"UnPWCSVDLO: {name} must have shape (B, {c0}, 3) "
                                 f"(num_points[0] = {c0}), got {tuple(t.shape)}")
            if t.shape[0] != first.shape[0] or t.device != first.device:
                raise ValueError(f"UnPWCSVDLO: all {len(clouds)} inputs need the same batch "
                                 f"size and device")
            if t.dtype != torch.float32:
                raise ValueError(f"UnPWCSVDLO: {name} must be float32, got {t.dtype}")

    def forward(self, src_pts, src_nrm, tgt_pts, tgt_nrm) -> ModelOutput:
        self._check(src_pts, src_nrm, tgt_pts, tgt_nrm)
        b = src_pts.shape[0]
        both = self.encoder(torch.cat([src_pts, tgt_pts]).contiguous(),
                            torch.cat([src_nrm, tgt_nrm]).contiguous())
        return self._decode(both, slice(0, b), both, slice(b, 2 * b))

    def encode(self, points: torch.Tensor, normals: torch.Tensor) -> Pyramid:
        """The encoder's pyramid of B clouds (B, C0, 3) float32, for :meth:`decode`. The
        encoder works on each cloud alone, so a frame's pyramid serves both pairs it is in:
        ``decode(encode(a), encode(b))`` is ``forward(a..., b...)``."""
        self._check(points, normals, names=("points", "normals"))
        return self.encoder(points.contiguous(), normals.contiguous())

    def decode(self, src: Pyramid, tgt: Pyramid) -> ModelOutput:
        """The pairs ``(src row j, tgt row j)`` from two pyramids of :meth:`encode` with the
        same number of clouds."""
        b = src.points[0].shape[0]
        if tgt.points[0].shape[0] != b:
            raise ValueError(f"UnPWCSVDLO.decode: {b} source clouds against "
                             f"{tgt.points[0].shape[0]} target clouds")
        return self._decode(src, slice(0, b), tgt, slice(0, b))

    def forward_chain(self, points, normals) -> ModelOutput:
        """The pairs of B+1 consecutive clouds, ``(points[j], points[j+1])`` for j < B, each
        cloud encoded once: the same output as ``forward(points[:-1], normals[:-1],
        points[1:], normals[1:])`` (the encoder works on each cloud alone) for about half
        of the encoder's work. points, normals: (B+1, C0, 3) float32, B+1 >= 2."""
        self._check(points, normals, names=("points", "normals"))
        if points.shape[0] < 2:
            raise ValueError(f"UnPWCSVDLO.forward_chain: a chain needs at least 2 clouds, got "
                             f"{points.shape[0]}")
        n = points.shape[0]
        pyramid = self.encoder(points.contiguous(), normals.contiguous())
        return self._decode(pyramid, slice(0, n - 1), pyramid, slice(1, n))

    def _decode(self, pyr: Pyramid, src: slice, tgt_pyr: Pyramid, tgt: slice) -> ModelOutput:
        """Flows and poses of the pairs (rows ``src`` of ``pyr``, rows ``tgt`` of
        ``tgt_pyr``)."""
        split = lambda ss, ts: [(s[src], t[tgt]) for s, t in zip(ss, ts)]   # noqa: E731
        pts, nrm = split(pyr.points, tgt_pyr.points), split(pyr.normals, tgt_pyr.normals)
        ctx = split(pyr.context, tgt_pyr.context)
        src_pts = pts[0][0]
        b = src_pts.shape[0]
        feats = [t[src] for t in pyr.feats]
        cost_idx = [t[src, :, :self.cfg.cost_k].contiguous() for t in pyr.idx]
        pred_idx = [t[src, :, :self.cfg.predictor_k].contiguous() for t in pyr.idx]
        # The source's level i+1 -> i interpolation, shared with the encoder's context.
        interp = [(w_idx[src], w[src]) for w_idx, w in pyr.interp]
        head = self.cfg.head
        refine = head == "multi_svd_refine"
        per_level = head in ("multi_svd", "multi_svd_refine")

        eye = torch.eye(3, device=src_pts.device).expand(b, 3, 3)
        R, T = eye, torch.zeros(b, 3, device=src_pts.device)
        rotations, translations, levels, eigvals = [], [], [], None
        flows = [None] * 4
        carried = pred_feat = None          # flow handed down (B, C_{i+1}, 3), its features
        for i in (3, 2, 1, 0):
            s, t = pts[i]
            s_ref = (s @ R.transpose(1, 2) + T[:, None]) if (refine and i < 3) else s
            if i < 3:
                up_flow = interpolate(carried, interp[i])
                up_feat = interpolate(pred_feat, interp[i])
                src_feat = torch.cat([feats[i], up_feat.to(feats[i].dtype)], -1)
            else:
                up_flow, src_feat = None, feats[i]
            warped = s_ref if up_flow is None else s_ref + up_flow
            cost = self.costs[i](warped, ctx[i][0], t, ctx[i][1], cost_idx[i])
            pred_feat, delta = self.predictors[i](s_ref, src_feat, cost, up_flow, pred_idx[i])
            flow = delta.float() if up_flow is None else up_flow + delta.float()
            flows[i] = flow
            generated = s_ref + flow
            if per_level or i == 0:
                with torch.autocast(device_type=src_pts.device.type, enabled=False):
                    R, T, eig = self._pose(i, s_ref, generated, s, flow, t, nrm[i][1], R, T,
                                           refine)
                rotations.insert(0, R)
                translations.insert(0, T)
                levels.insert(0, i)
                if i == 0:
                    eigvals = eig
            # The flow handed to the finer level (docs/decisions.md #20).
            carried = generated - (s @ R.transpose(1, 2) + T[:, None]) if refine else flow
        return ModelOutput(rotations, translations, levels, flows, [p[0] for p in pts], eigvals)

    def _pose(self, i, s_ref, generated, s, flow, tgt, tgt_nrm, R_prev, T_prev, refine):
        head = self.cfg.head
        if head == "mlp":
            R, T = self.mlp_head(s * 0.1, flow)
            return R, T, None
        if head == "svd_po2po":
            R, T = po2po_pose(s, generated)
            return R, T, None
        dR, dT, eig = p2pl_pose(s_ref, generated, target_normals(generated, tgt, tgt_nrm))
        if refine and i < 3:
            return dR @ R_prev, (dR @ T_prev[..., None])[..., 0] + dT, eig
        return dR, dT, eig


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
