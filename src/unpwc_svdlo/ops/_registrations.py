"""Fake (meta) kernels and autograd formulas of the compiled ops.

The fakes give torch.compile / FakeTensor the output shapes; the backward formulas call the
compiled backward ops, so gradients run in C++ (or CUDA) too.

The backward formulas of ``knn`` and ``group`` call their backward ops without the
data-dependent index checks (on CUDA each reads a flag back from the device, a wait in the
middle of the backward): the indices are the forward's own, which that forward made
(``knn``) or was given and checked or was told to trust (``group``), and autograd refuses a
saved tensor changed in place since. Called directly, the backward ops check as every op
does. :data:`BACKWARD_CHECKS` set to True makes the formulas check again (the peer row of
``benchmarks/bench_adapt.py``).
"""

from __future__ import annotations

import contextlib

import torch
from torch.library import register_autograd, register_fake

from unpwc_svdlo.ops._checks import unchecked

_ops = torch.ops.unpwc_svdlo
_NORMAL_EQS = 27  # upper triangle of A^T W A (21) and A^T W b (6)
BACKWARD_CHECKS = False   # re-check the forward's indices in knn's and group's backward


def _forwards_indices():
    """The block of a backward formula: ``ops.unchecked()`` unless :data:`BACKWARD_CHECKS`."""
    return contextlib.nullcontext() if BACKWARD_CHECKS else unchecked()


@register_fake("unpwc_svdlo::farthest_point_sample")
def _fps_fake(points, m):
    return points.new_empty((points.shape[0], m), dtype=torch.int64)


@register_fake("unpwc_svdlo::knn")
def _knn_fake(query, ref, k):
    b, m = query.shape[:2]
    return query.new_empty((b, m, k)), query.new_empty((b, m, k), dtype=torch.int64)


@register_fake("unpwc_svdlo::knn_backward")
def _knn_backward_fake(grad_dist, query, ref, idx):
    return torch.empty_like(query), torch.empty_like(ref)


@register_fake("unpwc_svdlo::group")
def _group_fake(features, idx):
    b, m, k = idx.shape
    return features.new_empty((b, m, k, features.shape[2]))


@register_fake("unpwc_svdlo::group_backward")
def _group_backward_fake(grad, idx, n):
    return grad.new_empty((grad.shape[0], n, grad.shape[3]))


@register_fake("unpwc_svdlo::voxel_mean")
def _voxel_mean_fake(points, voxel_size):
    v = torch.library.get_ctx().new_dynamic_size()
    return (points.new_empty((v, points.shape[1])),
            points.new_empty((v,), dtype=torch.int64),
            points.new_empty((points.shape[0],), dtype=torch.int64))


@register_fake("unpwc_svdlo::drop_lowest")
def _drop_lowest_fake(points, drop):
    return points.new_empty((points.shape[0] - drop, 3))


@register_fake("unpwc_svdlo::radius_nearest")
def _radius_nearest_fake(query, points, keys, order, origin, dims, radius):
    return query.new_empty((query.shape[0],)), query.new_empty((query.shape[0],),
                                                               dtype=torch.int64)


@register_fake("unpwc_svdlo::estimate_normals_at")
def _normals_at_fake(points, idx, k):
    return points.new_empty((points.shape[0], idx.shape[1], 3))


@register_fake("unpwc_svdlo::estimate_normals")
def _normals_fake(points, k):
    return torch.empty_like(points)


@register_fake("unpwc_svdlo::p2pl_solve")
def _p2pl_fake(src, tgt, normals, weights, rtol):
    b = src.shape[0]
    return (src.new_empty((b, 6)), src.new_empty((b, 6)),
            src.new_empty((b, _NORMAL_EQS), dtype=torch.float64))


@register_fake("unpwc_svdlo::p2pl_solve_backward")
def _p2pl_backward_fake(grad_x, src, tgt, normals, weights, normal_eqs, rtol):
    gw = None if weights is None else torch.empty_like(weights)
    return torch.empty_like(src), torch.empty_like(tgt), torch.empty_like(normals), gw


# knn: d(b, m, j) = |query(b, m) - ref(b, idx(b, m, j))|^2
def _knn_setup(ctx, inputs, output):
    query, ref, _ = inputs
    ctx.save_for_backward(query, ref, output[1])


def _knn_backward(ctx, grad_dist, grad_idx):
    query, ref, idx = ctx.saved_tensors
    with _forwards_indices():
        gq, gr = _ops.knn_backward(grad_dist, query, ref, idx)
    return gq, gr, None


register_autograd("unpwc_svdlo::knn", _knn_backward, setup_context=_knn_setup)


def _group_setup(ctx, inputs, output):
    features, idx = inputs
    ctx.save_for_backward(idx)
    ctx.n = features.shape[1]


def _group_backward(ctx, grad):
    (idx,) = ctx.saved_tensors
    with _forwards_indices():
        return _ops.group_backward(grad, idx, ctx.n), None


register_autograd("unpwc_svdlo::group", _group_backward, setup_context=_group_setup)


# p2pl_solve: only x is differentiable; eigvals and the saved normal equations are not.
def _p2pl_setup(ctx, inputs, output):
    src, tgt, normals, weights, rtol = inputs
    ctx.has_weights = weights is not None
    ctx.rtol = rtol
    ctx.save_for_backward(src, tgt, normals, weights, output[2])
    ctx.mark_non_differentiable(output[1], output[2])


def _p2pl_backward(ctx, grad_x, grad_eigvals, grad_normal_eqs):
    src, tgt, normals, weights, normal_eqs = ctx.saved_tensors
    if grad_x is None:
        grad_x = torch.zeros((src.shape[0], 6), dtype=src.dtype, device=src.device)
    gs, gt, gn, gw = _ops.p2pl_solve_backward(grad_x, src, tgt, normals,
                                              weights if ctx.has_weights else None,
                                              normal_eqs, ctx.rtol)
    return gs, gt, gn, gw, None


register_autograd("unpwc_svdlo::p2pl_solve", _p2pl_backward, setup_context=_p2pl_setup)
