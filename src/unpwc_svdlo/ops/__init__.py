"""Typed wrappers of the compiled point-cloud ops.

Every op takes float32 or float64 tensors, batch first, and returns int64 indices. Bad input
raises ``TypeError`` (wrong type or dtype) or ``ValueError`` (wrong shape, range, device, or
non-finite values) that names the argument. The pure-torch references in
:mod:`unpwc_svdlo.ops._reference` compute the same functions and serve as test oracles.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch

import unpwc_svdlo._ext  # noqa: F401  (loads the kernels)
from unpwc_svdlo.ops import _checks as chk
from unpwc_svdlo.ops._checks import data_checked as _checked, unchecked  # noqa: F401
from unpwc_svdlo.ops import _registrations  # noqa: F401  (fake kernels, autograd)

_ops = torch.ops.unpwc_svdlo

__all__ = ["drop_lowest", "estimate_normals", "estimate_normals_at", "farthest_point_sample", "group", "knn",
           "kernel_variant", "p2pl_solve", "unchecked", "voxel_mean"]


@contextlib.contextmanager
def kernel_variant(op: str, name: str) -> Iterator[None]:
    """Run another kernel variant of an op inside the block, to compare variants (the tests
    and ``benchmarks/bench_cuda.py`` do; it is not a tuning setting).

    Each op picks its variant in code from the input and the device, and every variant
    computes the same function. ``op`` and its names (csrc/variants.h): ``"knn_cpu"``
    (``auto``, ``avx512``, ``avx2``, ``kdtree``), ``"p2pl_cpu"`` (``auto``, ``baseline``),
    ``"fps_cuda"`` (``auto``, ``pruned2``, ``pruned``: the float32 kernels for 1025..8192
    points; ``pruned`` is the one devices without ``pruned2``'s shared memory run);
    ValueError for another. The setting is the whole process's, not the thread's; the
    previous one comes back on exit. A variant the machine cannot run (``avx512`` on a CPU
    without AVX-512) raises ValueError at the op's call.
    """
    before = unpwc_svdlo._ext._C._variant(op)
    unpwc_svdlo._ext._C._set_variant(op, name)
    try:
        yield
    finally:
        unpwc_svdlo._ext._C._set_variant(op, before)


def farthest_point_sample(points: torch.Tensor, m: int) -> torch.Tensor:
    """Farthest point sampling.

    Args:
        points: (B, N, 3) float32/float64 clouds.
        m: samples per cloud, 1 <= m <= N.

    Returns:
        (B, m) int64 indices into each cloud. The first sample is point 0; each next sample
        is the point farthest (squared Euclidean) from those chosen so far, ties going to the
        lowest index -- exactly the naive O(N m) loop. Not differentiable.
    """
    op = "farthest_point_sample"
    chk.points(op, "points", points)
    n = points.shape[1]
    if n < 1:
        raise ValueError(f"{op}: points must hold at least one point per cloud")
    chk.integer(op, "m", m, 1, n)
    chk.device_supported(op, points)
    return _ops.farthest_point_sample(points, m)


def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours of every query point among the reference points of its cloud.

    Args:
        query: (B, M, 3) float32/float64.
        ref: (B, N, 3), same dtype and device as query.
        k: neighbours per query point, 1 <= k <= N.

    Returns:
        ``(sq_dist, idx)``: (B, M, k) squared distances in ascending order and (B, M, k)
        int64 indices into ``ref``; equal distances are ordered by index. ``sq_dist`` is
        differentiable with respect to ``query`` and ``ref``.
    """
    op = "knn"
    chk.points(op, "query", query)
    chk.points(op, "ref", ref)
    chk.same(op, ("query", "ref"), (query, ref))
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"{op}: query and ref batch sizes differ "
                         f"({query.shape[0]} vs {ref.shape[0]})")
    n = ref.shape[1]
    if n < 1:
        raise ValueError(f"{op}: ref must hold at least one point per cloud")
    chk.integer(op, "k", k, 1, n)
    chk.device_supported(op, query)
    return _ops.knn(query, ref, k)


def group(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather neighbour features: ``out[b, m, j] = features[b, idx[b, m, j]]``.

    Args:
        features: (B, N, C) float32/float64.
        idx: (B, M, k) int64 indices in [0, N) (e.g. from :func:`knn`).

    Returns:
        (B, M, k, C). Differentiable with respect to ``features`` (the backward scatter-adds).
    """
    op = "group"
    chk.floating(op, "features", features)
    chk.index(op, "idx", idx)
    if features.dim() != 3:
        raise ValueError(f"{op}: features must have shape (B, N, C), got {tuple(features.shape)}")
    if idx.dim() != 3 or idx.shape[0] != features.shape[0]:
        raise ValueError(f"{op}: idx must have shape (B, M, k) with B={features.shape[0]}, "
                         f"got {tuple(idx.shape)}")
    chk.same(op, ("features", "idx"), (features, idx), dtype=False)
    chk.device_supported(op, features)
    return _ops.group(features, idx)


def voxel_mean(points: torch.Tensor, voxel_size: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxel-grid averaging: the arithmetic mean of the points in every occupied cell.

    Args:
        points: (N, C) float32/float64, C >= 3; the first three columns (x, y, z) pick the
            cell ``floor(xyz / voxel_size)``, every column is averaged.
        voxel_size: cell side, > 0.

    Returns:
        ``(centres, counts, inverse)``: (V, C) means, (V,) int64 points per cell, and (N,)
        int64 cell of every input point. Cells are ordered lexicographically by their integer
        (x, y, z) coordinates, so the output does not depend on the input order. Not
        differentiable.
    """
    op = "voxel_mean"
    chk.rows(op, "points", points)
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, (int, float)):
        raise TypeError(f"{op}: voxel_size must be a number, got {type(voxel_size).__name__}")
    if not (voxel_size > 0 and voxel_size < float("inf")):
        raise ValueError(f"{op}: voxel_size must be a positive finite number, got {voxel_size}")
    chk.device_supported(op, points)
    return _ops.voxel_mean(points, float(voxel_size))


def drop_lowest(points: torch.Tensor, drop: int) -> torch.Tensor:
    """The preprocessing's U-drop: the xyz of the points left after dropping the ``drop``
    lowest by z, in their original order.

    Args:
        points: (N, C) float32/float64, C >= 3, finite x, y, z.
        drop: how many points to drop, 0 <= drop < N.

    Returns:
        (N - drop, 3): exactly the rows a stable sort by z keeps after its first ``drop``
        entries (points tied at the threshold are dropped lowest index first). CPU tensors
        go through one C++ pass (a selection, O(N): threshold, finiteness check, copy);
        others through two sorts, with no wait for the device (the finiteness check, which
        waits, is skipped inside :func:`unchecked`). Not differentiable.
    """
    op = "drop_lowest"
    chk.rows(op, "points", points)
    n = points.shape[0]
    chk.integer(op, "drop", drop, 0, n - 1)
    if points.device.type == "cpu":
        return _ops.drop_lowest(points, int(drop))
    pts = points[:, :3]
    if _checked() and not bool(torch.isfinite(pts).all()):
        raise ValueError(f"{op}: points has a non-finite coordinate")
    return _drop_lowest_sorted(pts, drop)


def _drop_lowest_sorted(pts: torch.Tensor, drop: int) -> torch.Tensor:
    """:func:`drop_lowest` off the CPU: the definition itself, with no wait for the device
    (a stable sort by z, its first ``drop`` entries dropped, the rest back in their
    original order)."""
    if drop == 0:
        return pts.contiguous()
    keep = torch.sort(torch.sort(pts[:, 2], stable=True).indices[drop:]).values
    return pts[keep].contiguous()


def estimate_normals(points: torch.Tensor, k: int) -> torch.Tensor:
    """Unit normals by plane fitting, oriented toward the sensor at the origin.

    Args:
        points: (B, N, 3) float32/float64 clouds in the sensor frame.
        k: neighbours of the plane fit, the point itself included; 3 <= k <= N.

    Returns:
        (B, N, 3) unit normals: the eigenvector of the smallest eigenvalue of the covariance
        of each point's k nearest neighbours, signed so that ``n . p <= 0``. Where the
        neighbourhood has no unique plane (collinear or coincident points) some unit vector
        orthogonal to it is returned. Not differentiable.
    """
    op = "estimate_normals"
    chk.plane_fit(op, points, k)
    chk.device_supported(op, points)
    return _ops.estimate_normals(points, k)


def estimate_normals_at(points: torch.Tensor, idx: torch.Tensor, k: int) -> torch.Tensor:
    """:func:`estimate_normals` of the rows ``idx`` only: ``(B, M, 3)`` equal to
    ``estimate_normals(points, k)[b, idx[b]]``, the neighbours still taken among all N points.

    Args:
        points: (B, N, 3) float32/float64 clouds in the sensor frame.
        idx: (B, M) int64 rows in [0, N) (repeats allowed).
        k: neighbours of the plane fit, 3 <= k <= N.

    On the CPU only the M asked-for neighbourhoods are searched and fitted (the
    preprocessing asks for its C0 picked cells out of V > C0); on other devices the full
    result is indexed. Not differentiable.
    """
    op = "estimate_normals_at"
    chk.plane_fit(op, points, k)
    chk.index(op, "idx", idx)
    n = points.shape[1]
    if idx.dim() != 2 or idx.shape[0] != points.shape[0]:
        raise ValueError(f"{op}: idx must have shape (B, M) with B={points.shape[0]}, "
                         f"got {tuple(idx.shape)}")
    chk.same(op, ("points", "idx"), (points, idx), dtype=False)
    chk.device_supported(op, points)
    if points.device.type == "cpu":
        return _ops.estimate_normals_at(points, idx, k)
    if idx.numel() and _checked() and not bool(((idx >= 0) & (idx < n)).all()):
        raise ValueError(f"{op}: idx must be in [0, N={n})")
    full = _ops.estimate_normals(points, k)
    return torch.gather(full, 1, idx[..., None].expand(-1, -1, 3))


def p2pl_solve(src: torch.Tensor, tgt: torch.Tensor, normals: torch.Tensor,
               weights: torch.Tensor | None = None, rtol: float | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched linearised point-to-plane least squares (the paper's ``x = A^+ b``).

    Row j of system b is ``A_j = [s_j x n_j, n_j]``, ``b_j = n_j . (t_j - s_j)``, so that
    ``x = [rx, ry, rz, tx, ty, tz]`` minimises ``sum_j w_j ((I + [r]x) s_j + t - t_j) . n_j)^2``
    to first order; turn it into a pose with
    :func:`unpwc_svdlo.geometry.pose_from_x` (``dR = Rz Ry Rx``).

    Args:
        src, tgt, normals: (B, N, 3) float32/float64, same dtype and device; ``normals`` are
            the target normals.
        weights: optional (B, N) non-negative row weights.
        rtol: eigenvalues of ``A^T W A`` under ``rtol * lambda_max`` are dropped, as the SVD
            pseudo-inverse drops small singular values. Default 1e-6 for float32, 1e-12 for
            float64.

    Returns:
        ``(x, eigvals)``: (B, 6) solutions and (B, 6) eigenvalues of ``A^T W A`` in ascending
        order (near-zero ones show a degenerate, rank-deficient scene; x stays finite).
        ``x`` is differentiable with respect to src, tgt, normals and weights; ``eigvals`` is
        returned detached.
    """
    op = "p2pl_solve"
    chk.points(op, "src", src)
    chk.points(op, "tgt", tgt)
    chk.points(op, "normals", normals)
    if tgt.shape != src.shape or normals.shape != src.shape:
        raise ValueError(f"{op}: src, tgt and normals must have the same shape (B, N, 3), got "
                         f"{tuple(src.shape)}, {tuple(tgt.shape)} and {tuple(normals.shape)}")
    chk.same(op, ("src", "tgt", "normals"), (src, tgt, normals))
    if src.shape[1] < 1:
        raise ValueError(f"{op}: each system needs at least one row (N >= 1)")
    if weights is not None:
        chk.floating(op, "weights", weights)
        chk.same(op, ("src", "weights"), (src, weights))
        if tuple(weights.shape) != tuple(src.shape[:2]):
            raise ValueError(f"{op}: weights must have shape (B, N) = {tuple(src.shape[:2])}, "
                             f"got {tuple(weights.shape)}")
    if rtol is not None:
        if isinstance(rtol, bool) or not isinstance(rtol, (int, float)):
            raise TypeError(f"{op}: rtol must be a float or None, got {type(rtol).__name__}")
        if not 0.0 <= rtol < 1.0:
            raise ValueError(f"{op}: rtol must be in [0, 1), got {rtol}")
        rtol = float(rtol)
    chk.device_supported(op, src)
    x, eigvals, _ = _ops.p2pl_solve(src, tgt, normals, weights, rtol)
    return x, eigvals.detach()
