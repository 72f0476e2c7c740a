"""The training loss against a naive torch reference, its zero, its gradients and its mask."""

import pytest
import torch
from hypothesis import given, strategies as st

from unpwc_svdlo.geometry import euler_to_matrix
from unpwc_svdlo.train import loss_normals, pad_clouds, unsupervised_loss


def naive_loss(R, T, srcs, tgts, nrms):
    """sum over levels of mean over samples of mean over points of |(R s + T - s') . n'|,
    s' = argmin over the whole target (torch.cdist), one sample at a time."""
    total = 0.0
    for Ri, Ti in zip(R, T):
        per = []
        for b, (s, t, n) in enumerate(zip(srcs, tgts, nrms)):
            moved = s @ Ri[b].T + Ti[b]
            j = torch.cdist(moved, t).argmin(1)
            per.append(((moved - t[j]) * n[j]).sum(1).abs().mean())
        total = total + torch.stack(per).mean()
    return total


def random_pose(g, b, scale=0.2, dtype=torch.float64):
    r = (torch.rand(b, 3, generator=g, dtype=dtype) - 0.5) * scale
    t = (torch.rand(b, 3, generator=g, dtype=dtype) - 0.5) * 10 * scale
    return euler_to_matrix(r), t


def ragged(g, sizes, dtype=torch.float64):
    return [torch.randn(m, 3, generator=g, dtype=dtype) * 5 for m in sizes]


@given(b=st.integers(1, 3), levels=st.integers(1, 4), seed=st.integers(0, 10_000),
       data=st.data())
def test_loss_matches_a_naive_reference(b, levels, seed, data):
    g = torch.Generator().manual_seed(seed)
    src_sizes = data.draw(st.lists(st.integers(1, 30), min_size=b, max_size=b))
    tgt_sizes = data.draw(st.lists(st.integers(3, 30), min_size=b, max_size=b))
    srcs, tgts = ragged(g, src_sizes), ragged(g, tgt_sizes)
    nrms = [loss_normals(t, 16) for t in tgts]
    poses = [random_pose(g, b) for _ in range(levels)]
    R, T = [p[0] for p in poses], [p[1] for p in poses]
    src, src_mask = pad_clouds(srcs)
    tgt, tgt_n, _ = pad_clouds(tgts, nrms)
    got = unsupervised_loss(R, T, list(range(levels)), src, tgt, tgt_n, src_mask)
    want = naive_loss(R, T, srcs, tgts, nrms)
    torch.testing.assert_close(got.total, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(torch.stack(list(got.per_level.values())).sum(), got.total)
    assert list(got.per_level) == list(range(levels))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_loss_is_exactly_zero_at_the_true_motion(dtype):
    g = torch.Generator().manual_seed(3)
    srcs = ragged(g, [40, 25], dtype)
    R, T = random_pose(g, 2, dtype=dtype)
    # The target is exactly the moved source (same expression as the loss evaluates).
    tgts = [point_to_plane_moved(s, R[i], T[i]) for i, s in enumerate(srcs)]
    nrms = [loss_normals(t, 16) for t in tgts]
    src, mask = pad_clouds(srcs)
    tgt, tgt_n, _ = pad_clouds(tgts, nrms)
    out = unsupervised_loss([R, R], [T, T], [0, 1], src, tgt, tgt_n, mask)
    assert out.total.item() == 0.0 and out.total.dtype == dtype
    wrong = unsupervised_loss([R], [T + 0.1], [0], src, tgt, tgt_n, mask)
    assert wrong.total.item() > 0


def point_to_plane_moved(s, R, T):
    return (s[None] @ R[None].transpose(1, 2) + T[None, None, :])[0]


def test_gradients_reach_rotation_and_translation():
    g = torch.Generator().manual_seed(5)
    srcs, tgts = ragged(g, [30, 20], torch.float32), ragged(g, [35, 28], torch.float32)
    nrms = [loss_normals(t) for t in tgts]
    src, mask = pad_clouds(srcs)
    tgt, tgt_n, _ = pad_clouds(tgts, nrms)
    r = torch.full((2, 3), 0.05, requires_grad=True)
    T = torch.full((2, 3), 0.3, requires_grad=True)
    out = unsupervised_loss([euler_to_matrix(r)], [T], [0], src, tgt, tgt_n, mask)
    out.total.backward()
    for grad in (r.grad, T.grad):
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
    # Both samples get a gradient (each contributes through its own mean).
    assert (T.grad.abs().sum(1) > 0).all()


def test_the_mask_excludes_padded_source_points():
    g = torch.Generator().manual_seed(8)
    srcs, tgts = ragged(g, [12, 30]), ragged(g, [20, 22])
    nrms = [loss_normals(t) for t in tgts]
    R, T = random_pose(g, 2)
    src, mask = pad_clouds(srcs)
    tgt, tgt_n, _ = pad_clouds(tgts, nrms)
    base = unsupervised_loss([R], [T], [0], src, tgt, tgt_n, mask).total
    garbage = src.clone()
    garbage[0, 12:] = 1e3                     # far from everything: huge residuals if counted
    again = unsupervised_loss([R], [T], [0], garbage, tgt, tgt_n, mask).total
    assert torch.equal(base, again)
    unmasked = unsupervised_loss([R], [T], [0], garbage, tgt, tgt_n, None).total
    assert unmasked > base + 10
    # Each sample is averaged over its own valid points: sample 0 alone gives its own mean.
    alone = unsupervised_loss([R[:1]], [T[:1]], [0], src[:1, :12], tgt[:1, :20],
                              tgt_n[:1, :20]).total
    two = naive_loss([R[:1]], [T[:1]], srcs[:1], tgts[:1], nrms[:1])
    torch.testing.assert_close(alone, two)


def test_pad_clouds_repeats_the_last_point_and_masks_it():
    a, b = torch.arange(6.).view(2, 3), torch.arange(12.).view(4, 3)
    na, nb = -a, -b
    pts, nrm, mask = pad_clouds([a, b], [na, nb])
    assert pts.shape == (2, 4, 3) and nrm.shape == (2, 4, 3)
    assert mask.tolist() == [[True, True, False, False], [True] * 4]
    assert torch.equal(pts[0, 2:], a[1].expand(2, 3))
    assert torch.equal(nrm[0, 2:], na[1].expand(2, 3))
    assert torch.equal(pts[1], b)
    with pytest.raises(ValueError, match="empty cloud"):
        pad_clouds([a, torch.zeros(0, 3)])
    with pytest.raises(ValueError, match="one tensor per cloud"):
        pad_clouds([a, b], [na])


def test_loss_normals_on_small_clouds_and_bad_input():
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(5, 3, generator=g)
    n = loss_normals(pts, 16)          # k falls back to the cloud size
    torch.testing.assert_close(n.norm(dim=1), torch.ones(5))
    with pytest.raises(ValueError, match="at least 3 points"):
        loss_normals(pts[:2])
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        loss_normals(pts[None])


def test_bad_loss_arguments():
    src = torch.randn(2, 5, 3)
    R, T = torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3)
    with pytest.raises(ValueError, match="per pose level"):
        unsupervised_loss([R], [T, T], [0], src, src, src)
    with pytest.raises(ValueError, match="src_mask"):
        unsupervised_loss([R], [T], [0], src, src, src, torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="no valid source point"):
        unsupervised_loss([R], [T], [0], src, src, src, torch.zeros(2, 5, dtype=torch.bool))
