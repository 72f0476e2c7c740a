"""The entry point behind ``unpwc-svdlo train`` and ``python -m unpwc_svdlo.train``."""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path
from typing import Callable

import torch

from unpwc_svdlo.train.checkpoint import load_checkpoint, model_config_diff
from unpwc_svdlo.train.config import TrainConfig, apply_overrides
from unpwc_svdlo.train.distributed import setup_distributed, teardown_distributed
from unpwc_svdlo.train.pairs import (FramePairs, PreprocessedSequence, open_sequences,
                                     preprocessed_sequence)
from unpwc_svdlo.train.trainer import Trainer, default_model_factory

__all__ = ["build_trainer", "resolve_config", "train_main"]


def _names(seqs) -> list[str]:
    if seqs is None:
        return []
    if isinstance(seqs, str):
        seqs = seqs.split(",")
    return [str(s).strip() for s in seqs if str(s).strip()]


def resolve_config(config: str | Path | None, out: Path, resume: bool, epochs: int | None,
                   overrides: dict | None) -> tuple[TrainConfig, dict | None]:
    """The run's configuration and, when resuming, the loaded ``out/last.pt``.

    Fresh run: ``config`` (default: the paper's defaults) with ``overrides`` and ``epochs``
    applied; refuses a folder that already holds a ``last.pt``. Resume: ``config`` (default:
    the checkpoint's own) with the same changes; refuses a checkpoint whose model config
    differs from it.
    """
    last = out / "last.pt"
    ck = None
    if resume:
        if not last.is_file():
            raise FileNotFoundError(f"resume: no checkpoint {last} to resume from")
        ck = load_checkpoint(last)
        if ck.get("kind") != "last" or "optimizer" not in ck:
            raise ValueError(f"resume: {last} is not a resumable checkpoint (kind "
                             f"{ck.get('kind')!r})")
        ck_cfg = TrainConfig.from_dict(ck["config"])
        base = TrainConfig.load(config) if config is not None else ck_cfg
    else:
        if last.exists():
            raise FileExistsError(f"{out} already holds a training run ({last}); pass resume "
                                  f"(--resume) to continue it or choose another output folder")
        base = TrainConfig.load(config) if config is not None else TrainConfig()
    cfg = apply_overrides(base, overrides)
    if epochs is not None:
        cfg = apply_overrides(cfg, {"epochs": int(epochs)})
    if ck is not None:
        diff = model_config_diff(ck_cfg.model, cfg.model)
        if diff:
            raise ValueError(f"resume: {last} was trained with a different model config "
                             f"(checkpoint vs requested: {'; '.join(diff)})")
    return cfg, ck


def _preprocess_all(opened: list, cfg: TrainConfig, with_loss: bool, device: torch.device,
                    cache: torch.device, console, what: str,
                    cache_dir: Path | None = None) -> list[PreprocessedSequence]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    total = sum(len(s) for _, s in opened)
    out = []
    with Progress(TextColumn(f"preprocessing {what}"), BarColumn(), MofNCompleteColumn(),
                  console=console, disable=console is None) as progress:
        task = progress.add_task(what, total=total)
        for name, seq in opened:
            out.append(preprocessed_sequence(
                name, seq, cfg.preprocess, cfg.loss_normal_k, with_loss=with_loss,
                device=device, cache_device=cache,
                progress=lambda n: progress.advance(task, n), cache_dir=cache_dir))
    return out


def build_trainer(config: str | Path | None, data: str | Path, train_seqs, val_seqs,
                  out: str | Path, resume: bool = False, device: str = "auto",
                  epochs: int | None = None, time_budget: float | None = None,
                  overrides: dict | None = None, model_factory: Callable = default_model_factory,
                  clock: Callable[[], float] = time.monotonic,
                  init: str | Path | None = None,
                  preprocess_cache: str | Path | None = None) -> Trainer:
    """Everything :func:`train_main` does before the loop: process group, config, sequences
    opened and preprocessed, run folder with ``config.json``; returns the :class:`Trainer`."""
    start = clock()
    info, dev = setup_distributed(device)
    try:
        return _build(config, data, train_seqs, val_seqs, Path(out), resume, epochs,
                      time_budget, overrides, model_factory, clock, start, info, dev, init,
                      preprocess_cache)
    except BaseException:
        teardown_distributed(info)
        raise


# Config fields a warm start may change: neighbourhood sizes, which leave every parameter's
# shape as it is (the network then computes a different function from the same weights).
INIT_MAY_CHANGE = ("conv_k", "cost_k", "predictor_k")


def _init_factory(init: Path, model_cfg, model_factory: Callable) -> tuple[Callable, dict]:
    """A model factory that loads ``init``'s weights (a checkpoint or exported weights, whose
    model config must be the run's but for :data:`INIT_MAY_CHANGE`, which is warned about),
    and what to record about it."""
    from unpwc_svdlo.loading import load_weights
    if not init.is_file():
        raise FileNotFoundError(f"init: no weights file {init}")
    icfg, state = load_weights(init)
    changed = [f for f in INIT_MAY_CHANGE if getattr(icfg, f) != getattr(model_cfg, f)]
    if dataclasses.replace(icfg, **{f: getattr(model_cfg, f) for f in changed}) != model_cfg:
        raise ValueError(f"init: {init} holds a different model ({icfg}) than the run's "
                         f"config asks for ({model_cfg}); pass the config it was trained with")
    if changed:
        warnings.warn("init: warm start with other neighbourhoods than the weights were "
                      "trained with (" + ", ".join(f"{f} {getattr(icfg, f)} -> "
                                                   f"{getattr(model_cfg, f)}" for f in changed)
                      + "): the parameters are the same, the function they compute is not",
                      stacklevel=2)

    def factory(cfg):
        model = model_factory(cfg)
        model.load_state_dict(state)
        return model
    return factory, {"init": str(init), "model": icfg.to_dict()}


def _build(config, data, train_seqs, val_seqs, out, resume, epochs, time_budget, overrides,
           model_factory, clock, start, info, dev, init=None, preprocess_cache=None
           ) -> Trainer:
    train_names, val_names = _names(train_seqs), _names(val_seqs)
    if not train_names:
        raise ValueError("no training sequences given")
    if time_budget is not None and not time_budget >= 0:
        raise ValueError(f"time_budget must be >= 0 seconds, got {time_budget}")
    cfg, ck = resolve_config(config, out, resume, epochs, overrides)
    cdir = None if preprocess_cache is None else Path(preprocess_cache)
    if cdir is not None:    # before any preprocessing, so a bad folder costs none
        if cdir.exists() and not cdir.is_dir():
            raise ValueError(f"preprocess_cache {cdir} is a file, not a folder")
        cdir.mkdir(parents=True, exist_ok=True)
    init_record = None
    if init is not None:
        if resume:
            raise ValueError("init starts a new run from trained weights (a warm start with "
                             "a fresh optimiser); it does not go with resume")
        model_factory, init_record = _init_factory(Path(init), cfg.model, model_factory)
    opened_train = open_sequences(data, train_names, "training")
    opened_val = open_sequences(data, val_names, "validation", need_poses=True)
    pre_dev = dev if cfg.preprocess_on_device else torch.device("cpu")
    cache = dev if cfg.cache_on_device else torch.device("cpu")
    console = None
    if info.main:
        from rich.console import Console
        console = Console(stderr=True)
        out.mkdir(parents=True, exist_ok=True)
        cfg.save(out / "config.json")
        if init_record is not None:    # provenance: this run did not start from scratch
            (out / "init.json").write_text(json.dumps(init_record, indent=1) + "\n")
    train = _preprocess_all(opened_train, cfg, True, pre_dev, cache, console, "training", cdir)
    val = _preprocess_all(opened_val, cfg, False, pre_dev, cache, console, "validation",
                          cdir) if info.main else []
    pairs = FramePairs(train, cfg.frame_gaps, cfg.augmentation, cfg.seed)
    return Trainer(cfg, pairs, val, out, dev, info, checkpoint=ck, time_budget=time_budget,
                   start_time=start, clock=clock, model_factory=model_factory, console=console)


def train_main(config: str | Path | None, data: str | Path, train_seqs: list[str],
               val_seqs: list[str], out: str | Path, resume: bool = False, device: str = "auto",
               epochs: int | None = None, time_budget: float | None = None,
               overrides: dict | None = None, init: str | Path | None = None,
               preprocess_cache: str | Path | None = None) -> Path:
    """Train (or resume) a run in the folder ``out``; returns it.

    Args:
        config: a TrainConfig JSON file (``configs/default.json``, ``configs/lite.json``) or
            None (fresh run: the paper's defaults; resume: the checkpoint's config).
        data: the dataset root (KITTI layout ``data/sequences/NN`` or folders of scans).
        train_seqs, val_seqs: sequence names (a comma-separated string works too); the
            validation sequences need ground-truth poses, training never uses them.
        out: the run folder: ``config.json``, ``log.jsonl``, ``last.pt``, ``best.pt``.
        resume: continue from ``out/last.pt`` exactly where it stopped.
        device: "auto", "cpu", "cuda" or "cuda:N" (under torchrun: ``cuda:LOCAL_RANK``).
        epochs: overrides ``config.epochs`` (e.g. to extend a finished run).
        time_budget: seconds of wall clock after which last.pt is saved and training stops
            before the next step (leave a margin for validation at an epoch's end).
        overrides: config changes, e.g. ``{"batch_size": 4, "model.width": 0.5}``.
        init: weights to start a new run from (a checkpoint or the shipped
            ``weights/*.pt``; same model config), with a fresh optimiser and schedule; the
            run folder records it in ``init.json``. Not with ``resume``.
        preprocess_cache: a folder for the preprocessed frames
            (:func:`unpwc_svdlo.train.pairs.preprocessed_sequence`): a later run or chunk on
            the same data reads them instead of preprocessing again. Not part of the config
            (the results are the same either way).
    """
    trainer = build_trainer(config, data, train_seqs, val_seqs, out, resume=resume,
                            device=device, epochs=epochs, time_budget=time_budget,
                            overrides=overrides, init=init,
                            preprocess_cache=preprocess_cache)
    try:
        trainer.fit()
    finally:
        teardown_distributed(trainer.dist)
    return trainer.run_dir
