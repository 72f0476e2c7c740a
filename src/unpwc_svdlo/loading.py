"""Devices and weights for inference: ``resolve_device`` and ``load_weights`` (checkpoints
read with ``weights_only=True``, never unpickled blindly)."""

from __future__ import annotations

from pathlib import Path

import torch

from unpwc_svdlo.model.config import ModelConfig

__all__ = ["inference_state", "load_weights", "resolve_device"]


def resolve_device(device, what: str = "Odometry") -> torch.device:
    """``"auto"`` (CUDA when usable, else CPU), ``"cpu"``, ``"cuda[:i]"`` or a torch.device;
    ``what`` names the caller in the error messages."""
    if isinstance(device, str) and device == "auto":
        from unpwc_svdlo import build_info
        cuda = torch.cuda.is_available() and build_info()["cuda"]
        return torch.device("cuda" if cuda else "cpu")
    if not isinstance(device, (str, torch.device)):
        raise TypeError(f"{what}: device must be 'auto', 'cpu', 'cuda' or a torch.device, "
                        f"got {type(device).__name__}")
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise ValueError(f"{what}: unknown device {device!r} ({err})") from None
    if dev.type == "cuda":
        from unpwc_svdlo import build_info
        if not torch.cuda.is_available():
            raise RuntimeError(f"{what}: device {str(dev)!r} asked for, but CUDA is not "
                               f"available (torch {torch.__version__}, no GPU or a CPU build)")
        if not build_info()["cuda"]:
            raise RuntimeError(f"{what}: CUDA asked for, but unpwc_svdlo was built without its "
                               "CUDA kernels (docs/build.md)")
    elif dev.type != "cpu":
        raise ValueError(f"{what}: device must be CPU or CUDA, got {str(dev)!r}")
    return dev


def inference_state(ckpt: dict) -> dict:
    """The state dict a checkpoint offers for inference: ``ckpt["model"]``, except that a
    ``last.pt`` of a run with ``ema_decay`` > 0 offers its weight average (``ckpt["ema"]``,
    an AveragedModel state dict: ``module.``-prefixed keys plus ``n_averaged``), the
    network such a run is meant to be used with (docs/decisions.md 44). Resuming reads
    ``ckpt["model"]`` directly, never this."""
    ema = ckpt.get("ema") if isinstance(ckpt, dict) else None
    if not isinstance(ema, dict):
        return ckpt["model"]
    state = {k[len("module."):]: v for k, v in ema.items() if k.startswith("module.")}
    if set(state) != set(ckpt["model"]):
        raise ValueError("the checkpoint's weight average (ema) does not hold the same "
                         "entries as its model")
    return state


def load_weights(source) -> tuple[ModelConfig, dict]:
    """``(ModelConfig, float32 state dict)`` from a checkpoint path or a ``(config,
    state_dict)`` pair (config a ModelConfig or its dict).

    A checkpoint is a ``torch.save``'d dict with ``{"config": {"model": {...}}, "model":
    state_dict}``, read with ``weights_only=True`` (a run's ``last.pt`` with a weight
    average gives the average, see :func:`inference_state`); float16 tensors become
    float32, and a ``module.`` / ``_orig_mod.`` prefix on every key (DDP, torch.compile) is
    dropped.
    """
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"Odometry: no checkpoint at {path}")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise ValueError(f"Odometry: {path} is not a loadable checkpoint ({err})") from None
        try:
            config, state = ckpt["config"]["model"], inference_state(ckpt)
        except (TypeError, KeyError):
            raise ValueError(f"Odometry: {path} lacks the 'config' -> 'model' and 'model' "
                             f"entries of a checkpoint") from None
    elif isinstance(source, (tuple, list)) and len(source) == 2:
        config, state = source
    else:
        raise TypeError(f"Odometry: weights must be a checkpoint path or a (config, "
                        f"state_dict) pair, got {type(source).__name__}")
    if isinstance(config, dict):
        config = ModelConfig.from_dict(config)
    if not isinstance(config, ModelConfig) or not isinstance(state, dict):
        raise TypeError("Odometry: weights must hold a ModelConfig (or its dict) and a dict")
    for prefix in ("module.", "_orig_mod."):      # saved from DDP or torch.compile wrappers
        if state and all(k.startswith(prefix) for k in state):
            state = {k[len(prefix):]: v for k, v in state.items()}
    state = {k: v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v
             for k, v in state.items()}
    return config, state
