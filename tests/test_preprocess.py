import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

from unpwc_svdlo import ops
from unpwc_svdlo.data.preprocess import (PreprocessConfig, drop_lowest, prepare_for_loss,
                                         preprocess, remove_ground)


@given(n=st.integers(1, 200), frac=st.sampled_from([0.0, 0.25, 0.5, 0.9]),
       seed=st.integers(0, 1000), ties=st.booleans())
def test_drop_lowest_equals_a_stable_sort(n, frac, seed, ties):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=g)
    if ties:
        pts[:, 2] = torch.randint(0, 3, (n,), generator=g).float()
    got = drop_lowest(pts, frac)
    keep = torch.sort(pts[:, 2], stable=True).indices[int(n * frac):]
    assert torch.equal(got, pts[torch.sort(keep).values])


def street(n=40_000, seed=0):
    g = torch.Generator().manual_seed(seed)
    ground = torch.cat([torch.rand(n, 2, generator=g) * 60 - 30,
                        -1.73 + 0.01 * torch.randn(n, 1, generator=g)], 1)
    wall = torch.cat([torch.rand(n // 2, 1, generator=g) * 60 - 30,
                      torch.full((n // 2, 1), 8.0), torch.rand(n // 2, 1, generator=g) * 6 - 1.7],
                     1)
    return torch.cat([ground, wall])


def test_preprocess_fixes_the_count_both_ways():
    cfg = PreprocessConfig(num_points=500)
    pts, nrm = preprocess(street(), cfg)
    assert pts.shape == (500, 3) and nrm.shape == (500, 3)
    torch.testing.assert_close(nrm.norm(dim=1), torch.ones(500), rtol=0, atol=1e-5)
    # Too many cells: the kept ones are those holding the most points.
    kept_cells = ops.voxel_mean(drop_lowest(street(), 0.5), 0.3)
    counts = kept_cells[1]
    threshold = torch.sort(counts, descending=True).values[499]
    centres = kept_cells[0]
    chosen = torch.isin(centres.view(-1, 3)[:, 0] * 1e6 + centres[:, 1] * 1e3 + centres[:, 2],
                        pts[:, 0] * 1e6 + pts[:, 1] * 1e3 + pts[:, 2])
    assert int(counts[chosen].min()) >= int(threshold)
    # Too few cells: existing points repeat.
    pts2, _ = preprocess(street(600), PreprocessConfig(num_points=8192))
    assert pts2.shape == (8192, 3)
    assert torch.unique(pts2, dim=0).shape[0] < 8192


def test_preprocess_is_deterministic_and_checks_input():
    a = preprocess(street().numpy())
    b = preprocess(street())
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    bad = street()
    bad[5, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        preprocess(bad)
    with pytest.raises(ValueError, match=r"\(N, >=3\)"):
        preprocess(torch.zeros(10, 2))
    with pytest.raises(TypeError, match="numpy array or a torch tensor"):
        preprocess([[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="fewer than 3"):
        preprocess(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="drop_lowest"):
        PreprocessConfig(drop_lowest=1.0)


def test_ransac_removes_a_sloped_ground_and_keeps_the_wall():
    pts = street()
    slope = torch.tensor([0.03, -0.02])
    pts[:40_000, 2] += pts[:40_000, :2] @ slope           # tilt the ground
    kept = remove_ground(pts, PreprocessConfig())
    assert kept.shape[0] < 0.1 * 40_000 + 20_000             # the ground is gone
    walls = (kept[:, 1] - 8.0).abs() < 1e-4
    assert int(walls.sum()) > 0.9 * 20_000                  # the wall is kept
    cloud = prepare_for_loss(pts)
    assert cloud.shape[1] == 3 and cloud.shape[0] < kept.shape[0]
    # loss_remove_ground=False: the voxel means of the whole scan, ground too
    keep = PreprocessConfig(loss_remove_ground=False)
    whole = prepare_for_loss(pts, keep)
    torch.testing.assert_close(whole, ops.voxel_mean(pts, keep.loss_voxel_size)[0], rtol=0,
                               atol=0)
    ground = (pts[:40_000, 2] + 1.73 - pts[:40_000, :2] @ slope).abs().max()
    on_plane = lambda c: int(((c[:, 2] + 1.73 - c[:, :2] @ slope).abs() <= ground).sum())
    assert on_plane(whole) > 10_000 and on_plane(cloud) < 0.1 * on_plane(whole)
    with pytest.raises(TypeError, match="loss_remove_ground"):
        PreprocessConfig(loss_remove_ground="no")


@given(n=st.integers(1, 400), maxc=st.integers(1, 6), seed=st.integers(0, 10**6),
       frac=st.floats(0.01, 1.0))
def test_most_filled_is_the_stable_sort_selection(n, maxc, seed, frac):
    """The O(V) cell selection equals sorting by count (stable: ties to the earlier cell)."""
    from unpwc_svdlo.data.preprocess import most_filled
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(1, maxc + 1, (n,), generator=g)
    m = max(1, int(n * frac))
    want = torch.sort(torch.sort(-counts, stable=True).indices[:m]).values
    assert torch.equal(most_filled(counts, m), want)
