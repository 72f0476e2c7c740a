import pytest
import torch
from hypothesis import given, strategies as st

from strategies import clouds, dtypes, knn_paths, make_cloud
from unpwc_svdlo import ops
from unpwc_svdlo.ops import _reference as ref


def check_common(pts, normals):
    assert normals.shape == pts.shape and normals.dtype == pts.dtype
    assert torch.isfinite(normals).all()
    torch.testing.assert_close(normals.norm(dim=-1), torch.ones(pts.shape[:2], dtype=pts.dtype),
                               rtol=0, atol=1e-5)
    facing = (normals.double() * pts.double()).sum(-1)
    assert torch.all(facing <= 1e-6 * pts.double().norm(dim=-1).clamp(min=1))


@given(data=st.data(), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_normals_match_eigh_reference(data, dtype):
    pts = data.draw(clouds(min_n=3, max_n=50, dtype=dtype,
                           kinds=("random", "coplanar", "large", "grid", "duplicates",
                                  "collinear")))
    k = data.draw(st.integers(3, pts.shape[1]))
    got = ops.estimate_normals(pts, k)
    check_common(pts, got)
    want = ref.estimate_normals(pts, k)
    # Where the smallest eigenvalue is well separated the normal is unique up to sign, and
    # the sign is fixed by n . p <= 0 unless the point lies (almost) in its tangent plane.
    _, idx = ref.knn(pts, pts, k)
    nb = ref.group(pts.double(), idx)
    c = nb - nb.mean(2, keepdim=True)
    ev = torch.linalg.eigvalsh(c.transpose(-1, -2) @ c)
    well = (ev[..., 1] - ev[..., 0]) > 1e-3 * ev[..., 2].clamp(min=1e-30)
    if k < pts.shape[1]:  # a tie at the k-th neighbour leaves the neighbourhood open
        srt = ref._sqdist(pts[:, :, None], pts[:, None]).sort(-1).values
        well &= srt[..., k - 1] < srt[..., k]
    dots = (got.double() * want.double()).sum(-1)
    assert torch.all(dots.abs()[well] > 1 - 1e-4)
    facing = (want.double() * pts.double()).sum(-1).abs()
    signed = well & (facing > 1e-3 * pts.double().norm(dim=-1))
    assert torch.all(dots[signed] > 1 - 1e-4)


def test_normals_of_a_plane_and_a_line():
    plane = make_cloud("coplanar", 1, 200, 3)            # z = 1.5
    n = ops.estimate_normals(plane, 8)
    torch.testing.assert_close(n, torch.tensor([0.0, 0.0, -1.0]).expand(1, 200, 3),
                               rtol=0, atol=1e-5)
    line = make_cloud("collinear", 1, 100, 4)
    d = torch.nn.functional.normalize(line[0, 1] - line[0, 0], dim=0)
    n = ops.estimate_normals(line, 6)
    check_common(line, n)
    assert torch.all((n[0] @ d).abs() < 1e-3)           # orthogonal to the line


def test_normals_of_coincident_points_are_finite_units():
    pts = torch.ones(1, 10, 3)
    check_common(pts, ops.estimate_normals(pts, 5))


# ---------------------------------------------------------------- estimate_normals_at
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
@given(data=st.data(), dtype=dtypes)
def test_normals_at_equals_indexing_the_full_result(device, data, dtype):
    pts = data.draw(clouds(dtype=dtype, min_n=3, max_n=80)).to(device)
    b, n = pts.shape[:2]
    k = data.draw(st.integers(3, n))
    m = data.draw(st.integers(0, 2 * n))
    idx = torch.randint(0, n, (b, m), generator=torch.Generator().manual_seed(m)).to(device)
    full = ops.estimate_normals(pts, k)
    at = ops.estimate_normals_at(pts, idx, k)
    assert at.shape == (b, m, 3)
    assert torch.equal(at, torch.gather(full, 1, idx[..., None].expand(-1, -1, 3)))


def test_normals_at_bad_input():
    pts = torch.randn(2, 10, 3)
    with pytest.raises(TypeError, match="idx must be int64"):
        ops.estimate_normals_at(pts, torch.zeros(2, 3, dtype=torch.int32), 4)
    with pytest.raises(ValueError, match="idx must have shape"):
        ops.estimate_normals_at(pts, torch.zeros(1, 3, dtype=torch.int64), 4)
    with pytest.raises(ValueError, match=r"idx must be in \[0, N=10\)"):
        ops.estimate_normals_at(pts, torch.full((2, 3), 10), 4)
    with pytest.raises(ValueError, match=r"idx must be in \[0, N=10\)"):
        ops.estimate_normals_at(pts, torch.full((2, 3), -1), 4)
    with pytest.raises(ValueError, match="k must be in"):
        ops.estimate_normals_at(pts, torch.zeros(2, 3, dtype=torch.int64), 11)
    bad = pts.clone()
    bad[1, 4, 2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        ops.estimate_normals_at(bad, torch.zeros(2, 3, dtype=torch.int64), 4)


@pytest.mark.parametrize("path", knn_paths())
def test_normals_every_knn_path_agrees(path, variant):
    """estimate_normals and estimate_normals_at on each CPU knn path (the knn_cpu variants) match
    the eigh reference on a lidar-like cloud."""
    variant("knn_cpu", path)
    g = torch.Generator().manual_seed(5)
    pts = torch.randn(2, 2500, 3, generator=g) * torch.tensor([20.0, 20.0, 1.0])
    got = ops.estimate_normals(pts, 16)
    want = ref.estimate_normals(pts.double(), 16)
    assert torch.allclose((got.double() * want).sum(-1).abs(), torch.ones(2, 2500,
                                                                          dtype=torch.float64),
                          atol=1e-4)
    idx = torch.randint(0, 2500, (2, 700), generator=g)
    assert torch.equal(ops.estimate_normals_at(pts, idx, 16),
                       torch.stack([got[b, idx[b]] for b in range(2)]))
