"""Several network passes over one pair: each pass on the source moved by the pose so far.

The paper runs the network once a pair (``passes=1``, the default of
:class:`~unpwc_svdlo.Odometry`, :func:`unpwc_svdlo.train.validate.estimate_trajectory` and
``scripts/eval_sim.py``). A network that measures whatever motion is left can be run again
on the source moved by its first answer, like an ICP iteration, and its answers composed:
``Odometry(passes=N)`` and ``unpwc-svdlo run --passes N``. Whether that helps depends on
the weights and the data (docs/odometry.md); ``scripts/diagnose_pose.py --iterate`` shows
what each pass does.
"""

from __future__ import annotations

from typing import Iterator

import torch

__all__ = ["check_passes", "finite_or_identity", "iterate_passes", "network_passes"]


def check_passes(passes, what: str = "passes") -> int:
    """``passes`` if it is a positive int, else ValueError naming ``what``."""
    if isinstance(passes, bool) or not isinstance(passes, int) or passes < 1:
        raise ValueError(f"{what}: passes must be a positive int, got {passes!r}")
    return passes


def finite_or_identity(R: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, 3), (B, 3) poses with every row that is not finite replaced by the identity."""
    ok = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(T).all(1)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    return torch.where(ok[:, None, None], R, eye), torch.where(ok[:, None], T, torch.zeros_like(T))


def iterate_passes(model: torch.nn.Module, src_points: torch.Tensor, src_normals: torch.Tensor,
                   tgt_points: torch.Tensor, tgt_normals: torch.Tensor, passes: int,
                   first=None) -> Iterator[tuple[torch.Tensor, torch.Tensor, object]]:
    """After each of ``passes`` network calls: the composed pose ``(R, T)`` (float64, (B, 3, 3)
    and (B, 3), mapping source points into the target frame) and that call's output.

    Pass n runs on the source (points and normals) moved by the pose of passes 1..n-1, and
    its pose (dR, dT) is composed onto it: R = dR R, T = dR T + dT. A row whose pose is not
    finite stays so (it is composed as it is) but the next pass sees that row's source
    unmoved, so the network never gets a non-finite cloud from a bad pass. ``first``: the
    first pass's output when the caller has it already (a chain's forward,
    :meth:`UnPWCSVDLO.forward_chain`), else None.
    """
    check_passes(passes, "iterate_passes")
    out = model(src_points, src_normals, tgt_points, tgt_normals) if first is None else first
    R, T = out.R.double(), out.T.double()
    yield R, T, out
    if passes == 1:
        return
    sp, sn = src_points.double(), src_normals.double()
    for _ in range(1, passes):
        Rm, Tm = finite_or_identity(R, T)
        out = model((sp @ Rm.transpose(1, 2) + Tm[:, None]).to(src_points.dtype),
                    (sn @ Rm.transpose(1, 2)).to(src_normals.dtype), tgt_points, tgt_normals)
        dR, dT = out.R.double(), out.T.double()
        R, T = dR @ R, (dR @ T[..., None])[..., 0] + dT
        yield R, T, out


def network_passes(model: torch.nn.Module, src_points: torch.Tensor, src_normals: torch.Tensor,
                   tgt_points: torch.Tensor, tgt_normals: torch.Tensor, passes: int = 1,
                   first=None) -> tuple[torch.Tensor, torch.Tensor, object]:
    """The composed pose after ``passes`` passes and the last call's output (see
    :func:`iterate_passes`); ``passes=1`` is one plain call, its pose in float64."""
    for step in iterate_passes(model, src_points, src_normals, tgt_points, tgt_normals, passes,
                               first):
        pass
    return step
