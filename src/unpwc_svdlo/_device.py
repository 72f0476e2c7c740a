"""Small host-to-device copies that do not make the host wait for the device."""

from __future__ import annotations

import torch

__all__ = ["to_device"]


def to_device(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A small CPU tensor on ``device``: on CUDA through pinned memory without waiting (a
    copy from pageable memory may wait for the device's queue)."""
    if device.type != "cuda":
        return t.to(device)
    return t.pin_memory().to(device, non_blocking=True)
