"""Argument checks shared by the op wrappers and their fake (meta) kernels.

Only metadata is inspected here (types, dtypes, shapes, devices), so the checks are free and
work under torch.compile. Data-dependent checks (non-finite coordinates, index ranges) run
inside the compiled kernels, which raise ValueError as well.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch

import unpwc_svdlo._ext
from unpwc_svdlo._ext import build_info

_FLOATS = (torch.float32, torch.float64)
# Read once at import: torch.compile cannot trace the pybind11 call inside a graph.
_HAS_CUDA_KERNELS = bool(build_info()["cuda"])


def tensor(op: str, name: str, t: object) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{op}: {name} must be a torch.Tensor, got {type(t).__name__}")
    return t


def floating(op: str, name: str, t: object) -> torch.Tensor:
    t = tensor(op, name, t)
    if t.dtype not in _FLOATS:
        raise TypeError(f"{op}: {name} must be float32 or float64, got {t.dtype}")
    return t


def points(op: str, name: str, t: object) -> torch.Tensor:
    """A (B, N, 3) float cloud batch."""
    t = floating(op, name, t)
    if t.dim() != 3 or t.shape[-1] != 3:
        raise ValueError(f"{op}: {name} must have shape (B, N, 3), got {tuple(t.shape)}")
    return t


def rows(op: str, name: str, t: object) -> torch.Tensor:
    """A non-empty (N, C >= 3) float table whose first three columns are x, y, z."""
    t = floating(op, name, t)
    if t.dim() != 2 or t.shape[1] < 3:
        raise ValueError(f"{op}: {name} must have shape (N, C) with C >= 3, "
                         f"got {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise ValueError(f"{op}: {name} is empty")
    return t


def plane_fit(op: str, points_: torch.Tensor, k: object) -> int:
    """(B, N, 3) clouds of N >= 3 points and 3 <= k <= N neighbours per plane fit."""
    points(op, "points", points_)
    n = points_.shape[1]
    if n < 3:
        raise ValueError(f"{op}: a plane fit needs at least 3 points per cloud, got N={n}")
    return integer(op, "k", k, 3, n)


def index(op: str, name: str, t: object) -> torch.Tensor:
    t = tensor(op, name, t)
    if t.dtype != torch.int64:
        raise TypeError(f"{op}: {name} must be int64, got {t.dtype}")
    return t


def integer(op: str, name: str, v: object, lo: int, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"{op}: {name} must be an int, got {type(v).__name__}")
    if v < lo or (hi is not None and v > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{op}: {name} must be in {bound}, got {v}")
    return v


def same(op: str, names: tuple[str, ...], ts: tuple[torch.Tensor, ...], dtype: bool = True):
    first = ts[0]
    for name, t in zip(names[1:], ts[1:]):
        if t.device != first.device:
            raise ValueError(f"{op}: {names[0]} is on {first.device} but {name} is on {t.device}")
        if dtype and t.dtype != first.dtype:
            raise TypeError(f"{op}: {names[0]} is {first.dtype} but {name} is {t.dtype}")


def device_supported(op: str, t: torch.Tensor) -> None:
    """CUDA tensors need CUDA kernels in this build; say how to get them."""
    if t.device.type == "cuda":
        if not _HAS_CUDA_KERNELS:
            raise RuntimeError(
                f"{op}: got a CUDA tensor, but this unpwc_svdlo build has no CUDA kernels. "
                "Rebuild on a machine with a CUDA toolkit and a CUDA build of torch: "
                "`pip install --no-build-isolation .` (UNPWC_SVDLO_CUDA=ON to insist).")
    elif t.device.type not in ("cpu", "meta"):
        raise RuntimeError(f"{op}: tensors on {t.device.type} are not supported (cpu or cuda)")


@contextlib.contextmanager
def unchecked() -> Iterator[None]:
    """Skip the CUDA kernels' data-dependent input checks on this thread, for a block of
    work on tensors known to be good (``Odometry`` runs its network forward this way).

    Every CUDA op checks its inputs' values on the device (non-finite coordinates, indices
    out of range, negative weights) and reads the result back, which makes each call wait for
    the GPU: a network forward of about a hundred ops then cannot queue its kernels ahead.
    Inside this block those checks are not run and nothing is read back. The kernels stay
    memory-safe: ``group`` gathers zeros for an index out of range, ``knn`` returns indices in
    range (non-finite distances where the input was not finite), ``p2pl_solve`` returns
    non-finite solutions for non-finite systems; but nothing raises, so check the results
    (Odometry checks every pose it returns). The shape, dtype and device checks stay, the CPU
    kernels always check (their checks cost no wait), and other threads are not affected
    (autograd's backward runs checked, but for the index checks of knn's and group's
    backward, which re-check nothing their forward did not make or check). Nests; the
    previous setting comes back on exit.
    """
    before = unpwc_svdlo._ext._C._data_checks()
    unpwc_svdlo._ext._C._set_data_checks(False)
    try:
        yield
    finally:
        unpwc_svdlo._ext._C._set_data_checks(before)


def data_checked() -> bool:
    """Whether this thread runs the data-dependent checks (False inside :func:`unchecked`)."""
    return bool(unpwc_svdlo._ext._C._data_checks())
