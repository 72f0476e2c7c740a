"""Checkpoints: atomic writes, RNG states, and loading that works with ``weights_only=True``.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only (the config as a
dict), so ``torch.load(path, weights_only=True)`` reads it:

``format`` (int), ``kind`` ("last", "best", or "epoch" for a ``keep_epochs`` run's
``epoch_NNN.pt``, which holds what a best.pt holds), ``config`` (TrainConfig.to_dict()),
``model`` (state dict), ``epoch`` (epochs finished, or the epoch in progress when
``epoch_step`` > 0), ``epoch_step`` (steps done in that epoch), ``step`` (global steps),
``best_t_rel`` (float), ``metrics`` (the last validation, a dict), and for "last" also
``optimizer``, ``scheduler`` and ``rng`` (see :func:`rng_state`).
"""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo.loading import inference_state
from unpwc_svdlo.model.config import ModelConfig

__all__ = ["FORMAT", "atomic_save", "load_checkpoint", "load_checkpoint_weights",
           "model_config_diff", "rng_state", "set_rng_state"]

FORMAT = 1


def atomic_save(obj: dict, path: str | Path) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``: a
    reader sees the old file or the new one, never a partial one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def rng_state() -> dict:
    """The CPU torch generator, numpy's global state, python ``random`` and (when present)
    every CUDA generator, as tensors, numbers and lists."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, pystate, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": {"version": int(version), "state": list(pystate), "gauss_next": gauss_next},
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` captured (CUDA generators only where present)."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))
    if state["cuda"] and torch.cuda.is_available():
        cuda = list(state["cuda"])[:torch.cuda.device_count()]
        torch.cuda.set_rng_state_all(cuda)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read one of our checkpoints with ``weights_only=True``; clear errors for a missing
    file or a file that is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint {path}")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 (pickle errors have many types)
        raise ValueError(f"{path}: not a readable unpwc_svdlo checkpoint ({err})") from None
    if not isinstance(ck, dict) or "format" not in ck or "model" not in ck or "config" not in ck:
        raise ValueError(f"{path}: not an unpwc_svdlo checkpoint (missing format/model/config)")
    if ck["format"] != FORMAT:
        raise ValueError(f"{path}: checkpoint format {ck['format']}, this version reads "
                         f"{FORMAT}")
    return ck


def load_checkpoint_weights(path: str | Path) -> tuple[ModelConfig, dict]:
    """``(ModelConfig, state_dict)`` of a ``last.pt`` or ``best.pt``, on the CPU:
    ``UnPWCSVDLO(cfg).load_state_dict(state)`` rebuilds the trained network (the weight
    average of a ``last.pt`` that has one: :func:`unpwc_svdlo.loading.inference_state`)."""
    ck = load_checkpoint(path)
    return ModelConfig.from_dict(ck["config"]["model"]), inference_state(ck)


def model_config_diff(a: ModelConfig, b: ModelConfig) -> list[str]:
    """The fields where two model configs differ, as ``"name: a vs b"``."""
    da, db = a.to_dict(), b.to_dict()
    return [f"{k}: {da[k]!r} vs {db[k]!r}" for k in da if da[k] != db.get(k)]
