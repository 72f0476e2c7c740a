import math

import torch
from hypothesis import given, strategies as st

from strategies import p2pl_problem
from unpwc_svdlo import ops
from unpwc_svdlo.geometry import euler_to_matrix, pose_from_x
from unpwc_svdlo.ops import _reference as ref


@given(b=st.integers(1, 4), n=st.integers(1, 60), seed=st.integers(0, 10**6),
       weighted=st.booleans(), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_p2pl_matches_svd_pseudo_inverse(b, n, seed, weighted, dtype):
    src, tgt, nrm, w = p2pl_problem(b, n, seed, dtype)
    w = w if weighted else None
    x, ev = ops.p2pl_solve(src, tgt, nrm, w)
    rx, rev = ref.p2pl_solve(src, tgt, nrm, w)
    assert x.shape == (b, 6) and ev.shape == (b, 6) and torch.isfinite(x).all()
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    scale = rev[:, -1:].abs()
    assert torch.all((ev - rev).abs() <= tol * scale + 1e-30)
    # Compare x only where the kept spectrum is well conditioned in this precision.
    rtol = 1e-12 if dtype == torch.float64 else 1e-6
    kept = rev > rtol * scale
    smallest_kept = torch.where(kept, rev, torch.full_like(rev, math.inf)).min(1).values
    gap = torch.where(~kept, rev, torch.zeros_like(rev)).max(1).values
    good = (smallest_kept > 1e3 * rtol * scale[:, 0]) & (gap < 1e-3 * smallest_kept)
    cond = scale[:, 0] / smallest_kept
    err = (x - rx).norm(dim=1) / rx.norm(dim=1).clamp(min=1e-12)
    assert torch.all(err[good] <= 50 * tol * cond[good].clamp(min=1))


def test_p2pl_recovers_small_motion_in_one_step():
    g = torch.Generator().manual_seed(1)
    src = torch.randn(2, 4000, 3, generator=g, dtype=torch.float64) * 8
    nrm = torch.nn.functional.normalize(torch.randn(2, 4000, 3, generator=g,
                                                    dtype=torch.float64), dim=-1)
    x_true = torch.tensor([[1e-4, -2e-4, 3e-4, 0.01, -0.02, 0.005],
                           [-3e-4, 1e-4, -1e-4, -0.03, 0.01, 0.02]], dtype=torch.float64)
    rot, t = pose_from_x(x_true)
    tgt = src @ rot.transpose(1, 2) + t[:, None]
    nrm_t = nrm @ rot.transpose(1, 2)
    x, _ = ops.p2pl_solve(src, tgt, nrm_t)
    assert (x - x_true).abs().max() < 1e-5


def test_p2pl_gauss_newton_recovers_larger_motion():
    for dtype in (torch.float32, torch.float64):
        g = torch.Generator().manual_seed(2)
        src = (torch.randn(1, 5000, 3, generator=g, dtype=torch.float64) * 8).to(dtype)
        nrm = torch.nn.functional.normalize(torch.randn(1, 5000, 3, generator=g,
                                                        dtype=torch.float64), dim=-1).to(dtype)
        x_true = torch.tensor([[0.05, -0.03, 0.08, 0.5, -0.3, 0.1]], dtype=dtype)
        rot, t = pose_from_x(x_true)
        tgt, nrm_t = src @ rot.transpose(1, 2) + t[:, None], nrm @ rot.transpose(1, 2)
        r_est, t_est = torch.eye(3, dtype=dtype)[None], torch.zeros(1, 3, dtype=dtype)
        for _ in range(8):
            moved = src @ r_est.transpose(1, 2) + t_est[:, None]
            dx, _ = ops.p2pl_solve(moved, tgt, nrm_t)
            d_rot, d_t = pose_from_x(dx)
            r_est, t_est = d_rot @ r_est, (d_rot @ t_est[..., None])[..., 0] + d_t
        assert (r_est - rot).abs().max() < 1e-5
        assert (t_est - t).abs().max() < 1e-5


def test_p2pl_single_plane_is_finite_and_rank_deficient():
    src = torch.zeros(1, 500, 3)
    src[..., :2] = torch.randn(1, 500, 2) * 10
    nrm = torch.tensor([0.0, 0.0, 1.0]).expand(1, 500, 3).contiguous()
    tgt = src + torch.tensor([0.3, -0.2, 0.1])          # slides in-plane, lifts by 0.1
    x, ev = ops.p2pl_solve(src, tgt, nrm)
    assert torch.isfinite(x).all()
    assert torch.all(ev[0, :3] <= 1e-6 * ev[0, -1])       # rz, tx, ty unconstrained
    assert torch.all(ev[0, 3:] > 1e-3 * ev[0, -1])
    torch.testing.assert_close(x[0, 5], torch.tensor(0.1), rtol=0, atol=1e-5)  # tz
    torch.testing.assert_close(x[0, [2, 3, 4]], torch.zeros(3), rtol=0, atol=1e-5)


def test_p2pl_zero_weights_drop_rows():
    src, tgt, nrm, w = p2pl_problem(1, 50, 3)
    w[:, 20:] = 0
    x, _ = ops.p2pl_solve(src, tgt, nrm, w)
    xs, _ = ops.p2pl_solve(src[:, :20], tgt[:, :20], nrm[:, :20], w[:, :20])
    torch.testing.assert_close(x, xs)


def test_p2pl_gradcheck():
    src, tgt, nrm, w = [t.requires_grad_() for t in p2pl_problem(2, 12, 4)]
    assert torch.autograd.gradcheck(lambda *a: ops.p2pl_solve(*a)[0], (src, tgt, nrm, w))
    assert torch.autograd.gradcheck(lambda *a: ops.p2pl_solve(*a)[0], (src, tgt, nrm))


def test_p2pl_gradcheck_rank_deficient():
    src = torch.zeros(1, 15, 3, dtype=torch.float64)
    src[..., :2] = torch.randn(1, 15, 2, dtype=torch.float64) * 3
    nrm = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 15, 3).clone()
    tgt = (src + torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: ops.p2pl_solve(src, t, nrm)[0], (tgt,))


def test_p2pl_grad_float32_matches_float64():
    src, tgt, nrm, w = p2pl_problem(3, 300, 5)
    grads = []
    for dtype in (torch.float32, torch.float64):
        args = [t.to(dtype).requires_grad_() for t in (src, tgt, nrm, w)]
        x, _ = ops.p2pl_solve(*args)
        grads.append(torch.autograd.grad(x.sum(), args))
    for g32, g64 in zip(*grads):
        assert (g32.double() - g64).norm() <= 1e-4 * g64.norm()


def test_euler_convention_is_rz_ry_rx():
    r = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    def axis(i, a):
        c, s = math.cos(a), math.sin(a)
        m = torch.eye(3, dtype=torch.float64)
        j, k = [(1, 2), (0, 2), (0, 1)][i]
        m[j, j], m[k, k] = c, c
        m[j, k], m[k, j] = (-s, s) if i != 1 else (s, -s)
        return m
    torch.testing.assert_close(euler_to_matrix(r), axis(2, 0.5) @ axis(1, -0.2) @ axis(0, 0.3))


def test_p2pl_simd_and_baseline_paths_agree_bit_for_bit(variant):
    """The float32 row passes have an AVX2 variant and a baseline one (the p2pl_cpu variant
    "baseline" forces the latter); both must compute the same function, to the last bit."""
    def solve():
        g = torch.Generator().manual_seed(7)
        s = torch.randn(3, 1003, 3, generator=g) * 10
        t = s + 0.01 * torch.randn(3, 1003, 3, generator=g)
        n = torch.nn.functional.normalize(torch.randn(3, 1003, 3, generator=g), dim=-1)
        w = torch.rand(3, 1003, generator=g)
        args = [a.requires_grad_() for a in (s, t, n, w)]
        x, ev = ops.p2pl_solve(*args)
        return [x.detach(), ev, *torch.autograd.grad(x.square().sum(), args)]

    simd = solve()
    variant("p2pl_cpu", "baseline")
    for a, b in zip(simd, solve()):
        assert torch.equal(a, b)


def test_p2pl_backward_reuses_large_blocks_without_sharing_live_ones():
    """Gradients of 1 MiB and more come from the CPU block cache (csrc/cpu_pool.h): freed
    blocks are handed out again, live ones never are, and every result matches the torch
    reference."""
    from unpwc_svdlo import _C

    src, tgt, nrm, _ = p2pl_problem(4, 16384, 9)          # (4, 16384, 3) float64: 1.5 MiB
    args = [t.requires_grad_() for t in (src, tgt, nrm)]
    x_ref = ref.p2pl_solve(*args)[0]
    x, _ = ops.p2pl_solve(*args)

    def grads(seed):
        gx = torch.randn(x.shape, generator=torch.Generator().manual_seed(seed),
                         dtype=x.dtype)
        ours = torch.autograd.grad(x, args, gx, retain_graph=True)
        theirs = torch.autograd.grad(x_ref, args, gx, retain_graph=True)
        return ours, theirs

    first, first_ref = grads(0)
    kept = [g.clone() for g in first]
    second, second_ref = grads(1)                          # while the first ones live
    live = {g.data_ptr() for g in first}
    assert not live & {g.data_ptr() for g in second}
    for ours, theirs in zip(first + second, first_ref + second_ref):
        torch.testing.assert_close(ours, theirs, rtol=1e-7, atol=1e-9)
    for g, k in zip(first, kept):
        assert torch.equal(g, k)                           # untouched by the second call
    freed = {g.data_ptr() for g in second}
    del first, second, first_ref, second_ref
    assert _C._cpu_pool_bytes() >= 3 * src.numel() * src.element_size()
    third, third_ref = grads(2)
    assert {g.data_ptr() for g in third} & (live | freed)  # reused, not fresh memory
    for ours, theirs in zip(third, third_ref):
        torch.testing.assert_close(ours, theirs, rtol=1e-7, atol=1e-9)


def test_p2pl_opcheck_at_pooled_sizes():
    """opcheck on the forward and the backward op with gradients large enough (1.5 MiB each)
    to come from the block cache."""
    src, tgt, nrm, _ = p2pl_problem(4, 16384, 10)
    x, _, ne = torch.ops.unpwc_svdlo.p2pl_solve(src, tgt, nrm, None, None)
    gx = torch.randn(x.shape, dtype=x.dtype, generator=torch.Generator().manual_seed(1))
    torch.library.opcheck(torch.ops.unpwc_svdlo.p2pl_solve_backward.default,
                          (gx, src, tgt, nrm, None, ne, None))
    torch.library.opcheck(torch.ops.unpwc_svdlo.p2pl_solve.default,
                          (src.requires_grad_(), tgt.requires_grad_(), nrm, None, None))
