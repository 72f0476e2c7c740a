"""The training loop: Adam + StepLR, per-level losses, validation, checkpoints, resume, DDP.

One :class:`Trainer` per process. Batches come from a :class:`DistributedSampler` in every
case (one replica without DDP), so the order of an epoch is a function of (seed, epoch)
only; resuming mid-epoch replays that order and skips the batches already done. Only rank 0
logs, validates and writes files.
"""

from __future__ import annotations

import json
import math
import random
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import BatchSampler, DataLoader, DistributedSampler

from unpwc_svdlo.train.checkpoint import FORMAT, atomic_save, rng_state, set_rng_state
from unpwc_svdlo.train.config import TrainConfig
from unpwc_svdlo.train.distributed import DistInfo
from unpwc_svdlo.train.pairs import FramePairs, PreprocessedSequence, collate_pairs
from unpwc_svdlo.train.step import make_ema, make_optimizer, optimisation_step, to_device
from unpwc_svdlo.train.validate import validate

__all__ = ["Trainer", "default_model_factory", "seed_everything"]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def default_model_factory(cfg) -> torch.nn.Module:
    try:
        from unpwc_svdlo.model import UnPWCSVDLO
    except ImportError as err:
        raise ImportError(f"the network unpwc_svdlo.model.UnPWCSVDLO is not available ({err})"
                          ) from None
    return UnPWCSVDLO(cfg)


class Trainer:
    """Trains ``model_factory(cfg.model)`` on ``train_pairs``, validating on ``val_seqs``.

    Args:
        cfg: the resolved configuration (saved as ``run_dir/config.json``).
        train_pairs: the training pairs; val_seqs: preprocessed validation sequences (with
            poses); may be empty (no validation, no best.pt).
        run_dir: the run folder (checkpoints, ``log.jsonl``, ``config.json``).
        device, dist_info: this process's device and place in the process group.
        checkpoint: a loaded ``last.pt`` to resume from, or None.
        time_budget: seconds from ``start_time`` after which training saves last.pt and
            stops before the next step (None: no limit).
        clock: the time source of the budget (tests pass a fake one).
    """

    def __init__(self, cfg: TrainConfig, train_pairs: FramePairs,
                 val_seqs: list[PreprocessedSequence], run_dir: str | Path,
                 device: torch.device, dist_info: DistInfo | None = None,
                 checkpoint: dict | None = None, time_budget: float | None = None,
                 start_time: float | None = None, clock: Callable[[], float] = time.monotonic,
                 model_factory: Callable = default_model_factory, console=None):
        self.cfg, self.pairs, self.val_seqs = cfg, train_pairs, val_seqs
        self.run_dir, self.device = Path(run_dir), device
        self.dist = dist_info or DistInfo()
        self.clock, self.time_budget = clock, time_budget
        self.start_time = clock() if start_time is None else start_time
        if cfg.batch_size % self.dist.world:
            raise ValueError(f"batch_size {cfg.batch_size} (the global batch) must be a "
                             f"multiple of the number of processes ({self.dist.world})")
        self.local_batch = cfg.batch_size // self.dist.world
        if len(train_pairs) < cfg.batch_size:
            raise ValueError(f"{len(train_pairs)} training pairs are fewer than one batch "
                             f"(batch_size {cfg.batch_size})")
        if self.dist.main:
            from rich.console import Console
            self.console = console or Console(stderr=True)
        else:
            self.console = None
        seed_everything(cfg.seed)
        self.raw_model = model_factory(cfg.model).to(device)
        self.model = self.raw_model
        if self.dist.active:
            from torch.nn.parallel import DistributedDataParallel as DDP
            self.model = DDP(self.raw_model,
                             device_ids=[device.index] if device.type == "cuda" else None,
                             find_unused_parameters=cfg.find_unused_parameters)
        self.optimizer = make_optimizer(self.raw_model, cfg)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=cfg.lr_step,
                                                         gamma=cfg.lr_gamma)
        self.sampler = DistributedSampler(train_pairs, num_replicas=self.dist.world,
                                          rank=self.dist.rank, shuffle=True, seed=cfg.seed,
                                          drop_last=True)
        # the moving average of the weights (cfg.ema_decay > 0), else None
        self.ema = make_ema(self.raw_model, cfg.ema_decay)
        self.epoch, self.epoch_step, self.step = 0, 0, 0
        self.best_t_rel, self.metrics = math.inf, {}
        self.amp = cfg.amp and device.type == "cuda"
        if checkpoint is not None:
            self._restore(checkpoint)

    # state ----------------------------------------------------------------------------
    def _restore(self, ck: dict) -> None:
        self.raw_model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scheduler.load_state_dict(ck["scheduler"])
        self.epoch, self.epoch_step, self.step = ck["epoch"], ck["epoch_step"], ck["step"]
        self.best_t_rel, self.metrics = float(ck["best_t_rel"]), dict(ck.get("metrics", {}))
        if self.ema is not None:
            if "ema" not in ck:
                raise ValueError("the checkpoint has no weight average (ema) to resume, but the "
                                 f"run's config has ema_decay {self.cfg.ema_decay}")
            self.ema.load_state_dict(ck["ema"])
        set_rng_state(ck["rng"])
        self._apply_schedule_changes(ck)
        self._check_val_set(ck)

    _SCHEDULE = ("lr", "lr_step", "lr_gamma", "betas", "weight_decay")

    def _apply_schedule_changes(self, ck: dict) -> None:
        """Loading the optimiser's and scheduler's states restores the checkpoint's learning
        rate, betas, weight decay and StepLR step/gamma; a resume that asks for other values
        (``--set lr=...``) would otherwise be ignored in silence. The requested values are
        applied as if the run had used them from the start: the rate now is
        ``lr * lr_gamma ** (epochs_done // lr_step)``; Adam's moments are kept."""
        old = ck.get("config", {})
        changed = {k: [old.get(k), getattr(self.cfg, k)] for k in self._SCHEDULE
                   if k in old and _as_plain(old[k]) != _as_plain(getattr(self.cfg, k))}
        if not changed:
            return
        cfg, sched = self.cfg, self.scheduler
        lr_now = cfg.lr * cfg.lr_gamma ** (sched.last_epoch // cfg.lr_step)
        sched.step_size, sched.gamma = cfg.lr_step, cfg.lr_gamma
        sched.base_lrs = [cfg.lr] * len(self.optimizer.param_groups)
        for group in self.optimizer.param_groups:
            group.update(lr=lr_now, initial_lr=cfg.lr, betas=tuple(cfg.betas),
                         weight_decay=cfg.weight_decay)
        sched._last_lr = [lr_now] * len(self.optimizer.param_groups)
        self.log({"event": "schedule_changed", "epoch": self.epoch, "changed": changed,
                  "lr_now": lr_now},
                 "optimiser settings changed on resume ("
                 + ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items())
                 + f"): learning rate now {lr_now:g}")

    def _check_val_set(self, ck: dict) -> None:
        """A best score is only comparable on the validation set that gave it. When a resumed
        run validates on other sequences, best tracking starts again and the old best.pt is
        kept as ``best_before_e<epoch>.pt`` rather than overwritten."""
        if not (self.dist.main and self.val_seqs):
            return
        # Checkpoints without ``val_seqs`` name their set only in the metrics' sequences.
        old = sorted(ck.get("val_seqs", self.metrics.get("per_sequence", {})))
        new = self.val_names
        if not old or old == new:
            return
        best = self.run_dir / "best.pt"
        kept = self.run_dir / f"best_before_e{self.epoch}.pt" if best.exists() else None
        if kept is not None:
            best.replace(kept)
        self.log({"event": "val_set_changed", "epoch": self.epoch, "old": old, "new": new,
                  "old_best_t_rel": self.best_t_rel, "kept": kept and kept.name},
                 f"validation set changed on resume ({','.join(old)} -> {','.join(new)}): "
                 "best tracking starts again"
                 + (f"; the old best.pt is now {kept.name}" if kept else ""))
        self.best_t_rel = math.inf

    @property
    def val_names(self) -> list[str]:
        return sorted(s.name for s in self.val_seqs)

    @property
    def eval_model(self) -> torch.nn.Module:
        """The network that validation scores and best.pt holds: the weight average when
        ``cfg.ema_decay`` > 0, else the trained weights."""
        return self.raw_model if self.ema is None else self.ema.module

    def state(self, kind: str = "last") -> dict:
        """A checkpoint. ``best`` holds the evaluated network's weights (the average with
        EMA on); ``last`` holds the trained weights plus everything to resume, the average
        included."""
        model = self.raw_model if kind == "last" else self.eval_model
        out = {"format": FORMAT, "kind": kind, "config": self.cfg.to_dict(),
               "model": model.state_dict(), "epoch": self.epoch,
               "epoch_step": self.epoch_step, "step": self.step,
               "best_t_rel": float(self.best_t_rel), "metrics": self.metrics,
               "val_seqs": self.val_names}
        if kind == "last":
            out.update(optimizer=self.optimizer.state_dict(),
                       scheduler=self.scheduler.state_dict(), rng=rng_state())
            if self.ema is not None:
                out["ema"] = self.ema.state_dict()
        return out

    def save(self, kind: str = "last") -> None:
        """``last.pt``, ``best.pt``, or with kind "epoch" ``epoch_NNN.pt`` (NNN the epochs
        done; the same content as a best.pt)."""
        if self.dist.main:
            name = f"epoch_{self.epoch:03d}" if kind == "epoch" else kind
            atomic_save(self.state(kind), self.run_dir / f"{name}.pt")

    # logging --------------------------------------------------------------------------
    def log(self, record: dict, line: str | None = None) -> None:
        if not self.dist.main:
            return
        record = {"time": time.time(), **record}
        with open(self.run_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(record, default=_json_default) + "\n")
        if line:
            self.console.print(line, soft_wrap=True)   # one line each, also in log files

    def _out_of_time(self) -> bool:
        if self.time_budget is None:
            return False
        stop = self.clock() - self.start_time >= self.time_budget
        if self.dist.active:  # rank 0 decides, everyone follows
            flag = torch.tensor([float(stop)], device=self._comm_device())
            dist.broadcast(flag, 0)
            stop = bool(flag.item())
        return stop

    def _comm_device(self) -> torch.device:
        return self.device if dist.get_backend() == "nccl" else torch.device("cpu")

    # the loop -------------------------------------------------------------------------
    def _batches(self) -> list[list[int]]:
        self.sampler.set_epoch(self.epoch)
        if hasattr(self.pairs, "set_epoch"):   # the epoch's augmentation draws
            self.pairs.set_epoch(self.epoch)
        batches = list(BatchSampler(self.sampler, self.local_batch, drop_last=True))
        if self.cfg.max_steps_per_epoch is not None:
            batches = batches[:self.cfg.max_steps_per_epoch]
        return batches

    def _loader(self, batches: list[list[int]]) -> DataLoader:
        on_device = self.cfg.cache_on_device and self.device.type == "cuda"
        return DataLoader(self.pairs, batch_sampler=batches, collate_fn=collate_pairs,
                          num_workers=0 if on_device else self.cfg.num_workers,
                          pin_memory=self.device.type == "cuda" and not on_device)

    def train_step(self, batch: dict):
        """One optimiser step on a collated batch; returns the LossResult
        (:func:`unpwc_svdlo.train.step.optimisation_step`). With ``unchecked_kernels`` the
        forward's and the loss's CUDA kernels skip their synchronising data checks (the
        clouds come from the checked preprocessing, and the loss is checked for finiteness
        every log_interval steps); the backward stays checked."""
        return optimisation_step(self.model, self.optimizer, to_device(batch, self.device),
                                 self.amp, self.cfg.unchecked_kernels, self.ema,
                                 self.raw_model)

    def fit(self) -> str:
        """Train until ``cfg.epochs`` are done ("done") or the time budget runs out
        ("time_budget"); last.pt is up to date either way."""
        cfg = self.cfg
        self.log({"event": "start", "epoch": self.epoch, "epoch_step": self.epoch_step,
                  "step": self.step, "world_size": self.dist.world, "device": str(self.device),
                  "pairs": len(self.pairs), "global_batch": cfg.batch_size, "amp": self.amp},
                 f"[bold]training[/] {len(self.pairs)} pairs on {self.device} x"
                 f"{self.dist.world}, from epoch {self.epoch + 1} step {self.step}"
                 + (", bf16 autocast" if self.amp else "")
                 + (" (amp is CUDA only: off on the CPU)" if cfg.amp and not self.amp else ""))
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeRemainingColumn)
        progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                            console=self.console, disable=not self.dist.main)
        reason = "done"
        with progress:
            while self.epoch < cfg.epochs:
                reason = self._epoch(progress)
                if reason != "done":
                    break
        self.log({"event": "stop", "reason": reason, "epoch": self.epoch, "step": self.step},
                 f"stopped ({reason}) at epoch {self.epoch} step {self.step}; "
                 f"checkpoint {self.run_dir / 'last.pt'}")
        return reason

    def _epoch(self, progress) -> str:
        cfg = self.cfg
        batches = self._batches()
        task = progress.add_task(f"epoch {self.epoch + 1}/{cfg.epochs}", total=len(batches),
                                 completed=self.epoch_step, info="")
        loader = self._loader(batches[self.epoch_step:])
        sums, count, tick = None, 0, time.perf_counter()
        epoch_t0 = time.perf_counter()
        for batch in loader:
            if self._out_of_time():
                self.save("last")
                return "time_budget"
            loss = self.train_step(batch)
            self.step += 1
            self.epoch_step += 1
            vals = torch.stack([loss.total.detach()] +
                               [v.detach() for v in loss.per_level.values()])
            sums = vals if sums is None else sums + vals
            count += 1
            progress.advance(task)
            if self.step % cfg.log_interval == 0 or self.epoch_step == len(batches):
                now = time.perf_counter()
                self._log_train(sums / count, list(loss.per_level), count, now - tick, progress,
                                task)
                sums, count, tick = None, 0, now
        if self._out_of_time():   # e.g. the budget ran out on the last step of the epoch
            self.save("last")
            return "time_budget"
        progress.remove_task(task)
        self.scheduler.step()
        self.epoch += 1
        self.epoch_step = 0
        self._end_of_epoch(time.perf_counter() - epoch_t0)
        return "done"

    def _log_train(self, mean: torch.Tensor, levels: list[int], steps: int, seconds: float,
                   progress, task) -> None:
        if self.dist.active:
            mean = mean.to(self._comm_device())
            dist.all_reduce(mean)
            mean = mean / self.dist.world
        vals = mean.double().cpu().tolist()
        if not all(math.isfinite(v) for v in vals):
            raise FloatingPointError(f"the loss became non-finite at step {self.step} "
                                     f"(epoch {self.epoch + 1}): {vals}")
        lr = self.optimizer.param_groups[0]["lr"]
        rate = steps * self.cfg.batch_size / max(seconds, 1e-9)
        per = {str(lv): v for lv, v in zip(levels, vals[1:])}
        text = " ".join(f"L{lv} {v:.4f}" for lv, v in per.items())
        if self.dist.main:
            progress.update(task, info=f"loss {vals[0]:.4f} | {rate:.1f} pairs/s")
        self.log({"event": "train", "epoch": self.epoch + 1, "step": self.step,
                  "loss": vals[0], "levels": per, "lr": lr, "pairs_per_s": rate},
                 f"epoch {self.epoch + 1} step {self.step}: loss {vals[0]:.4f} ({text}) "
                 f"lr {lr:.2e} {rate:.1f} pairs/s")

    def _end_of_epoch(self, seconds: float) -> None:
        if self.dist.main:
            best = False
            if self.val_seqs:
                vb = self.cfg.val_batch_size or self.cfg.batch_size
                self.metrics = validate(self.eval_model, self.val_seqs, vb, self.device)
                t_rel = self.metrics["t_rel"]
                best = math.isfinite(t_rel) and t_rel < self.best_t_rel
                if best:
                    self.best_t_rel = t_rel
                per = ", ".join(f"{k} {m['t_rel']:.2f}%" for k, m in
                                self.metrics["per_sequence"].items())
                self.log({"event": "val", "epoch": self.epoch, "step": self.step,
                          "best": best, "ema": self.ema is not None, **self.metrics},
                         f"validation{' (ema)' if self.ema is not None else ''} after "
                         f"epoch {self.epoch}: t_rel {t_rel:.3f}% r_rel "
                         f"{self.metrics['r_rel']:.3f} deg/100m ({per})"
                         + (" [green]best[/]" if best else ""))
            self.log({"event": "epoch", "epoch": self.epoch, "step": self.step,
                      "seconds": seconds, "lr": self.optimizer.param_groups[0]["lr"]})
            if best:   # best first: a crash in between leaves last.pt one epoch behind
                self.save("best")
            if self.cfg.keep_epochs:
                self.save("epoch")
            self.save("last")
        if self.dist.active:
            dist.barrier()


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    return str(o)


def _as_plain(value):
    """Config values compared across a checkpoint (JSON lists) and a live config (tuples)."""
    return list(value) if isinstance(value, (list, tuple)) else value
