"""Shared test data: hypothesis strategies for point clouds, including the awkward ones: a single point,
duplicates, collinear and coplanar clouds, integer grids (exact ties) and coordinates up to
+-1e4 m."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

KINDS = ("random", "drawn", "duplicates", "collinear", "coplanar", "grid", "large")


def make_cloud(kind: str, b: int, n: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if kind == "random":
        pts = torch.randn(b, n, 3, generator=g, dtype=torch.float64) * 10
    elif kind == "duplicates":
        base = torch.randn(b, max(1, n // 3), 3, generator=g, dtype=torch.float64)
        pick = torch.randint(0, base.shape[1], (b, n), generator=g)
        pts = torch.gather(base, 1, pick[..., None].expand(b, n, 3))
    elif kind == "collinear":
        t = torch.randn(b, n, 1, generator=g, dtype=torch.float64) * 5
        d = torch.nn.functional.normalize(torch.randn(b, 1, 3, generator=g, dtype=torch.float64), dim=-1)
        pts = t * d + torch.randn(b, 1, 3, generator=g, dtype=torch.float64)
    elif kind == "coplanar":
        uv = torch.randn(b, n, 2, generator=g, dtype=torch.float64) * 5
        pts = torch.cat([uv, torch.full((b, n, 1), 1.5, dtype=torch.float64)], -1)
    elif kind == "grid":
        pts = torch.randint(-3, 4, (b, n, 3), generator=g).double()
    elif kind == "large":
        pts = (torch.rand(b, n, 3, generator=g, dtype=torch.float64) * 2 - 1) * 1e4
    else:
        raise ValueError(kind)
    return pts.to(dtype)


@st.composite
def clouds(draw, min_n: int = 1, max_n: int = 40, max_b: int = 3, dtype=torch.float32,
           kinds=KINDS):
    """(B, N, 3) clouds of one of KINDS."""
    b = draw(st.integers(1, max_b))
    n = draw(st.integers(min_n, max_n))
    kind = draw(st.sampled_from(kinds))
    if kind == "drawn":
        arr = draw(hnp.arrays(np.float32, (b, n, 3),
                              elements=st.floats(-1e4, 1e4, width=32, allow_subnormal=False)))
        return torch.from_numpy(arr).to(dtype)
    return make_cloud(kind, b, n, draw(st.integers(0, 2**31 - 1)), dtype)


dtypes = st.sampled_from([torch.float32, torch.float64])


def p2pl_problem(b: int, n: int, seed: int, dtype=torch.float64, noise: float = 0.05):
    """A random point-to-plane problem: src, tgt = src + noise, unit normals, weights > 0."""
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(b, n, 3, generator=g, dtype=torch.float64) * 10
    tgt = src + noise * torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    nrm = torch.nn.functional.normalize(torch.randn(b, n, 3, generator=g, dtype=torch.float64),
                                        dim=-1)
    w = torch.rand(b, n, generator=g, dtype=torch.float64) + 0.1
    return [t.to(dtype) for t in (src, tgt, nrm, w)]


def bad_clouds():
    """(P, NRM, NAN, INF): a (2, 10, 3) cloud, unit normals, and copies with a NaN at
    (cloud 1, point 4, z) and an inf at (cloud 0, point 0, x), for the error tests."""
    import math

    g = torch.Generator().manual_seed(11)
    p = torch.randn(2, 10, 3, generator=g)
    nrm = torch.nn.functional.normalize(torch.randn(2, 10, 3, generator=g), dim=-1)
    nan, inf = p.clone(), p.clone()
    nan[1, 4, 2] = math.nan
    inf[0, 0, 0] = math.inf
    return p, nrm, nan, inf


def scoped_variant(op: str, name: str):
    """The kernel variant ``name`` of ``op`` inside the block (``ops.kernel_variant``; also
    inside hypothesis tests, where function-scoped fixtures are refused)."""
    from unpwc_svdlo import ops
    return ops.kernel_variant(op, name)


def knn_paths() -> list[str]:
    """The CPU knn paths this machine runs (the knn_cpu variants): nanoflann always, the AVX2
    and AVX-512 searches where the CPU has them (the op raises ValueError for the others)."""
    from unpwc_svdlo import ops
    found = []
    pts = torch.randn(1, 40, 3)
    for path in ("kdtree", "avx2", "avx512"):
        with scoped_variant("knn_cpu", path):
            try:
                ops.knn(pts, pts, 4)
                found.append(path)
            except ValueError:
                pass
    return found
