"""CUDA kernels against the CPU twins and the pure-torch references, gradcheck and opcheck on
CUDA, and the CUDA error paths. Every test is marked `cuda` and skips without a GPU build."""

import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from strategies import bad_clouds, clouds, dtypes, make_cloud, p2pl_problem
from unpwc_svdlo import ops
from unpwc_svdlo.ops import _reference as ref

pytestmark = pytest.mark.cuda
_ops = torch.ops.unpwc_svdlo
DEV = "cuda"


def cu(*ts):
    out = tuple(None if t is None else t.to(DEV) for t in ts)
    return out if len(out) > 1 else out[0]


def cpu(*ts):
    out = tuple(None if t is None else t.cpu() for t in ts)
    return out if len(out) > 1 else out[0]


# ---------------------------------------------------------------- farthest point sampling
@given(pts=clouds(min_n=1, max_n=60), data=st.data(), dtype=dtypes)
def test_fps_cuda_equals_cpu_and_naive_loop(pts, data, dtype):
    pts = pts.to(dtype)
    m = data.draw(st.integers(1, pts.shape[1]))
    got = ops.farthest_point_sample(cu(pts), m)
    assert got.device.type == "cuda" and got.dtype == torch.int64 and got.shape == (pts.shape[0], m)
    # Same distances bit for bit and the same tie rule: identical indices, ties included.
    assert torch.equal(got.cpu(), ops.farthest_point_sample(pts, m))
    assert torch.equal(got.cpu(), ref.farthest_point_sample(pts, m))


# The fps_cuda variants: the 8-warp and 32-warp pruned kernels (float32, 1025..8192 points;
# pruned2 where the device has its shared memory, pruned elsewhere).
FPS_KERNELS = ["pruned2", "pruned"]


@pytest.mark.parametrize("kernel", FPS_KERNELS)
@pytest.mark.parametrize("n", [1000, 1500, 3000, 5000, 8192, 9000])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fps_cuda_every_kernel(kernel, n, dtype, variant):
    # The pruned2 and pruned kernels (float32), the register kernel (1, 2, 4, 8 points per
    # thread: float64, and float32 up to 1024 points) and the beyond-8192 kernel; lidar-like
    # anisotropy, and a grid with exact ties.
    variant("fps_cuda", kernel)
    pts = (torch.randn(2, n, 3, dtype=torch.float64) * torch.tensor([30.0, 30.0, 2.0])).to(dtype)
    grid = make_cloud("grid", 1, n, n, dtype)
    for cloud in (pts, grid):
        m = min(n, 1200)
        got = ops.farthest_point_sample(cu(cloud), m).cpu()
        assert torch.equal(got, ops.farthest_point_sample(cloud, m))


# float64 clouds of these sizes take the register kernel whatever the variant.
@pytest.mark.parametrize("kernel, dtype", [("pruned2", torch.float32), ("pruned", torch.float32),
                                           ("auto", torch.float64)])
@pytest.mark.parametrize("n", [1025, 2048, 4097, 8192])
def test_fps_cuda_every_kernel_edges(kernel, dtype, n, variant):
    # Every kernel at the edges of its range (1025: just past one point per thread, 4097, 8192:
    # full), m = 1 and m = N, batch 1 and 10, exact ties, duplicates, one repeated point.
    variant("fps_cuda", kernel)
    g = torch.Generator().manual_seed(n)
    lidar = (torch.randn(10, n, 3, generator=g, dtype=torch.float64)
             * torch.tensor([30.0, 30.0, 2.0])).to(dtype)
    same = torch.randn(1, 1, 3, generator=g).to(dtype).expand(1, n, 3)
    cases = [(lidar, min(n, 2048)), (lidar[:1], min(n, 2048)), (lidar[:1], 1), (lidar[:1], n),
             (make_cloud("grid", 2, n, n, dtype), n),
             (make_cloud("duplicates", 2, n, n + 1, dtype), n), (same.contiguous(), n)]
    for cloud, m in cases:
        got = ops.farthest_point_sample(cu(cloud), m).cpu()
        assert torch.equal(got, ops.farthest_point_sample(cloud, m)), (cloud.shape, m)
    if n == 1025:  # the naive loop itself, ties and duplicates included
        for cloud in (lidar[:1], make_cloud("grid", 1, n, 3), make_cloud("duplicates", 1, n, 4)):
            assert torch.equal(ops.farthest_point_sample(cu(cloud), n).cpu(),
                               ref.farthest_point_sample(cloud, n))


def test_fps_cuda_exact_ties_and_duplicates():
    grid = make_cloud("grid", 3, 2000, 5)         # integer grid: many exact ties
    dup = make_cloud("duplicates", 2, 1500, 6)
    for pts in (grid, dup, torch.zeros(1, 50, 3)):
        m = pts.shape[1] // 2
        assert torch.equal(ops.farthest_point_sample(cu(pts), m).cpu(),
                           ref.farthest_point_sample(pts, m))


# ---------------------------------------------------------------- knn
@given(data=st.data(), dtype=dtypes)
def test_knn_cuda_equals_reference(data, dtype):
    refpts = data.draw(clouds(dtype=dtype))
    b, n = refpts.shape[:2]
    m = data.draw(st.integers(1, 30))
    query = make_cloud("random", b, m, data.draw(st.integers(0, 1000)), dtype)
    if data.draw(st.booleans()):
        query = refpts[:, :min(m, n)].contiguous()
    k = data.draw(st.integers(1, n))
    dist, idx = ops.knn(cu(query), cu(refpts), k)
    rdist, ridx = ref.knn(query, refpts, k)
    # The register top-k keeps a stable sort's order: equal to the reference, ties included.
    assert torch.equal(dist.cpu(), rdist)
    assert torch.equal(idx.cpu(), ridx)
    cdist, cidx = ops.knn(query, refpts, k)
    assert torch.equal(dist.cpu(), cdist)
    full = ref._sqdist(query[:, :, None, :], refpts[:, None, :, :]).sort(-1).values
    clear = full[..., k - 1] < full[..., k] if k < n else torch.ones_like(full[..., 0], dtype=bool)
    assert torch.equal(idx.cpu().sort(-1).values[clear], cidx.sort(-1).values[clear])


@pytest.mark.parametrize("k", [1, 3, 4, 5, 8, 12, 16, 17, 32, 33, 64, 65, 100])
def test_knn_cuda_every_k_bucket_and_large_k(k):
    g = torch.Generator().manual_seed(k)
    refpts = torch.randn(2, 700, 3, generator=g) * 20
    query = torch.randn(2, 300, 3, generator=g) * 20
    dist, idx = ops.knn(cu(query), cu(refpts), k)
    rdist, ridx = ref.knn(query, refpts, k)
    assert torch.equal(dist.cpu(), rdist) and torch.equal(idx.cpu(), ridx)


def _clear_normals(pts, d, order, normals, k):
    """Where ``normals`` (B, N, 3) of ``pts`` (CPU) are determined: the k-th neighbour strictly
    closer than the (k+1)-th (no tie decides the neighbourhood), a smallest covariance
    eigenvalue well separated from the next, and the sign decided (as in
    test_normals_cuda_equal_cpu). ``d``, ``order``: every point's sorted squared distances to
    the cloud's points and their stable order."""
    n = pts.shape[1]
    well = d[..., k - 1] < d[..., k] if k < n else torch.ones(pts.shape[:2], dtype=torch.bool)
    nb = ref.group(pts.double(), order[..., :k])
    c = nb - nb.mean(2, keepdim=True)
    ev = torch.linalg.eigvalsh(c.transpose(-1, -2) @ c)
    well &= (ev[..., 1] - ev[..., 0]) > 1e-3 * ev[..., 2].clamp(min=1e-30)
    well &= (normals.double() * pts.double()).sum(-1).abs() > 1e-3 * pts.double().norm(dim=-1)
    return well


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_knn_and_normals_scan_on_pruned_and_unpruned_clouds(dtype):
    """The scan (knn/knn_core.cuh, which skips tiles no query of a block can use) returns the
    reference's bits: many tiles, exact ties (an integer grid, in cell order so that tiles are
    pruned), duplicates, random order (little pruning), sorted along x, every k bucket,
    partial blocks and tiles, float32 and float64. estimate_normals, on the same scan, as the
    CPU's wherever the normal is determined."""
    g = torch.Generator().manual_seed(7)
    grid = torch.stack(torch.meshgrid(*[torch.arange(17.0)] * 3, indexing="ij"), -1)
    street = torch.randn(2, 2777, 3, generator=g) * torch.tensor([30.0, 30.0, 2.0])
    clouds_ = [grid.reshape(1, -1, 3)[:, :4001],                              # ties, in order
               (torch.randn(2, 3000, 3, generator=g) * 20).round(),           # duplicates
               street,                                                        # random order
               street[:, street[0, :, 0].argsort()]]                          # sorted along x
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    for host in clouds_:
        host = host.to(dtype).contiguous()
        pts = cu(host)
        query = pts[:, ::3].contiguous()
        d, order = ref._sqdist(host[:, :, None], host[:, None]).sort(dim=-1, stable=True)
        for k in (1, 8, 16, 17, 32, 33, 64):
            rdist, ridx = ref.knn(query.cpu(), host, k)
            dist, idx = ops.knn(query, pts, k)
            assert torch.equal(dist.cpu(), rdist) and torch.equal(idx.cpu(), ridx), k
            if k >= 3:                                              # a plane needs 3
                got = ops.estimate_normals(pts, k).cpu()
                want = ops.estimate_normals(host, k)
                well = _clear_normals(host, d, order, want, k)
                assert torch.all((got - want).abs().amax(-1)[well] <= tol), k


def test_knn_cuda_no_range_cap_and_float64():
    refpts = torch.tensor([[[0.0, 0.0, 0.0], [5000.0, 0.0, 0.0]]], dtype=torch.float64)
    query = torch.tensor([[[-9000.0, 0.0, 0.0]]], dtype=torch.float64)
    dist, idx = ops.knn(cu(query), cu(refpts), 2)
    assert idx.tolist() == [[[0, 1]]]
    assert dist.tolist() == [[[9000.0 ** 2, 14000.0 ** 2]]]


def test_knn_cuda_backward_matches_cpu():
    g = torch.Generator().manual_seed(3)
    q = torch.randn(2, 40, 3, generator=g, dtype=torch.float64)
    r = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    gd = torch.randn(2, 40, 6, generator=g, dtype=torch.float64)
    _, idx = ops.knn(q, r, 6)
    want = _ops.knn_backward(gd, q, r, idx)
    got = _ops.knn_backward(*cu(gd, q, r, idx))
    for a, b in zip(got, want):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- group
@given(b=st.integers(1, 3), n=st.integers(1, 30), m=st.integers(0, 20), k=st.integers(1, 6),
       c=st.integers(1, 9), seed=st.integers(0, 10**6), dtype=dtypes)
def test_group_cuda_equals_cpu(b, n, m, k, c, seed, dtype):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(b, n, c, generator=g, dtype=torch.float64).to(dtype)
    idx = torch.randint(0, n, (b, m, k), generator=g)
    got = ops.group(*cu(feats, idx))
    assert torch.equal(got.cpu(), ops.group(feats, idx))
    assert torch.equal(got.cpu(), ref.group(feats, idx))
    grad = torch.randn(b, m, k, c, generator=g, dtype=torch.float64).to(dtype)
    gb = _ops.group_backward(*cu(grad, idx), n)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(gb.cpu(), _ops.group_backward(grad, idx, n), rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("c", [1, 2, 3, 4, 8, 32, 131])
def test_group_cuda_packed_and_unaligned(c, dtype):
    """The 16-byte packed path (c a multiple of 4 floats or 2 doubles, aligned pointers)
    and the element path for the same sizes on a features tensor that starts one element
    past an aligned address (contiguous, so group does not copy it): the same bits as the
    CPU, and a bad index still raises."""
    g = torch.Generator().manual_seed(c)
    b, n, m, k = 2, 300, 257, 9
    feats = torch.randn(b, n, c, generator=g, dtype=torch.float64).to(dtype)
    idx = torch.randint(0, n, (b, m, k), generator=g)
    want = ops.group(feats, idx)
    aligned = cu(feats)
    unaligned = torch.empty(b * n * c + 1, dtype=dtype, device=DEV)[1:].view(b, n, c)
    unaligned.copy_(aligned)
    assert unaligned.is_contiguous() and unaligned.data_ptr() % 16 != 0
    for f in (aligned, unaligned):
        assert torch.equal(ops.group(f, cu(idx)).cpu(), want)
    bad = idx.clone()
    bad[1, 200, 3] = n
    with pytest.raises(ValueError, match="outside"):
        ops.group(aligned, cu(bad))


# ---------------------------------------------------------------- voxel_mean
@given(data=st.data(), dtype=dtypes, extra=st.integers(0, 3))
def test_voxel_mean_cuda_equals_cpu_and_unique(data, dtype, extra):
    pts = data.draw(clouds(dtype=dtype, max_b=1, max_n=80))[0]
    if extra:
        pts = torch.cat([pts, torch.rand(pts.shape[0], extra, dtype=dtype)], 1)
    size = data.draw(st.sampled_from([0.05, 0.3, 1.0, 7.5, 1e3]))
    centres, counts, inverse = cpu(*ops.voxel_mean(cu(pts), size))
    cc, cn, ci = ops.voxel_mean(pts, size)
    assert torch.equal(counts, cn) and torch.equal(inverse, ci)
    assert torch.equal(centres, cc)          # same order of double sums: bit for bit
    rc, rn, ri = ref.voxel_mean(pts, size)
    assert torch.equal(counts, rn) and torch.equal(inverse, ri)
    torch.testing.assert_close(centres, rc, rtol=0, atol=0)


@pytest.mark.parametrize("case", ["scan", "u64_key", "three_pass"])
def test_voxel_mean_cuda_key_widths(case):
    g = torch.Generator().manual_seed(0)
    if case == "scan":        # lidar-like extent at 0.3 m: 32-bit keys
        pts = torch.randn(120_000, 4, generator=g) * torch.tensor([30.0, 30.0, 2.0, 1.0])
        size = 0.3
    elif case == "u64_key":   # more than 2^32 cells: 64-bit mixed-radix keys
        pts = (torch.rand(3000, 3, generator=g, dtype=torch.float64) * 2 - 1) * 100
        size = 1e-3
    else:                     # more than 2^64 cells: three stable passes
        pts = (torch.rand(3000, 3, generator=g, dtype=torch.float64) * 2 - 1) * 1e7
        size = 1e-6
    pts = torch.cat([pts, pts[:100] + 1e-9])   # shared cells
    got = cpu(*ops.voxel_mean(cu(pts), size))
    want = ops.voxel_mean(pts, size)
    for a, b in zip(got, want):
        assert torch.equal(a, b)


# ---------------------------------------------------------------- estimate_normals
@given(data=st.data(), dtype=dtypes)
def test_normals_cuda_equal_cpu(data, dtype):
    pts = data.draw(clouds(min_n=3, max_n=50, dtype=dtype))
    k = data.draw(st.integers(3, pts.shape[1]))
    got = ops.estimate_normals(cu(pts), k).cpu()
    want = ops.estimate_normals(pts, k)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got.double().norm(dim=-1), torch.ones(pts.shape[:2],
                               dtype=torch.float64), rtol=0, atol=1e-5)
    facing = (got.double() * pts.double()).sum(-1)
    assert torch.all(facing <= 1e-6 * pts.double().norm(dim=-1).clamp(min=1))
    # Same neighbours (barring ties at the k-th), same double covariance, same eig3 code:
    # equal wherever the smallest eigenvalue is well separated and the sign is decided.
    _, idx = ref.knn(pts, pts, k)
    nb = ref.group(pts.double(), idx)
    c = nb - nb.mean(2, keepdim=True)
    ev = torch.linalg.eigvalsh(c.transpose(-1, -2) @ c)
    well = (ev[..., 1] - ev[..., 0]) > 1e-3 * ev[..., 2].clamp(min=1e-30)
    if k < pts.shape[1]:
        srt = ref._sqdist(pts[:, :, None], pts[:, None]).sort(-1).values
        well &= srt[..., k - 1] < srt[..., k]
    well &= (want.double() * pts.double()).sum(-1).abs() > 1e-3 * pts.double().norm(dim=-1)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert torch.all((got - want).abs().amax(-1)[well] <= tol)


@pytest.mark.parametrize("k", [3, 8, 16, 30, 64, 70])
def test_normals_cuda_every_k_bucket(k):
    g = torch.Generator().manual_seed(k)
    uv = torch.randn(2, 500, 2, generator=g, dtype=torch.float64) * 5
    pts = torch.cat([uv, 0.3 * uv[..., :1] + 2.0 + 0.01 * torch.randn(2, 500, 1, generator=g,
                                                                      dtype=torch.float64)], -1)
    got = ops.estimate_normals(cu(pts), k).cpu()
    want = ops.estimate_normals(pts, k)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-9)


# ---------------------------------------------------------------- p2pl_solve
@given(b=st.integers(1, 4), n=st.integers(1, 5000), seed=st.integers(0, 10**6),
       weighted=st.booleans(), dtype=dtypes)
@settings(max_examples=30)
def test_p2pl_cuda_matches_cpu_and_svd(b, n, seed, weighted, dtype):
    src, tgt, nrm, w = p2pl_problem(b, n, seed, dtype)
    w = w if weighted else None
    x, ev, ne = _ops.p2pl_solve(*cu(src, tgt, nrm, w), None)
    cx, cev, cne = _ops.p2pl_solve(src, tgt, nrm, w, None)
    rx, rev = ref.p2pl_solve(src, tgt, nrm, w)
    tol = 1e-9 if dtype == torch.float64 else 1e-4    # as test_p2pl.py
    scale = cne.abs().amax(1, keepdim=True)
    assert torch.all((ne.cpu() - cne).abs() <= 0.2 * tol * scale)
    escale = rev[:, -1:].abs()
    assert torch.all((ev.cpu() - rev).abs() <= tol * escale + 1e-30)
    rtol = 1e-12 if dtype == torch.float64 else 1e-6
    kept = rev > rtol * escale
    smallest_kept = torch.where(kept, rev, torch.full_like(rev, math.inf)).min(1).values
    gap = torch.where(~kept, rev, torch.zeros_like(rev)).max(1).values
    good = (smallest_kept > 1e3 * rtol * escale[:, 0]) & (gap < 1e-3 * smallest_kept)
    cond = escale[:, 0] / smallest_kept
    for other in (cx, rx):
        err = (x.cpu() - other).norm(dim=1) / other.norm(dim=1).clamp(min=1e-12)
        assert torch.all(err[good] <= 50 * tol * cond[good].clamp(min=1))


def test_p2pl_cuda_degenerate_and_large_batch():
    # A plane: three eigenvalues vanish and x stays finite; 1000 systems at once.
    src, tgt, nrm, w = p2pl_problem(1000, 300, 1, torch.float32)
    nrm[:10] = torch.tensor([0.0, 0.0, 1.0])
    src[:10, :, 2] = 0.0
    x, ev = ops.p2pl_solve(*cu(src, tgt, nrm, w))
    cx, cev = ops.p2pl_solve(src, tgt, nrm, w)
    assert torch.isfinite(x).all()
    assert torch.all(ev[:10, :3].cpu().abs() <= 1e-5 * ev[:10, -1:].cpu())
    torch.testing.assert_close(ev.cpu(), cev, rtol=1e-4, atol=1e-4 * float(cev.abs().max()))


def _p2pl_degenerate_cases(dtype):
    """(name, src, tgt, normals, weights) of rank-deficient and awkward systems, 4 each."""
    g = torch.Generator().manual_seed(5)
    src, tgt, nrm, w = (t.double() for t in p2pl_problem(4, 700, 3, torch.float64))
    cases = []
    s, n = src.clone(), nrm.clone()
    n[:] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    s[..., 2] = 0.0
    cases.append(("plane", s, tgt, n, None))                      # three zero eigenvalues
    n = nrm.clone()
    n[:, ::2] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    n[:, 1::2] = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    cases.append(("corridor", src, tgt, n, w))                    # two normal directions
    n = nrm.clone()
    n[:] = nrm[:, :1]
    cases.append(("one normal", src, tgt, n, None))
    for rows in (1, 2, 5):                                         # rank <= N
        cases.append((f"{rows} rows", src[:, :rows], tgt[:, :rows], nrm[:, :rows], w[:, :rows]))
    ww = w.clone()
    ww[:, 3:] = 0.0
    cases.append(("zero weights", src, tgt, nrm, ww))              # three rows count
    ww = w.clone()
    ww[0] = 0.0
    cases.append(("all weights zero", src, tgt, nrm, ww))         # H = 0: x = 0, eigvals 0
    rep = src.clone()
    rep[:] = src[:, :7].repeat(1, 100, 1)
    cases.append(("repeated rows", rep, rep + 0.01, nrm[:, :7].repeat(1, 100, 1), None))
    for scale in (1e-4, 1e4):                                      # badly scaled columns
        cases.append((f"coordinates x{scale:g}", src * scale, tgt * scale, nrm, w))
    sym = torch.randn(4, 350, 3, generator=g, dtype=torch.float64)
    sym = torch.cat([sym, -sym], 1)                                 # symmetric cloud
    nsym = torch.nn.functional.normalize(sym, dim=-1)          # rotations unobservable
    shift = torch.tensor([0.02, -0.01, 0.03], dtype=torch.float64)  # b not symmetric
    cases.append(("symmetric sphere", sym, sym + 0.01 * nsym + shift, nsym, None))
    return [(name, *(None if t is None else t.to(dtype) for t in ts))
            for name, *ts in cases]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_p2pl_cuda_rank_deficient_matches_cpu(dtype):
    # Eigenvalues to tol of the largest; where the pinv's kept set is clear-cut (the dropped
    # eigenvalues far under rtol * the largest, the kept ones far above), x as the CPU's.
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    rtol = 1e-12 if dtype == torch.float64 else 1e-6
    for name, src, tgt, nrm, w in _p2pl_degenerate_cases(dtype):
        x, ev, ne = _ops.p2pl_solve(*cu(src, tgt, nrm, w), None)
        cx, cev, cne = _ops.p2pl_solve(src, tgt, nrm, w, None)
        x, ev, ne = cpu(x, ev, ne)
        assert torch.isfinite(x).all() and torch.isfinite(ev).all(), name
        assert torch.all(ev[:, :-1] <= ev[:, 1:]), name                    # ascending
        escale = cev[:, -1:].abs()
        assert torch.all((ev - cev).abs() <= tol * escale + 1e-30), name
        lam = cev.double()
        top = lam[:, -1:]
        kept = lam > rtol * top
        clear = ((lam > 1e3 * rtol * top) | (lam.abs() < 1e-3 * rtol * top)).all(1)
        small = torch.where(kept, lam, torch.full_like(lam, math.inf)).min(1).values
        cond = (top[:, 0] / small).clamp(min=1)
        err = (x - cx).norm(dim=1) / cx.norm(dim=1).clamp(min=1e-12)
        assert torch.all(err[clear] <= 50 * tol * cond[clear]), (name, err, cond)
        zero = top[:, 0] == 0                                              # nothing kept
        assert torch.all(x[zero] == 0), name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_p2pl_cuda_is_deterministic_and_per_system(dtype):
    # The partials are added in block order whatever finishes first: the same bits on every
    # run. Each system is finished by its own segment of 8 lanes, so its outputs do not depend
    # on the call's other systems or on which segment of a warp it lands in.
    src, tgt, nrm, w = cu(*p2pl_problem(64, 9000, 11, dtype))
    runs = [_ops.p2pl_solve(src, tgt, nrm, w, None) for _ in range(3)]
    for run in runs[1:]:
        for got, want in zip(run, runs[0]):
            assert torch.equal(got, want)
    for lo, hi in ((1, 2), (3, 10), (5, 64)):
        part = _ops.p2pl_solve(src[lo:hi], tgt[lo:hi], nrm[lo:hi], w[lo:hi], None)
        for got, want in zip(part, runs[0]):
            assert torch.equal(got, want[lo:hi]), (lo, hi)


def test_p2pl_cuda_bad_input():
    P, NRM, NAN, INF = bad_clouds()
    big = p2pl_problem(3, 5000, 4, torch.float32)             # several blocks per system
    bad_w = big[3].clone()
    bad_w[2, 4321] = -0.5
    nan_w = big[3].clone()
    nan_w[1, 17] = math.nan
    nan_src = big[0].clone()
    nan_src[2, 2500, 1] = math.nan
    cases = [
        ((cu(P), cu(P), cu(NRM), -cu(torch.ones(2, 10)), None), "non-negative"),
        ((cu(NAN), cu(P), cu(NRM), None, None), "system 1 has non-finite"),
        ((cu(P), cu(INF), cu(NRM), None, None), "system 0 has non-finite"),
        (cu(big[0], big[1], big[2], bad_w) + (None,),
         "weights must be non-negative and finite, got -0.5 (system 2, row 4321)"),
        (cu(big[0], big[1], big[2], nan_w) + (None,), "got nan (system 1, row 17)"),
        (cu(nan_src, big[1], big[2], None) + (None,), "system 2 has non-finite"),
    ]
    for args, words in cases:
        with pytest.raises(ValueError) as info:
            _ops.p2pl_solve(*args)
        assert words in str(info.value)
        torch.cuda.synchronize()  # the device is still healthy
    x, _, _ = _ops.p2pl_solve(*cu(*big), None)                     # and the next call works
    cx, _, _ = _ops.p2pl_solve(*big, None)
    torch.testing.assert_close(x.cpu(), cx, rtol=1e-3, atol=1e-3 * float(cx.abs().max()))


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_p2pl_cuda_backward_matches_cpu(weighted, dtype):
    src, tgt, nrm, w = p2pl_problem(3, 2500, 7, dtype)
    w = w if weighted else None
    gx = torch.randn(3, 6, dtype=dtype)
    _, _, ne = _ops.p2pl_solve(src, tgt, nrm, w, None)
    want = _ops.p2pl_solve_backward(gx, src, tgt, nrm, w, ne, None)
    got = _ops.p2pl_solve_backward(*cu(gx, src, tgt, nrm, w, ne), None)
    tol = 1e-9 if dtype == torch.float64 else 1e-3
    for a, b in zip(got, want):
        if b is None:
            assert a is None
            continue
        scale = float(b.abs().max())
        torch.testing.assert_close(a.cpu(), b, rtol=tol, atol=tol * scale)


# ---------------------------------------------------------------- gradcheck (float64, CUDA)
def test_gradcheck_knn_cuda():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 12, 3, generator=g, dtype=torch.float64).to(DEV).requires_grad_()
    r = torch.randn(2, 15, 3, generator=g, dtype=torch.float64).to(DEV).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: ops.knn(a, b, 4)[0], (q, r))


def test_gradcheck_group_cuda():
    g = torch.Generator().manual_seed(1)
    f = torch.randn(2, 9, 4, generator=g, dtype=torch.float64).to(DEV).requires_grad_()
    idx = torch.randint(0, 9, (2, 5, 3), generator=g).to(DEV)
    assert torch.autograd.gradcheck(lambda a: ops.group(a, idx), (f,))


@pytest.mark.parametrize("weighted", [False, True])
def test_gradcheck_p2pl_cuda(weighted):
    src, tgt, nrm, w = p2pl_problem(2, 30, 2, torch.float64, noise=0.3)
    args = [t.to(DEV).requires_grad_() for t in (src, tgt, nrm, w)]
    if weighted:
        fn = lambda s, t, n, ww: ops.p2pl_solve(s, t, n, ww)[0]  # noqa: E731
        assert torch.autograd.gradcheck(fn, tuple(args))
    else:
        fn = lambda s, t, n: ops.p2pl_solve(s, t, n)[0]  # noqa: E731
        assert torch.autograd.gradcheck(fn, tuple(args[:3]))


# ---------------------------------------------------------------- opcheck on CUDA
def _opcheck_cases():
    P = torch.randn(2, 32, 3, dtype=torch.float64, device=DEV)
    N = torch.nn.functional.normalize(torch.randn(2, 32, 3, dtype=torch.float64, device=DEV),
                                      dim=-1)
    W = torch.rand(2, 32, dtype=torch.float64, device=DEV) + 0.1
    idx = torch.randint(0, 32, (2, 7, 3), device=DEV)
    return {
        "farthest_point_sample": (_ops.farthest_point_sample.default, (P, 8)),
        "knn": (_ops.knn.default, (P.clone().requires_grad_(), P.clone().requires_grad_(), 4)),
        "group": (_ops.group.default,
                  (torch.randn(2, 32, 5, dtype=torch.float64, device=DEV, requires_grad=True),
                   idx)),
        "voxel_mean": (_ops.voxel_mean.default, (P[0], 0.5)),
        "estimate_normals": (_ops.estimate_normals.default, (P, 6)),
        "p2pl_solve": (_ops.p2pl_solve.default,
                       (P.clone().requires_grad_(), (P + 0.01).requires_grad_(),
                        N.clone().requires_grad_(), W.clone().requires_grad_(), None)),
        "knn_backward": (_ops.knn_backward.default,
                         (torch.randn(2, 32, 4, dtype=torch.float64, device=DEV), P, P + 0.1,
                          torch.randint(0, 32, (2, 32, 4), device=DEV))),
        "group_backward": (_ops.group_backward.default,
                           (torch.randn(2, 7, 3, 5, dtype=torch.float64, device=DEV), idx, 32)),
        "p2pl_solve_backward": (_ops.p2pl_solve_backward.default,
                                (torch.randn(2, 6, dtype=torch.float64, device=DEV), P, P + 0.01,
                                 N, W, _ops.p2pl_solve(P, P + 0.01, N, W, None)[2], None)),
    }


def test_backward_formulas_do_not_recheck_the_forwards_indices(monkeypatch):
    """knn's and group's backward through autograd read nothing back from the device (no
    synchronising call under torch's sync debug mode) and give the gradients the re-checking
    backward gives; the thread's check setting is as it was after them."""
    from unpwc_svdlo.ops import _registrations as reg

    torch.manual_seed(0)
    base = [torch.randn(2, n, c, dtype=torch.float64, device=DEV) for n, c in
            ((24, 3), (32, 3), (32, 5))]

    def grads():
        q, r, f = (t.clone().requires_grad_() for t in base)
        with ops.unchecked():
            d, idx = ops.knn(q, r, 4)
            g = ops.group(f, idx)
        (d.sum() + (g ** 2).sum()).backward()
        return q.grad, r.grad, f.grad

    monkeypatch.setattr(reg, "BACKWARD_CHECKS", True)
    want = grads()
    monkeypatch.setattr(reg, "BACKWARD_CHECKS", False)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        got = grads()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert ops._checked()


@pytest.mark.parametrize("name", ["farthest_point_sample", "knn", "group", "voxel_mean",
                                  "estimate_normals", "p2pl_solve", "knn_backward",
                                  "group_backward", "p2pl_solve_backward"])
def test_opcheck_cuda(name):
    op, args = _opcheck_cases()[name]
    torch.library.opcheck(op, args)


def test_torch_compile_on_cuda():
    def pipeline(src, tgt):
        idx = ops.farthest_point_sample(src, 16)
        sub = torch.gather(src, 1, idx[..., None].expand(-1, -1, 3))
        _, nn_idx = ops.knn(sub, tgt, 4)
        near = ops.group(tgt, nn_idx[..., :1])[:, :, 0]
        n_near = ops.group(ops.estimate_normals(tgt, 6), nn_idx[..., :1])[:, :, 0]
        return ops.p2pl_solve(sub, near, n_near)[0]

    src = torch.randn(2, 64, 3, device=DEV)
    tgt = src + 0.01
    got = torch.compile(pipeline, fullgraph=True)(src, tgt)
    torch.testing.assert_close(got, pipeline(src, tgt))


# ---------------------------------------------------------------- errors on CUDA
P, NRM, NAN, INF = bad_clouds()
C = cu  # noqa: E741

ERRORS = [
    (lambda: ops.farthest_point_sample(C(NAN), 3), ValueError, "non-finite coordinate (cloud 1, point 4)"),
    (lambda: _ops.farthest_point_sample(C(INF), 3), ValueError, "(cloud 0, point 0)"),
    (lambda: _ops.farthest_point_sample(C(P), 11), ValueError, "m must be in"),
    (lambda: _ops.farthest_point_sample(C(P).half(), 2), TypeError, "float32 or float64"),
    (lambda: _ops.knn(C(NAN), C(P), 2), ValueError, "query has a non-finite coordinate (cloud 1, point 4)"),
    (lambda: _ops.knn(C(P), C(INF), 2), ValueError, "ref has a non-finite coordinate (cloud 0, point 0)"),
    (lambda: _ops.knn(C(P), C(P), 11), ValueError, "k must be in"),
    (lambda: _ops.knn(C(P), C(P).double(), 2), TypeError, "query"),
    (lambda: ops.knn(C(P), P, 2), ValueError, "cpu"),
    (lambda: _ops.knn_backward(C(torch.ones(2, 10, 2)), C(P), C(P), C(torch.full((2, 10, 2), 10))),
     ValueError, "outside"),
    (lambda: _ops.group(C(P), C(torch.full((2, 3, 2), 10))), ValueError, "idx holds 10, outside [0, N=10)"),
    (lambda: _ops.group(C(P), C(torch.full((2, 3, 2), -1))), ValueError, "outside"),
    (lambda: _ops.group(C(P), C(torch.zeros(2, 3, 2, dtype=torch.int32))), TypeError, "int64"),
    (lambda: _ops.group_backward(C(torch.zeros(2, 3, 2, 3)), C(torch.full((2, 3, 2), 7)), 5),
     ValueError, "outside"),
    (lambda: _ops.voxel_mean(C(NAN[1]), 0.3), ValueError, "non-finite value in row 4"),
    (lambda: _ops.voxel_mean(C(P[0]) * 1e30, 1e-30), ValueError, "too far"),
    (lambda: _ops.voxel_mean(C(P[0]), 0.0), ValueError, "voxel_size"),
    (lambda: _ops.estimate_normals(C(NAN), 4), ValueError, "non-finite coordinate (cloud 1, point 4)"),
    (lambda: _ops.estimate_normals(torch.cat([C(NAN)] * 8, 1), 70), ValueError,
     "estimate_normals: points has a non-finite"),
    (lambda: _ops.estimate_normals(C(P), 2), ValueError, "k must be in"),
    (lambda: _ops.p2pl_solve(C(P), C(P), C(NRM), -C(torch.ones(2, 10)), None), ValueError,
     "non-negative"),
    (lambda: _ops.p2pl_solve(C(NAN), C(P), C(NRM), None, None), ValueError, "system 1 has non-finite"),
    (lambda: _ops.p2pl_solve(C(P), C(INF), C(NRM), None, None), ValueError, "non-finite"),
    (lambda: _ops.p2pl_solve(C(P), C(P), C(NRM), None, 1.5), ValueError, "rtol"),
    (lambda: _ops.p2pl_solve(C(P), C(P), C(NRM)[:, :5], None, None), ValueError, "same shape"),
]


@pytest.mark.parametrize("case", range(len(ERRORS)))
def test_cuda_bad_input_raises_clearly(case):
    fn, exc, words = ERRORS[case]
    with pytest.raises(exc) as info:
        fn()
    assert words in str(info.value)
    torch.cuda.synchronize()  # the device is still healthy


def test_cuda_non_contiguous_and_empty():
    big = torch.randn(2, 20, 6, device=DEV)
    pts = big[..., ::2]
    assert torch.equal(ops.knn(pts, pts, 4)[1], ops.knn(pts.contiguous(), pts.contiguous(), 4)[1])
    assert torch.equal(ops.farthest_point_sample(pts, 5),
                       ops.farthest_point_sample(pts.contiguous(), 5))
    d, i = ops.knn(torch.zeros(2, 0, 3, device=DEV), pts, 3)
    assert d.shape == (2, 0, 3) and i.shape == (2, 0, 3)


# ---------------------------------------------------------------- preprocessing on CUDA
def test_preprocess_on_cuda_matches_cpu():
    from unpwc_svdlo.data import SimConfig, prepare_for_loss, preprocess, simulate_sequence

    scan = torch.from_numpy(simulate_sequence(SimConfig(frames=2, seed=1,
                                                        azimuth_steps=600))[0][1])
    pts, nrm = preprocess(scan)
    pts_c, nrm_c = preprocess(scan.to(DEV))
    assert pts_c.device.type == "cuda"
    torch.testing.assert_close(pts_c.cpu(), pts, rtol=0, atol=1e-6)
    dots = (nrm_c.cpu().double() * nrm.double()).sum(-1)
    assert float(dots.min()) > 1 - 1e-4
    loss_c = prepare_for_loss(scan.to(DEV))
    torch.testing.assert_close(loss_c.cpu(), prepare_for_loss(scan), rtol=0, atol=1e-5)


# ---------------------------------------------------------------- ops.unchecked()
def test_unchecked_ops_equal_checked_ones_on_good_input():
    """Without the data checks the kernels compute the same bits (only the checks differ)."""
    g = torch.Generator().manual_seed(3)
    pts = cu(torch.randn(3, 700, 3, generator=g) * 10)
    feats = cu(torch.randn(3, 700, 19, generator=g))
    w = cu(torch.rand(3, 700, generator=g))
    checked = (ops.knn(pts, pts, 16), ops.farthest_point_sample(pts, 64),
               ops.estimate_normals(pts, 9), ops.p2pl_solve(pts, pts + 0.1, pts / 10, w))
    nb = checked[0][1]
    grouped = ops.group(feats, nb)
    with ops.unchecked():
        got = (ops.knn(pts, pts, 16), ops.farthest_point_sample(pts, 64),
               ops.estimate_normals(pts, 9), ops.p2pl_solve(pts, pts + 0.1, pts / 10, w))
        assert torch.equal(ops.group(feats, nb), grouped)
    for a, b in zip(got, checked):
        for x, y in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,)):
            assert torch.equal(x, y)


def test_unchecked_ops_raise_nothing_and_stay_in_range_on_bad_input():
    """Inside ops.unchecked() bad values raise nothing and read nothing out of bounds: group
    gathers zeros for indices out of range, knn and FPS return indices in range, p2pl_solve
    solves the good systems; outside it the same calls raise as before."""
    pts = torch.randn(2, 300, 3) * 5
    pts[1, 17] = float("nan")
    pts, feats = cu(pts), cu(torch.randn(2, 300, 8))
    bad_idx = cu(torch.tensor([[[0, 300, -1]], [[5, 2, 10**9]]]))
    with ops.unchecked():
        d, i = ops.knn(pts, pts, 8)
        assert bool(((i >= 0) & (i < 300)).all())
        assert torch.isfinite(d[0]).all()
        f = ops.farthest_point_sample(pts, 40)
        assert bool(((f >= 0) & (f < 300)).all())
        out = ops.group(feats, bad_idx)
        assert torch.equal(out[0, 0, 0], feats[0, 0]) and torch.equal(out[1, 0, 1], feats[1, 2])
        assert not out[0, 0, 1].any() and not out[0, 0, 2].any() and not out[1, 0, 2].any()
        x, _ = ops.p2pl_solve(pts, pts + 0.1, pts / 5)
        torch.cuda.synchronize()
    good = pts[:1].contiguous()   # the good system's solution is untouched by the bad one's
    assert torch.equal(x[0], ops.p2pl_solve(good, good + 0.1, good / 5)[0][0])
    with pytest.raises(ValueError, match="non-finite"):
        ops.knn(pts, pts, 8)
    with pytest.raises(ValueError, match="outside"):
        ops.group(feats, bad_idx)
    with pytest.raises(ValueError, match="non-finite"):
        ops.p2pl_solve(pts, pts + 0.1, pts / 5)
    with pytest.raises(ValueError, match="non-finite"):
        ops.farthest_point_sample(pts, 40)
