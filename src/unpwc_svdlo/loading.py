"""Devices and weights for inference: ``resolve_device`` and ``load_weights`` (checkpoints
read with ``weights_only=True``, never unpickled blindly). A file that is not a checkpoint,
or one whose weights do not fit its network, is refused with one line naming the file, what
was expected and why."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from unpwc_svdlo.model.config import ModelConfig

__all__ = ["WEIGHTS_DIR", "inference_state", "load_state", "load_weights", "resolve_device"]

# The shipped weights: <name>.pt and, beside each, <name>_config.json (the training recipe).
WEIGHTS_DIR = Path(__file__).parent / "weights"

_EXPECTED = ("is not a unpwc_svdlo checkpoint (expected a file written by torch.save with "
             "'config' and 'model' entries)")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_ENFORCE = re.compile(r"^\s*\[enforce fail at [^\]]*\]\s*\.?\s*")


def resolve_device(device, what: str = "Odometry") -> torch.device:
    """``"auto"`` (CUDA when usable, else CPU), ``"cpu"``, ``"cuda[:i]"`` or a torch.device;
    ``what`` names the caller in the error messages."""
    if isinstance(device, str) and device == "auto":
        from unpwc_svdlo._ext import build_info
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
        from unpwc_svdlo._ext import build_info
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
    network such a run is meant to be used with. Resuming reads
    ``ckpt["model"]`` directly, never this."""
    ema = ckpt.get("ema") if isinstance(ckpt, dict) else None
    if not isinstance(ema, dict):
        return ckpt["model"]
    state = {k[len("module."):]: v for k, v in ema.items() if k.startswith("module.")}
    if set(state) != set(ckpt["model"]):
        raise ValueError("the checkpoint's weight average (ema) does not hold the same "
                         "entries as its model")
    return state


def _one_line(text: str, limit: int = 120) -> str:
    """The first sentence of ``text``'s first non-empty line, at most ``limit`` characters."""
    line = next((ln.strip() for ln in _ANSI.sub("", text).splitlines() if ln.strip()), "")
    line = line.split(". ")[0].rstrip(".")
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _load_failure(path: Path, err: BaseException) -> str:
    """Why ``torch.load`` refused ``path``, in a few words: what the file begins with when
    that is neither of torch.save's formats, else the first sentence of torch's reason."""
    with open(path, "rb") as f:
        head = f.read(8)
    if not head:
        return "the file is empty"
    if not head.startswith((b"PK", b"\x80")):
        return (f"it is neither a zip archive nor a pickle, the formats torch.save writes (it "
                f"begins with {head!r})")
    text = str(err).split("WeightsUnpickler error:", 1)[-1]
    return f"torch.load failed ({type(err).__name__}: " \
           f"{_one_line(_ENFORCE.sub('', text)) or 'no message'})"


def _read_checkpoint(path: Path) -> tuple[dict, dict]:
    """``(config dict, state dict)`` of the checkpoint file ``path``; ValueError in one line
    (:data:`_EXPECTED`) when it is not one."""
    def refused(reason: str) -> ValueError:
        return ValueError(f"weights: {path} {_EXPECTED}: {reason}")

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:   # noqa: BLE001 - torch raises many kinds for a file not its own
        raise refused(_load_failure(path, err)) from None
    if not isinstance(ckpt, dict):
        raise refused(f"it holds a {type(ckpt).__name__}, not a dict")
    missing = [k for k in ("config", "model") if k not in ckpt]
    if missing:
        keys = sorted(str(k) for k in ckpt)
        raise refused(f"its dict has no {' and no '.join(repr(k) for k in missing)} entry "
                      f"(keys: {', '.join(keys[:8]) or 'none'}{', ...' if len(keys) > 8 else ''})")
    config = ckpt["config"].get("model") if isinstance(ckpt["config"], dict) else None
    if not isinstance(config, dict):
        raise refused("its 'config' entry holds no 'model' dict (the network's configuration)")
    if not isinstance(ckpt["model"], dict) or not all(
            isinstance(v, torch.Tensor) for v in ckpt["model"].values()):
        raise refused("its 'model' entry is not a state dict (a dict of tensors)")
    try:
        state = inference_state(ckpt)
    except ValueError as err:
        raise refused(str(err)) from None
    return config, state


def load_state(model: torch.nn.Module, state: dict, source="the weights") -> None:
    """``model.load_state_dict(state)``, refused in one line that counts the missing,
    unexpected and reshaped entries (and names the first of each) when they do not fit;
    ``source`` names where the weights came from."""
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        own = model.state_dict()
        shape = lambda v: tuple(getattr(v, "shape", ()))   # noqa: E731
        problems = [(sorted(set(own) - set(state)), "missing"),
                    (sorted(set(state) - set(own)), "unexpected"),
                    (sorted(k for k in set(own) & set(state) if shape(own[k]) !=
                            shape(state[k])), "of another shape")]
        parts = [f"{len(keys)} {what} (first {keys[0]!r})" for keys, what in problems if keys]
        raise ValueError(f"weights: {source}: the state dict does not fit the network of its "
                         f"configuration: {', '.join(parts) or _one_line(str(err))}") from None


def load_weights(source) -> tuple[ModelConfig, dict]:
    """``(ModelConfig, float32 state dict)`` from a checkpoint path or a ``(config,
    state_dict)`` pair (config a ModelConfig or its dict).

    A checkpoint is a ``torch.save``'d dict with ``{"config": {"model": {...}}, "model":
    state_dict}``, read with ``weights_only=True`` (a run's ``last.pt`` with a weight
    average gives the average, see :func:`inference_state`); float16 tensors become
    float32, and a ``module.`` / ``_orig_mod.`` prefix on every key (DDP, torch.compile) is
    dropped. A file that is not such a checkpoint raises a one-line ValueError: ``weights:
    PATH is not a unpwc_svdlo checkpoint (expected ...): why``.
    """
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"weights: no checkpoint at {path}")
        config, state = _read_checkpoint(path)
        try:
            config = ModelConfig.from_dict(config)
        except (TypeError, ValueError) as err:
            raise ValueError(f"weights: {path} {_EXPECTED}: its 'config' -> 'model' entry is "
                             f"not a network configuration ({_one_line(str(err))})") from None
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
