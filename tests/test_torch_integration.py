"""opcheck for every op, torch.compile through the ops, and the package surface."""

import pytest
import torch

import unpwc_svdlo
from unpwc_svdlo import ops

_ops = torch.ops.unpwc_svdlo
P = torch.randn(2, 32, 3, dtype=torch.float64)
N = torch.nn.functional.normalize(torch.randn(2, 32, 3, dtype=torch.float64), dim=-1)
W = torch.rand(2, 32, dtype=torch.float64) + 0.1

OPCHECK = {
    "farthest_point_sample": (_ops.farthest_point_sample.default, (P, 8)),
    "knn": (_ops.knn.default, (P.clone().requires_grad_(), P.clone().requires_grad_(), 4)),
    "group": (_ops.group.default, (torch.randn(2, 32, 5, dtype=torch.float64, requires_grad=True),
                                    torch.randint(0, 32, (2, 7, 3)))),
    "voxel_mean": (_ops.voxel_mean.default, (P[0], 0.5)),
    "estimate_normals": (_ops.estimate_normals.default, (P, 6)),
    "estimate_normals_at": (_ops.estimate_normals_at.default, (P, torch.randint(0, 32, (2, 9)), 6)),
    "drop_lowest": (_ops.drop_lowest.default, (torch.randn(40, 4, dtype=torch.float64), 20)),
    "p2pl_solve": (_ops.p2pl_solve.default,
                   (P.clone().requires_grad_(), (P + 0.01).requires_grad_(),
                    N.clone().requires_grad_(), W.clone().requires_grad_(), None)),
    "p2pl_solve_unweighted": (_ops.p2pl_solve.default,
                              (P.clone().requires_grad_(), P + 0.01, N, None, 1e-9)),
    "knn_backward": (_ops.knn_backward.default,
                     (torch.randn(2, 32, 4, dtype=torch.float64), P, P + 0.1,
                      torch.randint(0, 32, (2, 32, 4)))),
    "group_backward": (_ops.group_backward.default,
                       (torch.randn(2, 7, 3, 5, dtype=torch.float64),
                        torch.randint(0, 32, (2, 7, 3)), 32)),
    "p2pl_solve_backward": (_ops.p2pl_solve_backward.default,
                            (torch.randn(2, 6, dtype=torch.float64), P, P + 0.01, N, W,
                             _ops.p2pl_solve(P, P + 0.01, N, W, None)[2], None)),
}


@pytest.mark.parametrize("name", sorted(OPCHECK))
def test_opcheck(name):
    op, args = OPCHECK[name]
    torch.library.opcheck(op, args)


def test_torch_compile_fullgraph_through_the_ops():
    def pipeline(src, tgt, feats):
        idx = ops.farthest_point_sample(src, 16)
        sub = torch.gather(src, 1, idx[..., None].expand(-1, -1, 3))
        _, nn_idx = ops.knn(sub, tgt, 4)
        grouped = ops.group(feats, nn_idx)                 # (B, 16, 4, C)
        tgt_n = ops.estimate_normals(tgt, 6)
        near = ops.group(tgt, nn_idx[..., :1])[:, :, 0]
        n_near = ops.group(tgt_n, nn_idx[..., :1])[:, :, 0]
        x, _ = ops.p2pl_solve(sub, near, n_near)
        return x, grouped.mean()

    src = torch.randn(2, 64, 3)
    tgt = src + 0.01
    feats = torch.randn(2, 64, 8)
    compiled = torch.compile(pipeline, fullgraph=True)  # inductor: the user's default
    x, g = compiled(src, tgt, feats)
    xe, ge = pipeline(src, tgt, feats)
    torch.testing.assert_close(x, xe)
    torch.testing.assert_close(g, ge)


def test_torch_compile_backward():
    def loss(src, tgt, nrm):
        d, _ = ops.knn(src, tgt, 3)
        x, _ = ops.p2pl_solve(src, tgt, nrm)
        return d.sum() + x.square().sum()

    args = [P.float().clone().requires_grad_(), (P.float() + 0.02).requires_grad_(), N.float()]
    compiled = torch.compile(loss, fullgraph=True, backend="aot_eager")
    g = torch.autograd.grad(compiled(*args), args[:2])
    ge = torch.autograd.grad(loss(*args), args[:2])
    for a, b in zip(g, ge):
        torch.testing.assert_close(a, b)


def test_build_info_and_version():
    info = unpwc_svdlo.build_info()
    assert isinstance(info["cuda"], bool)
    assert info["nanoflann_version"] == "1.4.2"
    assert info["torch_version"].split("+")[0] == torch.__version__.split("+")[0]
    assert unpwc_svdlo.__version__


@pytest.mark.skipif(unpwc_svdlo.build_info()["cuda"], reason="build has CUDA kernels")
def test_cuda_tensor_on_cpu_only_build_says_how_to_rebuild():
    from types import SimpleNamespace

    from unpwc_svdlo.ops import _checks

    fake_cuda_tensor = SimpleNamespace(device=torch.device("cuda", 0))
    with pytest.raises(RuntimeError, match="no CUDA kernels.*pip install --no-build-isolation"):
        _checks.device_supported("knn", fake_cuda_tensor)
