"""The network: shapes per head, input errors, the pose heads against simulated ground truth
(exact flows in, exact pose out), the refinement's carried flow, gradients to every
parameter, and CPU/CUDA agreement."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from conftest import HAS_CUDA
from unpwc_svdlo.geometry import euler_to_matrix
from unpwc_svdlo.model import HEADS, ModelConfig, UnPWCSVDLO, count_parameters
from unpwc_svdlo.model.network import Encoder
from unpwc_svdlo.ops import estimate_normals

TINY = dict(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8, predictor_k=8,
            context_points=8)


def scene(n=256, seed=0):
    """A box room with a few pillars: planes in three directions, well-conditioned."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 2, generator=g) * 2 - 1
    face = torch.randint(0, 5, (n,), generator=g)
    pts = torch.zeros(n, 3)
    for f, (a, b, c, v) in enumerate([(0, 1, 2, -1.0), (0, 1, 2, 1.0), (1, 2, 0, -1.0),
                                      (1, 2, 0, 1.0), (2, 0, 1, -1.0)]):
        m = face == f
        pts[m, a], pts[m, b], pts[m, c] = u[m, 0] * 8, u[m, 1] * 8, v * 8
    pts[:, 2] *= 0.3
    return pts + 0.01 * torch.randn(n, 3, generator=g)


def pair(rot_deg=(1.0, -2.0, 5.0), t=(0.8, -0.3, 0.1), n=256):
    src = scene(n)
    R = euler_to_matrix(torch.tensor([math.radians(a) for a in rot_deg]))
    T = torch.tensor(t)
    tgt = src @ R.T + T
    nrm = lambda p: estimate_normals(p[None], 8)[0]   # noqa: E731
    return src, nrm(src), tgt, nrm(tgt), R, T


def batch(*ts):
    return [t[None].contiguous() for t in ts]


@pytest.mark.parametrize("head", HEADS)
def test_shapes_and_levels_per_head(head):
    model = UnPWCSVDLO(ModelConfig(head=head, **TINY))
    src, sn, tgt, tn, _, _ = pair()
    s = torch.stack([src, tgt]), torch.stack([sn, tn])
    t = torch.stack([tgt, src]), torch.stack([tn, sn])
    out = model(s[0], s[1], t[0], t[1])
    assert out.levels == ([0, 1, 2, 3] if head.startswith("multi") else [0])
    assert len(out.rotations) == len(out.translations) == len(out.levels)
    for R, T in zip(out.rotations, out.translations):
        assert R.shape == (2, 3, 3) and T.shape == (2, 3)
        assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5)
    assert [f.shape[1] for f in out.flows] == list(TINY["num_points"])
    assert [p.shape[1] for p in out.points] == list(TINY["num_points"])
    assert (out.eigvals is None) == (head in ("mlp", "svd_po2po"))
    if out.eigvals is not None:
        assert out.eigvals.shape == (2, 6)
        assert bool((out.eigvals[:, 1:] >= out.eigvals[:, :-1]).all())


def test_default_sizes_like_pointpwc():
    n = count_parameters(UnPWCSVDLO(ModelConfig()))
    assert 6.5e6 < n < 8.5e6, n
    assert count_parameters(UnPWCSVDLO(ModelConfig.lite())) < 1e6


def test_bad_inputs_raise_clearly():
    model = UnPWCSVDLO(ModelConfig(**TINY))
    src, sn, tgt, tn = batch(*pair()[:4])
    with pytest.raises(ValueError, match=r"src_pts must have shape \(B, 256, 3\)"):
        model(src[:, :100], sn, tgt, tn)
    with pytest.raises(ValueError, match="float32"):
        model(src.double(), sn, tgt, tn)
    with pytest.raises(TypeError, match="tgt_nrm must be a torch tensor"):
        model(src, sn, tgt, tn.numpy())
    with pytest.raises(ValueError, match="same batch size"):
        model(src, sn, torch.cat([tgt, tgt]), torch.cat([tn, tn]))
    with pytest.raises(ValueError, match="head must be one of"):
        ModelConfig(head="svd")
    with pytest.raises(ValueError, match="non-increasing"):
        ModelConfig(num_points=(64, 128, 32, 16))


def _chain(clouds: int, seed: int):
    """``clouds`` consecutive frames of the room, each moved a little more."""
    pts, nrm = [], []
    for j in range(clouds):
        src, sn, tgt, tn, _, _ = pair(rot_deg=(0.3 * j, -0.2 * j, 1.5 * j),
                                      t=(0.5 * j, 0.1 * j, 0.0))
        g = torch.Generator().manual_seed(seed + j)
        pts.append(tgt + 0.02 * torch.randn(tgt.shape, generator=g))
        nrm.append(tn)
    return torch.stack(pts), torch.stack(nrm)


@settings(max_examples=6, deadline=None)
@given(clouds=st.integers(2, 5), seed=st.integers(0, 1000),
       head=st.sampled_from(["multi_svd_refine", "svd_po2pl", "mlp"]))
def test_chain_equals_its_pairs(clouds, seed, head):
    """forward_chain on B+1 consecutive clouds gives what forward gives on their B pairs:
    the encoder sees each cloud alone, so encoding it once changes no value."""
    torch.manual_seed(seed)
    model = UnPWCSVDLO(ModelConfig(head=head, **TINY)).eval()
    p, n = _chain(clouds, seed)
    with torch.no_grad():
        got = model.forward_chain(p, n)
        want = model(p[:-1], n[:-1], p[1:], n[1:])
    assert got.levels == want.levels
    for x, y in zip([*got.rotations, *got.translations, *got.flows, *got.points],
                    [*want.rotations, *want.translations, *want.flows, *want.points]):
        assert x.shape[0] == clouds - 1
        torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-6)


@settings(max_examples=6, deadline=None)
@given(pairs=st.integers(1, 3), seed=st.integers(0, 1000),
       head=st.sampled_from(["multi_svd_refine", "svd_po2pl", "mlp"]))
def test_encode_then_decode_equals_forward(pairs, seed, head):
    """decode(encode(a), encode(b)) is forward(a, b): the encoder sees each cloud alone, so a
    frame encoded once serves both pairs it is in."""
    torch.manual_seed(seed)
    model = UnPWCSVDLO(ModelConfig(head=head, **TINY)).eval()
    p, n = _chain(pairs + 1, seed)
    with torch.no_grad():
        got = model.decode(model.encode(p[:-1], n[:-1]), model.encode(p[1:], n[1:]))
        want = model(p[:-1], n[:-1], p[1:], n[1:])
    assert got.levels == want.levels
    for x, y in zip([*got.rotations, *got.translations, *got.flows, *got.points],
                    [*want.rotations, *want.translations, *want.flows, *want.points]):
        torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-6)


def test_decode_refuses_pyramids_of_different_sizes():
    model = UnPWCSVDLO(ModelConfig(**TINY)).eval()
    p, n = _chain(3, 0)
    with torch.no_grad():
        a, b = model.encode(p[:2], n[:2]), model.encode(p[:1], n[:1])
        with pytest.raises(ValueError, match="2 source clouds against 1 target clouds"):
            model.decode(a, b)
        with pytest.raises(ValueError, match=r"points must have shape \(B, 256, 3\)"):
            model.encode(p[:, :100], n[:, :100])


def test_chain_gradients_reach_every_parameter_like_pairs():
    """A chain trains like its pairs: the same loss, the same gradients (each cloud's
    encoding gets the gradient of both pairs it is in)."""
    torch.manual_seed(0)
    model = UnPWCSVDLO(ModelConfig(**TINY))
    p, n = _chain(3, 1)
    grads = []
    for call in (lambda: model.forward_chain(p, n), lambda: model(p[:-1], n[:-1], p[1:], n[1:])):
        model.zero_grad()
        out = call()
        (sum(t.square().sum() for t in out.translations) + out.flows[0].square().mean()).backward()
        grads.append({k: v.grad.clone() for k, v in model.named_parameters()
                      if v.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) == \
        sum(1 for _ in model.parameters())
    for k in grads[0]:
        torch.testing.assert_close(grads[0][k], grads[1][k], atol=1e-5, rtol=1e-4)


def test_chain_bad_inputs_raise_clearly():
    model = UnPWCSVDLO(ModelConfig(**TINY))
    p, n = _chain(3, 0)
    with pytest.raises(ValueError, match="at least 2 clouds, got 1"):
        model.forward_chain(p[:1], n[:1])
    with pytest.raises(ValueError, match=r"points must have shape \(B, 256, 3\)"):
        model.forward_chain(p[:, :100], n[:, :100])
    with pytest.raises(ValueError, match="all 2 inputs need the same batch size"):
        model.forward_chain(p, n[:2])
    with pytest.raises(TypeError, match="normals must be a torch tensor"):
        model.forward_chain(p, n.numpy())


class ExactFlow(nn.Module):
    """Stands in for a flow predictor: outputs the update that makes the level's flow the
    simulated ground truth (``target`` = R* S^i + T*), or no update when ``target`` is None."""

    def __init__(self, inner, target):
        super().__init__()
        self.inner, self.target = inner, target

    def forward(self, points, feats, cost, flow, idx):
        feat, delta = self.inner(points, feats, cost, flow, idx)
        if self.target is None:
            return feat, torch.zeros_like(delta)
        carried = 0 if flow is None else flow
        return feat, self.target - points - carried


def with_exact_flows(model, src, R, T, levels=(0, 1, 2, 3)):
    enc = model.encoder(src, src)   # normals do not move points: the pyramid's S^i
    for i in range(4):
        target = enc.points[i] @ R.T + T if i in levels else None
        model.predictors[i] = ExactFlow(model.predictors[i], target)
    return model


def test_refine_head_recovers_rotation_exactly_from_exact_flows():
    """Each level re-linearises around the coarser pose (Gauss-Newton), so a 5-degree
    motion, which one linearised solve gets wrong by ~1e-3, comes out exact at level 0."""
    src, sn, tgt, tn, R, T = pair()
    model = with_exact_flows(UnPWCSVDLO(ModelConfig(**TINY)), src[None], R, T)
    with torch.no_grad():
        out = model(*batch(src, sn, tgt, tn))
    err = [float((Ri[0] - R).abs().max()) for Ri in out.rotations]
    assert err[3] > 1e-4                       # one linearised solve: not exact
    assert err[0] < 1e-5 and float((out.T[0] - T).abs().max()) < 1e-4
    assert err[2] < err[3] * 1e-2 and err[0] <= err[2]


@pytest.mark.parametrize("head", ["svd_po2pl", "multi_svd"])
def test_p2pl_heads_exact_for_translation(head):
    src, sn, tgt, tn, R, T = pair(rot_deg=(0, 0, 0))
    model = with_exact_flows(UnPWCSVDLO(ModelConfig(head=head, **TINY)), src[None], R, T)
    with torch.no_grad():
        out = model(*batch(src, sn, tgt, tn))
    for Ri, Ti in zip(out.rotations, out.translations):
        assert torch.allclose(Ri[0], torch.eye(3), atol=1e-5)
        assert torch.allclose(Ti[0], T, atol=1e-4)


def test_po2po_head_exact_for_any_rotation():
    src, sn, tgt, tn, R, T = pair(rot_deg=(10, -20, 40))
    model = with_exact_flows(UnPWCSVDLO(ModelConfig(head="svd_po2po", **TINY)), src[None], R, T)
    with torch.no_grad():
        out = model(*batch(src, sn, tgt, tn))
    assert torch.allclose(out.R[0], R, atol=1e-5) and torch.allclose(out.T[0], T, atol=1e-4)


@pytest.mark.parametrize("head,expect_double", [("multi_svd_refine", False), ("multi_svd", False)])
def test_carried_flow_does_not_count_the_motion_twice(head, expect_double):
    """Only level 3 predicts (the exact flow); finer levels add nothing. The refined source
    already holds level 3's motion, so the carried flow must be its non-rigid residual:
    the final pose stays at the true motion instead of doubling it. Without refinement the
    full flow is carried, and the source is not moved, so it stays right too."""
    src, sn, tgt, tn, R, T = pair(rot_deg=(0, 0, 2.0), t=(1.0, 0.2, 0.0))
    model = with_exact_flows(UnPWCSVDLO(ModelConfig(head=head, **TINY)), src[None], R, T,
                             levels=(3,))
    with torch.no_grad():
        out = model(*batch(src, sn, tgt, tn))
    assert float((out.T[0] - T).norm()) < 0.05 * float(T.norm())
    assert float((out.R[0] - R).abs().max()) < 5e-3


def test_full_flow_carried_with_refine_would_double_the_motion(monkeypatch):
    """The alternative the docs reject, shown to fail: carry the full flow while refining."""
    import unpwc_svdlo.model.network as net
    src, sn, tgt, tn, R, T = pair(rot_deg=(0, 0, 0), t=(1.0, 0.0, 0.0))
    model = with_exact_flows(UnPWCSVDLO(ModelConfig(**TINY)), src[None], R, T, levels=(3,))
    orig = net.interpolate
    calls = []

    def full_flow_interpolate(values, weights):
        if values.shape[-1] == 3:
            calls.append(1)
            values = values + torch.tensor([1.0, 0.0, 0.0])   # residual + rigid = full flow
        return orig(values, weights)
    monkeypatch.setattr(net, "interpolate", full_flow_interpolate)
    with torch.no_grad():
        out = model(*batch(src, sn, tgt, tn))
    assert calls and float(out.T[0, 0]) > 1.8     # counted twice at the finest level


@pytest.mark.parametrize("head", HEADS)
def test_gradients_reach_every_parameter(head):
    torch.manual_seed(0)
    model = UnPWCSVDLO(ModelConfig(head=head, **TINY))
    src, sn, tgt, tn = batch(*pair()[:4])
    out = model(src, sn, tgt, tn)
    loss = sum((R - torch.eye(3)).square().sum() + T.square().sum()
               for R, T in zip(out.rotations, out.translations))
    loss.backward()
    missing = [n for n, p in model.named_parameters()
               if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing, missing


def test_frozen_pyramid_is_deterministic():
    model = UnPWCSVDLO(ModelConfig(**TINY)).eval()
    args = batch(*pair()[:4])
    with torch.no_grad():
        a, b = model(*args), model(*args)
    assert torch.equal(a.R, b.R) and torch.equal(a.T, b.T)
    assert isinstance(model.encoder, Encoder)


@pytest.mark.cuda
@pytest.mark.skipif(not HAS_CUDA, reason="needs CUDA")
@pytest.mark.parametrize("head", HEADS)
def test_cpu_and_cuda_forward_agree(head):
    torch.manual_seed(0)
    model = UnPWCSVDLO(ModelConfig(head=head, **TINY)).eval()
    args = batch(*pair()[:4])
    with torch.no_grad():
        a = model(*args)
        b = model.cuda()(*[t.cuda() for t in args])
    for x, y in zip(a.rotations + a.translations + a.flows,
                    b.rotations + b.translations + b.flows):
        assert torch.allclose(x, y.cpu(), atol=2e-4, rtol=1e-3)
