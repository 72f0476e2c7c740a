"""Pure-torch references of every op: the oracles of the tests, written for clarity.

Each computes the same function as the compiled kernel (same tie rules, same evaluation
order of squared distances), with plain torch ops and autograd.
"""

from __future__ import annotations

import torch


def _sqdist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|a - b|^2 over the last dim (3), as ((dx*dx + dy*dy) + dz*dz), broadcasting."""
    d = a - b
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    return (dx * dx + dy * dy) + dz * dz


def farthest_point_sample(points: torch.Tensor, m: int) -> torch.Tensor:
    """The naive O(N m) loop: start at 0, argmax of the running min distance (first max)."""
    b, n, _ = points.shape
    idx = torch.zeros((b, m), dtype=torch.int64)
    mind = torch.full((b, n), float("inf"), dtype=points.dtype)
    last = torch.zeros(b, dtype=torch.int64)
    rows = torch.arange(b)
    for s in range(1, m):
        d = _sqdist(points, points[rows, last][:, None, :])
        mind = torch.minimum(mind, d)
        last = torch.argmax(mind, dim=1)
        idx[:, s] = last
    return idx


def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Brute force: all squared distances, stable sort, first k (ties to the lower index)."""
    d = _sqdist(query[:, :, None, :], ref[:, None, :, :])
    order = torch.sort(d.detach(), dim=2, stable=True).indices[:, :, :k]
    return torch.gather(d, 2, order), order


def group(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    b = torch.arange(features.shape[0])[:, None, None]
    return features[b, idx]


def voxel_mean(points: torch.Tensor, voxel_size: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """torch.unique over the integer cells (lexicographic order), float64 means."""
    vs = torch.tensor(voxel_size, dtype=points.dtype)
    cells = torch.floor(points[:, :3] / vs).to(torch.int64)
    _, inverse, counts = torch.unique(cells, dim=0, return_inverse=True, return_counts=True)
    sums = torch.zeros((counts.shape[0], points.shape[1]), dtype=torch.float64)
    sums.index_add_(0, inverse, points.to(torch.float64))
    return (sums / counts[:, None]).to(points.dtype), counts, inverse


def drop_lowest(points: torch.Tensor, drop: int) -> torch.Tensor:
    """A stable sort by z, its first ``drop`` rows dropped, the rest back in input order."""
    order = torch.sort(points[:, 2], stable=True).indices
    keep = torch.sort(order[drop:]).values
    return points[keep, :3]


def estimate_normals(points: torch.Tensor, k: int) -> torch.Tensor:
    """Smallest eigenvector (torch.linalg.eigh, float64) of each k-neighbourhood's covariance,
    signed so that n . p <= 0."""
    _, idx = knn(points, points, k)
    nb = group(points.to(torch.float64), idx)                  # (B, N, k, 3)
    centred = nb - nb.mean(dim=2, keepdim=True)
    cov = centred.transpose(-1, -2) @ centred                  # (B, N, 3, 3)
    normals = torch.linalg.eigh(cov).eigenvectors[..., 0]      # ascending eigenvalues
    facing = (normals * points.to(torch.float64)).sum(-1, keepdim=True)
    normals = torch.where(facing > 0, -normals, normals)
    return normals.to(points.dtype)


def p2pl_system(src, tgt, normals):
    """The paper's rows: A (B, N, 6) = [s x n, n], b (B, N) = n . (t - s)."""
    a = torch.cat([torch.cross(src, normals, dim=-1), normals], dim=-1)
    b = (normals * (tgt - src)).sum(-1)
    return a, b


def p2pl_solve(src, tgt, normals, weights=None, rtol=None):
    """x = pinv(sqrt(W) A) sqrt(W) b through torch.linalg.svd in float64, singular values
    kept where sigma^2 > rtol * sigma_max^2; eigvals = sigma^2 ascending."""
    if rtol is None:
        rtol = 1e-12 if src.dtype == torch.float64 else 1e-6
    dtype = src.dtype
    a, b = p2pl_system(src.double(), tgt.double(), normals.double())
    if weights is not None:
        sw = weights.double().sqrt()
        a, b = a * sw[..., None], b * sw
    if a.shape[1] < 6:  # zero rows change nothing but give svd six singular values
        pad = 6 - a.shape[1]
        a = torch.cat([a, a.new_zeros((a.shape[0], pad, 6))], 1)
        b = torch.cat([b, b.new_zeros((b.shape[0], pad))], 1)
    u, s, vh = torch.linalg.svd(a, full_matrices=False)       # s descending, (B, 6)
    lam = s * s
    keep = lam > rtol * lam[:, :1]
    inv = torch.where(keep, 1.0 / torch.where(keep, s, torch.ones_like(s)), torch.zeros_like(s))
    x = (vh.transpose(-1, -2) @ (inv[..., None] * (u.transpose(-1, -2) @ b[..., None])))[..., 0]
    return x.to(dtype), lam.flip(-1).to(dtype)
