"""The PointPWC layers against naive references that build the concatenated blocks the
layers avoid, in float64, plus gradcheck and the predictor's neighbourhood."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.model.layers import (CostVolume, FlowPredictor, PointConv, interpolate,
                                      interpolation, neighbours, upsample)

LEAK = torch.nn.functional.leaky_relu


def at(x, idx):
    """x (B, N, C) at idx (B, M, k) -> (B, M, k, C), by plain advanced indexing."""
    return x[torch.arange(x.shape[0])[:, None, None], idx]


def pointconv_ref(conv, points, features, query, idx):
    rel = at(points, idx) - query[:, :, None]
    grouped = torch.cat([rel, at(features, idx)], -1)                  # (B, M, k, C+3)
    out = (grouped.transpose(-1, -2) @ conv.weightnet(rel)).flatten(2)
    return LEAK(conv.linear(out), 0.1)


def cost_ref(cv, src, src_feat, tgt, tgt_feat, src_idx):
    idx = neighbours(src, tgt, cv.k)
    rel = at(tgt, idx) - src[:, :, None]
    f1 = src_feat[:, :, None].expand(-1, -1, idx.shape[-1], -1)
    cost = cv.mlp(torch.cat([f1, at(tgt_feat, idx), rel], -1))
    cost = (cv.w_point(rel) * cost).sum(2)
    rel_s = at(src, src_idx) - src[:, :, None]
    return (cv.w_patch(rel_s) * at(cost, src_idx)).sum(2)


def clouds(seed, b, n, m, c):
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)   # noqa: E731
    return rnd(b, n, 3) * 3, rnd(b, n, c), rnd(b, m, 3) * 3, rnd(b, m, c)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), b=st.integers(1, 2), n=st.integers(4, 40),
       m=st.integers(1, 20), c=st.integers(1, 6), k=st.integers(1, 8))
def test_pointconv_matches_the_concatenated_reference(seed, b, n, m, c, k):
    torch.manual_seed(seed)
    points, features, query, _ = clouds(seed, b, n, m, c)
    query = query[:, :m]
    conv = PointConv(c, 5, k).double()
    idx = neighbours(query, points, k)
    got = conv(points, features, query, idx)
    torch.testing.assert_close(got, pointconv_ref(conv, points, features, query, idx),
                               rtol=1e-10, atol=1e-10)
    # idx found by the layer itself, and a caller-supplied rel, give the same answer
    torch.testing.assert_close(conv(points, features, query), got, rtol=0, atol=0)
    rel = at(points, idx) - query[:, :, None]
    torch.testing.assert_close(conv(points, features, query, idx, rel), got,
                               rtol=1e-12, atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), b=st.integers(1, 2), n=st.integers(2, 30),
       m=st.integers(2, 30), c1=st.integers(1, 5), c2=st.integers(1, 5), k=st.integers(1, 6))
def test_cost_volume_matches_the_concatenated_reference(seed, b, n, m, c1, c2, k):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(b, n, 3, generator=g, dtype=torch.float64) * 3 + 20.0  # far from 0
    tgt = torch.randn(b, m, 3, generator=g, dtype=torch.float64) * 3 + 20.0
    sf = torch.randn(b, n, c1, generator=g, dtype=torch.float64)
    tf = torch.randn(b, m, c2, generator=g, dtype=torch.float64)
    cv = CostVolume(c1 + c2, [6, 4], k).double()
    src_idx = neighbours(src, src, k)
    torch.testing.assert_close(cv(src, sf, tgt, tf, src_idx),
                               cost_ref(cv, src, sf, tgt, tf, src_idx), rtol=1e-9, atol=1e-9)


def test_layers_gradcheck_float64():
    torch.manual_seed(0)
    points, features, query, tgt_feat = clouds(1, 1, 12, 6, 2)
    conv = PointConv(2, 3, 4).double()
    idx = neighbours(query, points, 4)
    f = lambda p, x, q: conv(p, x, q, idx)   # noqa: E731  (fixed neighbourhoods)
    assert torch.autograd.gradcheck(f, (points.requires_grad_(), features.requires_grad_(),
                                        query.requires_grad_()))
    cv = CostVolume(4, [3], 3).double()
    src, sf, tgt, tf = clouds(2, 1, 8, 9, 2)
    src_idx = neighbours(src, src, 3)
    g = lambda a, b, c, d: cv(a, b, c, d, src_idx)   # noqa: E731
    assert torch.autograd.gradcheck(g, tuple(t.requires_grad_() for t in (src, sf, tgt, tf)))


def test_interpolation_is_inverse_distance_over_the_three_nearest():
    dense, vals, sparse, _ = clouds(3, 2, 30, 10, 4)
    vals = vals[:, :10]
    d = torch.cdist(dense, sparse)
    near, idx = d.topk(3, largest=False)
    w = 1.0 / (near + 1e-8)
    ref = (at(vals, idx) * (w / w.sum(-1, keepdim=True))[..., None]).sum(2)
    weights = interpolation(dense, sparse)
    torch.testing.assert_close(interpolate(vals, weights), ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(upsample(dense, sparse, vals), interpolate(vals, weights),
                               rtol=0, atol=0)
    torch.testing.assert_close(weights[1].sum(-1), torch.ones(2, 30))


@pytest.mark.parametrize("cost_k, predictor_k", [(8, 3), (4, 7)])
def test_the_predictor_uses_predictor_k_nearest_neighbours(cost_k, predictor_k):
    """The flow predictor's PointConvs see the predictor_k nearest points of their own
    level (not the cost volume's cost_k), and the cost volume sees cost_k."""
    cfg = ModelConfig(num_points=(128, 64, 32, 16), width=0.125, conv_k=4, cost_k=cost_k,
                      predictor_k=predictor_k, context_points=8)
    model = UnPWCSVDLO(cfg).eval()
    seen = {"pred": [], "cost": []}
    for mod in model.predictors:
        mod.register_forward_pre_hook(lambda m, a: seen["pred"].append((a[0], a[4])))
    for mod in model.costs:
        mod.register_forward_pre_hook(lambda m, a: seen["cost"].append((a[4])))
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(1, 128, 3, generator=g) * 5
    nrm = torch.nn.functional.normalize(torch.randn(1, 128, 3, generator=g), dim=-1)
    with torch.no_grad():
        model(pts, nrm, pts + 0.1, nrm)
    assert len(seen["pred"]) == 4 and len(seen["cost"]) == 4
    for (points, idx), cidx in zip(seen["pred"], seen["cost"]):
        assert idx.shape[-1] == predictor_k and cidx.shape[-1] == cost_k
        # the same neighbours as a search for exactly that many (distances kept by refine)
        want = neighbours(points, points, predictor_k)
        dist = lambda i: (at(points, i) - points[:, :, None]).norm(dim=-1)   # noqa: E731
        torch.testing.assert_close(dist(idx), dist(want), rtol=1e-5, atol=1e-5)


def test_flow_predictor_without_convs_still_runs():
    fp = FlowPredictor(4, 3, True, [], [5], 4, 20.0)
    pts = torch.randn(1, 10, 3)
    x, delta = fp(pts, torch.randn(1, 10, 4), torch.randn(1, 10, 3), torch.randn(1, 10, 3),
                  neighbours(pts, pts, 4))
    assert x.shape == (1, 10, 5) and delta.shape == (1, 10, 3)
