import pytest
import torch
from hypothesis import given, strategies as st

from strategies import clouds, dtypes, knn_paths, make_cloud, scoped_variant
from unpwc_svdlo import ops
from unpwc_svdlo.ops import _reference as ref


def check_knn(query, refpts, k):
    dist, idx = ops.knn(query, refpts, k)
    rdist, ridx = ref.knn(query, refpts, k)
    b, m = query.shape[:2]
    assert dist.shape == (b, m, k) and idx.shape == (b, m, k) and idx.dtype == torch.int64
    if m == 0:
        return dist, idx
    assert torch.equal(dist, rdist)                      # same rounding, exactly
    assert torch.all(dist[..., 1:] >= dist[..., :-1])    # ascending
    # Indices are valid, distinct per row and give back their distances.
    assert int(idx.min()) >= 0 and int(idx.max()) < refpts.shape[1]
    nb = ops.group(refpts, idx)
    assert torch.equal(ref._sqdist(query[:, :, None, :], nb), dist)
    sorted_idx = idx.sort(-1).values
    assert torch.all(sorted_idx[..., 1:] != sorted_idx[..., :-1])
    # Where the k-th distance is not tied with the (k+1)-th, the neighbour sets agree (with
    # equal distances above, the order then agrees up to ties).
    full = ref._sqdist(query[:, :, None, :], refpts[:, None, :, :])
    srt = full.sort(-1).values
    if k < refpts.shape[1]:
        clear = srt[..., k - 1] < srt[..., k]
    else:
        clear = torch.ones_like(srt[..., 0], dtype=torch.bool)
    assert torch.equal(idx.sort(-1).values[clear], ridx.sort(-1).values[clear])
    return dist, idx


@given(data=st.data(), dtype=dtypes)
def test_knn_matches_brute_force(data, dtype):
    refpts = data.draw(clouds(dtype=dtype))
    b, n = refpts.shape[:2]
    m = data.draw(st.integers(0, 30))
    query = make_cloud("random", b, m, data.draw(st.integers(0, 1000)), dtype) if m else \
        refpts[:, :0]
    if data.draw(st.booleans()) and m:
        query = refpts[:, :min(m, n)]
    k = data.draw(st.integers(1, n))
    check_knn(query.contiguous(), refpts, k)


def test_knn_self_includes_itself_and_lidar_scale():
    pts = torch.randn(3, 2000, 3) * torch.tensor([30.0, 30.0, 2.0])
    dist, idx = check_knn(pts, pts, 16)
    assert torch.all(dist[..., 0] == 0)
    assert torch.equal(idx[..., 0], torch.arange(2000).expand(3, -1))


def test_knn_no_range_cap():
    refpts = torch.tensor([[[0.0, 0.0, 0.0], [5000.0, 0.0, 0.0]]])
    query = torch.tensor([[[-9000.0, 0.0, 0.0]]])
    dist, idx = ops.knn(query, refpts, 2)
    assert idx.tolist() == [[[0, 1]]]
    assert dist.tolist() == [[[9000.0**2, 14000.0**2]]]


def test_knn_gradcheck():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 7, 3, dtype=torch.float64, generator=g, requires_grad=True)
    r = torch.randn(2, 9, 3, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda q, r: ops.knn(q, r, 4)[0], (q, r))


def test_knn_grad_matches_reference():
    q = torch.randn(2, 30, 3, requires_grad=True)
    r = torch.randn(2, 40, 3, requires_grad=True)
    w = torch.randn(2, 30, 5)
    (ops.knn(q, r, 5)[0] * w).sum().backward()
    gq, gr = q.grad.clone(), r.grad.clone()
    q.grad = r.grad = None
    (ref.knn(q, r, 5)[0] * w).sum().backward()
    torch.testing.assert_close(gq, q.grad)
    torch.testing.assert_close(gr, r.grad)


# --- The float32 SIMD search (csrc/knn/flat_knn.h) and nanoflann: every path, one answer ---

PATHS = knn_paths()


def check_exact(query, refpts, k):
    """The SIMD search returns exactly the reference's stable sort, ties included."""
    dist, idx = ops.knn(query, refpts, k)
    rdist, ridx = ref.knn(query, refpts, k)
    assert torch.equal(dist, rdist)
    assert torch.equal(idx, ridx)


@pytest.mark.parametrize("path", PATHS)
@given(data=st.data())
def test_knn_every_path_matches_brute_force(path, data):
    with scoped_variant("knn_cpu", path):
        _every_path_case(path, data)


def _every_path_case(path, data):
    refpts = data.draw(clouds(max_n=300))
    b, n = refpts.shape[:2]
    m = data.draw(st.integers(1, 120))
    self_query = data.draw(st.booleans())
    query = refpts if self_query else make_cloud(
        data.draw(st.sampled_from(["random", "large", "grid"])), b, m,
        data.draw(st.integers(0, 1000)))
    k = data.draw(st.integers(1, min(n, 70)))
    check_knn(query.contiguous(), refpts, k)
    if path != "kdtree" and k <= 64:
        check_exact(query.contiguous(), refpts, k)


@pytest.mark.parametrize("path", [p for p in PATHS if p != "kdtree"])
@pytest.mark.parametrize("k", [1, 8, 16, 17, 32, 40, 64])
def test_knn_simd_exact_at_lidar_scale(path, k, variant):
    """Many leaves, every top-K width, self queries and a far-off query cloud (a large
    bound R), exact against the reference including ties (a grid cloud)."""
    variant("knn_cpu", path)
    g = torch.Generator().manual_seed(k)
    pts = torch.randn(2, 3000, 3, generator=g) * torch.tensor([30.0, 30.0, 2.0])
    check_exact(pts, pts, k)
    far = torch.randn(2, 200, 3, generator=g) * 5 + torch.tensor([400.0, -300.0, 50.0])
    check_exact(far, pts, k)
    grid = torch.randint(-6, 7, (1, 2197, 3), generator=g).float()
    check_exact(grid, grid, k)


def test_knn_above_the_simd_size_limit_uses_the_tree():
    """Beyond 65536 reference points (and for k > 64) the op goes through nanoflann; both
    sides of the limit give the reference's distances."""
    g = torch.Generator().manual_seed(3)
    query = torch.randn(1, 50, 3, generator=g) * 20
    for n in (65536, 65537):
        refpts = torch.randn(1, n, 3, generator=g) * 20
        check_knn(query, refpts, 8)
    small = torch.randn(1, 300, 3, generator=g)
    check_knn(small, small, 65)


def test_kernel_variant_names_are_checked_and_the_choice_comes_back():
    from unpwc_svdlo import _C
    with pytest.raises(ValueError, match="knn_cpu takes auto, avx512, avx2, kdtree; got fastest"):
        with ops.kernel_variant("knn_cpu", "fastest"):
            pass
    with pytest.raises(ValueError, match="unknown op"):
        with ops.kernel_variant("knn_gpu", "auto"):
            pass
    pts = torch.randn(1, 300, 3)
    want = ops.knn(pts, pts, 5)
    with ops.kernel_variant("knn_cpu", "kdtree"):
        assert _C._variant("knn_cpu") == "kdtree"
        with ops.kernel_variant("knn_cpu", "auto"):
            assert _C._variant("knn_cpu") == "auto"
        assert torch.equal(ops.knn(pts, pts, 5)[0], want[0])
    assert _C._variant("knn_cpu") == "auto"


def test_the_cuda_variants_left_are_the_fps_kernels():
    # Only fps_cuda keeps CUDA variants (the kernel for devices without pruned2's shared
    # memory); knn_cuda, p2pl_cuda and p2pl_cuda_reduce were single-kernel ops once their
    # losing variants went, so they are unknown ops. The table is there in CPU builds too.
    with pytest.raises(ValueError, match="fps_cuda takes auto, pruned2, pruned; got block"):
        with ops.kernel_variant("fps_cuda", "block"):
            pass
    for op in ("knn_cuda", "p2pl_cuda", "p2pl_cuda_reduce"):
        with pytest.raises(ValueError, match="unknown op"):
            with ops.kernel_variant(op, "auto"):
                pass
