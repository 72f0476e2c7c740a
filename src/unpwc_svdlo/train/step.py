"""One optimisation step of the paper's loss, shared by :class:`~unpwc_svdlo.train.Trainer`
and :meth:`unpwc_svdlo.Odometry.adapt`: the optimiser and the weight average a training
configuration asks for, the loss of a collated batch of pairs, and the step itself.
"""

from __future__ import annotations

import contextlib

import torch

from unpwc_svdlo.ops import unchecked
from unpwc_svdlo.train.config import TrainConfig
from unpwc_svdlo.train.loss import LossResult, unsupervised_loss

__all__ = ["batch_loss", "make_ema", "make_optimizer", "optimisation_step", "to_device"]


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig, lr: float | None = None
                   ) -> torch.optim.Adam:
    """Adam with the configuration's betas and weight decay, at ``lr`` (default ``cfg.lr``)."""
    return torch.optim.Adam(model.parameters(), lr=cfg.lr if lr is None else lr,
                            betas=cfg.betas, weight_decay=cfg.weight_decay)


def make_ema(model: torch.nn.Module, decay: float):
    """The exponential moving average of ``model``'s weights (buffers included) that a
    configuration with ``ema_decay`` > 0 keeps, or None for ``decay`` 0."""
    if decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def to_device(batch: dict, device: torch.device) -> dict:
    """A collated batch (:func:`unpwc_svdlo.train.pairs.collate_pairs`) on ``device``."""
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def batch_loss(model: torch.nn.Module, batch: dict, amp: bool = False,
               unchecked_kernels: bool = False) -> LossResult:
    """The paper's loss of ``model`` on a collated batch already on the model's device.

    ``amp``: the forward under bf16 autocast (CUDA only; the loss stays float32).
    ``unchecked_kernels``: the forward's and the loss's CUDA kernels skip their synchronising
    data checks (the clouds come from the checked preprocessing); a backward after the call
    runs checked.
    """
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if amp \
        else contextlib.nullcontext()
    checks = unchecked() if unchecked_kernels else contextlib.nullcontext()
    with checks:
        with autocast:
            out = model(batch["src_points"], batch["src_normals"], batch["tgt_points"],
                        batch["tgt_normals"])
        return unsupervised_loss(out.rotations, out.translations, out.levels,
                                 batch["src_loss"], batch["tgt_loss"],
                                 batch["tgt_loss_normals"], batch["src_mask"])


def optimisation_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: dict,
                      amp: bool = False, unchecked_kernels: bool = False, ema=None,
                      averaged: torch.nn.Module | None = None) -> LossResult:
    """One step on a collated batch on the model's device: the loss (:func:`batch_loss`), its
    gradients, the optimiser's update and, with ``ema``, the average's update from
    ``averaged`` (the bare network when ``model`` is a DDP wrapper; default ``model``).
    Returns the LossResult (its tensors still attached to the graph)."""
    loss = batch_loss(model, batch, amp, unchecked_kernels)
    optimizer.zero_grad(set_to_none=True)
    loss.total.backward()
    optimizer.step()
    if ema is not None:
        ema.update_parameters(model if averaged is None else averaged)
    return loss
