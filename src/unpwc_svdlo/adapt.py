"""Unsupervised adaptation: fine-tuning an :class:`~unpwc_svdlo.Odometry`'s network on the
user's own unlabeled frames, and writing it as a checkpoint.

The paper's loss needs no ground truth, so the network can be fine-tuned on the very
sequence (or sensor) it is to run on. :func:`adapt` preprocesses the frames as training does
(the network's clouds as :meth:`Odometry.run` makes them, the loss clouds by
:func:`unpwc_svdlo.train.pairs.loss_cloud`), forms the consecutive pairs
(:class:`~unpwc_svdlo.train.pairs.FramePairs`, with the recipe's augmentation), holds every
:data:`HOLD_EVERY`-th pair back and takes optimiser steps
(:func:`unpwc_svdlo.train.step.optimisation_step`) with the settings of the recipe the
weights were trained with, at a constant learning rate and without its weight average. The
loss on the held-back pairs, before training and after every epoch, picks the weights kept:
when it rose, the best earlier state (or the weights as they were) is put back, and the
summary says so. With ``check="hybrid"`` the state kept must also bring the network alone
closer to the hybrid mode's trajectory over the same frames (a label-free reference: ICP
against a local map) than the weights as they were, or they are put back.

The recipe: a run's checkpoint carries its whole training configuration; shipped weights
have it beside them (``weights/<name>_config.json``); otherwise the paper's defaults
(:class:`~unpwc_svdlo.train.config.TrainConfig`). The network's own preprocessing settings
are the Odometry's.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo.data.base import Sequence, UnreadableScan
from unpwc_svdlo.data.preprocess import preprocess
from unpwc_svdlo.frames import BadFrame, as_tensor, finite_points
from unpwc_svdlo.loading import WEIGHTS_DIR
from unpwc_svdlo.train.checkpoint import FORMAT, atomic_save
from unpwc_svdlo.train.config import TrainConfig
from unpwc_svdlo.train.pairs import FramePairs, PreprocessedSequence, collate_pairs, loss_cloud
from unpwc_svdlo.train.step import batch_loss, make_optimizer, optimisation_step, to_device

__all__ = ["AdaptSummary", "CHECKS", "DEFAULT_EPOCHS", "HOLD_EVERY", "MIN_FRAMES", "adapt",
           "refuse_shipped", "save_checkpoint", "training_config"]

MIN_FRAMES = 6          # the fewest frames adapt takes: 5 pairs, one of them held back
HOLD_EVERY = 10         # every 10th pair (at least one) is held back, never trained on
DEFAULT_EPOCHS = 5      # steps=None: this many passes over the pairs trained on
CHECKS = (None, "hybrid")   # adapt(check=...): none, or against the hybrid mode's trajectory
# The steps' losses are read back from the device this many at a time (and at every epoch's
# end): each read makes the host wait for the device, so reading every step's would stop it
# from queueing the next step while the GPU runs this one. A non-finite loss then ends the
# training up to this many steps later; the state kept is the best evaluated one either way.
LOSS_READ_EVERY = 10
# The network side of PreprocessConfig: taken from the Odometry, so that adaptation trains on
# the clouds inference makes; the loss side comes from the recipe.
_NETWORK_FIELDS = ("drop_lowest", "voxel_size", "num_points", "normal_k")


@dataclass
class AdaptSummary:
    """What :func:`adapt` did. Losses are the mean point-to-plane loss (m, summed over the
    levels) of the held-back pairs: before training, of the weights kept, and of the last
    state trained. ``kept``: ``"last"`` (the last state trained), ``"earlier"`` (an earlier
    state, at ``kept_step``, because the loss rose after it) or ``"initial"`` (the weights
    as they were: training never lowered the loss). ``stopped``: ``"steps"``,
    ``"time_budget"`` or ``"non-finite loss"``. ``history``: one record per evaluation."""

    steps: int
    epochs: float
    batch_size: int
    lr: float
    frames: int
    train_pairs: int
    held_pairs: int
    loss_before: float
    loss_after: float
    loss_last: float
    kept: str
    kept_step: int
    stopped: str
    seconds: float
    preprocess_seconds: float
    recipe: str
    skipped_frames: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    check: dict | None = None

    @property
    def message(self) -> str:
        """One line: the steps, the held-back loss before and after, what was kept."""
        kept = {"last": "the last state kept",
                "earlier": f"the held-back loss rose after step {self.kept_step}: that "
                           f"state kept",
                "initial": "the held-back loss never fell: the weights are as they were"
                if self.steps else "no step taken: the weights are as they were"}
        said = kept[self.kept]
        c = self.check
        if c is not None:
            moved = f"the network alone {c['before']:.2f} -> {c['after']:.2f} % t_rel from " \
                    f"the hybrid mode's trajectory"
            said = (f"{said}; check: {moved}" if c["passed"] else
                    f"check: {moved}, not closer: the weights are as they were")
        return (f"{self.steps} steps in {self.seconds:.1f} s ({self.stopped}); held-back "
                f"loss {self.loss_before:.4f} -> {self.loss_after:.4f}; {said}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["skipped_frames"] = {str(k): v for k, v in self.skipped_frames.items()}
        d["message"] = self.message
        return d


def training_config(odo) -> tuple[TrainConfig, str]:
    """``(TrainConfig, where it came from)``: the recipe of ``odo``'s weights (their
    checkpoint's whole training configuration, else ``<stem>_config.json`` beside them,
    else the paper's defaults), with ``odo``'s network and its network-side preprocessing."""
    cfg, source = None, "the paper's defaults (no recipe with the weights)"
    path = getattr(odo, "weights_source", None)
    if path is not None:
        saved = torch.load(path, map_location="cpu", weights_only=True)["config"]
        side = path.with_name(f"{path.stem}_config.json")
        try:
            if set(saved) - {"model"}:
                cfg, source = TrainConfig.from_dict(saved), f"{path} (its training config)"
            elif side.is_file():
                cfg, source = TrainConfig.load(side), str(side)
        except (TypeError, ValueError) as err:
            warnings.warn(f"Odometry.adapt: the training recipe of {path} cannot be used "
                          f"({err}); adapting with the paper's defaults", stacklevel=3)
    if cfg is None:
        cfg = TrainConfig(model=odo.config, preprocess=odo.preprocess_config)
    pre = dataclasses.replace(cfg.preprocess, **{f: getattr(odo.preprocess_config, f)
                                                 for f in _NETWORK_FIELDS})
    return dataclasses.replace(cfg, model=odo.config, preprocess=pre), source


def _option(value, name: str, integer: bool, zero: bool = False):
    """``value`` (None, or a positive int / a positive finite number, 0 allowed with
    ``zero``), else ValueError naming ``name``."""
    if value is None:
        return None
    kinds = int if integer else (int, float)
    ok = (not isinstance(value, bool) and isinstance(value, kinds) and math.isfinite(value)
          and (value >= 0 if zero else value > 0))
    if not ok:
        what = "a positive int" if integer else "a number >= 0" if zero else "a positive number"
        raise ValueError(f"Odometry.adapt: {name} must be {what} or None, got {value!r}")
    return value


def _too_short(what: str) -> ValueError:
    return ValueError(f"Odometry.adapt: {what}; adaptation needs at least {MIN_FRAMES} "
                      f"consecutive usable frames ({MIN_FRAMES - 1} pairs)")


def _frames(odo, frames, cfg: TrainConfig, progress: bool):
    """The usable frames preprocessed on ``odo``'s device as runs of consecutive frames
    (:class:`PreprocessedSequence` s: a bad frame, left out with a warning or raised as
    ``odo.bad_frames`` says, ends a run), the number of frames given and the skipped ones
    ``{index: why}``."""
    source = frames.scans(unreadable="mark") if isinstance(frames, Sequence) else frames
    runs, run, skipped, count = [], [], {}, 0
    bar = _bar(progress, len(frames) if hasattr(frames, "__len__") else None,
               "adapt: preprocessing", "frame")

    def close():
        if len(run) >= 2:
            state = {"points": torch.stack([f[1] for f in run]),
                     "normals": torch.stack([f[2] for f in run]),
                     "loss_points": [f[3] for f in run], "loss_normals": [f[4] for f in run]}
            runs.append(PreprocessedSequence.from_state(
                f"frames {run[0][0]}-{run[-1][0]}", state, None, odo.device))
        run.clear()

    try:
        for i, scan in enumerate(source):
            count = i + 1
            try:
                if isinstance(scan, UnreadableScan):
                    if odo.bad_frames == "raise":
                        raise scan.error
                    raise BadFrame(scan.reason)
                tensor, _ = as_tensor(scan)
                with torch.no_grad():
                    pts = finite_points(tensor, odo.device, odo.min_points)
                    try:
                        p, nrm = preprocess(pts, odo.preprocess_config)
                        q, qn = loss_cloud(pts, cfg.preprocess, cfg.loss_normal_k)
                    except ValueError as err:
                        raise BadFrame(str(err)) from None
            except BadFrame as bad:
                if odo.bad_frames == "raise":
                    raise ValueError(f"Odometry.adapt: frame {i}: {bad}") from None
                warnings.warn(f"Odometry.adapt: frame {i} left out ({bad})", stacklevel=3)
                skipped[i] = str(bad)
                close()
            else:
                run.append((i, p, nrm, q, qn))
            if bar is not None:
                bar.update(1)
        close()
    finally:
        if bar is not None:
            bar.close()
    return runs, count, skipped


def _bar(progress: bool, total, desc: str, unit: str):
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit=unit, desc=desc)


def _snapshot(model: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _trajectory(odo, frames, refine: str | None, progress: bool) -> np.ndarray:
    """Poses of ``odo``'s network as it is now over ``frames``: alone (``refine=None``)
    or in the hybrid mode, with ``odo``'s other settings (its RefineConfig, if it has one):
    an Odometry of ``odo``'s own class sharing its network."""
    cfg = odo.local_map.cfg if refine and odo.local_map is not None else None
    other = type(odo)(odo.config, model=odo.model, device=odo.device, refine=refine,
                     preprocess=odo.preprocess_config, bad_frames="skip",
                     degeneracy_threshold=odo.degeneracy_threshold, min_points=odo.min_points,
                     refine_config=cfg, batch_size=odo.batch_size, passes=odo.passes,
                     deskew=odo.deskew, precision=getattr(odo, "precision", "float32"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # bad frames were reported by the preprocessing
        traj = other.run(frames, progress=progress)
    return np.asarray(traj.poses, dtype=np.float64)


def _distance(ref: np.ndarray, poses: np.ndarray) -> float:
    from unpwc_svdlo.eval import kitti_metrics
    return float(kitti_metrics(ref, poses)["t_rel"])


def adapt(odo, frames, *, steps: int | None = None, time_budget: float | None = None,
          lr: float | None = None, progress: bool = True, check: str | None = None
          ) -> AdaptSummary:
    """Fine-tune ``odo.model`` in place on consecutive pairs of ``frames`` (see
    :meth:`unpwc_svdlo.Odometry.adapt`). ValueError, in one line, for fewer than
    :data:`MIN_FRAMES` usable frames in a row, a bad option, or a network whose output has
    no per-level poses to train. An exception during training (Ctrl-C too) puts the weights
    back as they were before it leaves."""
    t0 = time.perf_counter()
    steps = _option(steps, "steps", integer=True)
    time_budget = _option(time_budget, "time_budget", integer=False, zero=True)
    lr = _option(lr, "lr", integer=False)
    if check not in CHECKS:
        raise ValueError(f"Odometry.adapt: check must be None or 'hybrid', got {check!r}")
    if check and iter(frames) is frames:
        raise ValueError("Odometry.adapt: check='hybrid' runs over the frames again after "
                         "training; pass a Sequence or a list, not a one-pass iterator")
    if hasattr(frames, "__len__") and len(frames) < MIN_FRAMES:
        k = len(frames)
        raise _too_short(f"{k} frame{'s' if k != 1 else ''} given" if k else "no frames given")
    cfg, recipe = training_config(odo)
    runs, count, skipped = _frames(odo, frames, cfg, progress)
    pairs_total = sum(len(r) - 1 for r in runs)
    if pairs_total < MIN_FRAMES - 1:
        got = f"{count} frame{'s' if count != 1 else ''} given" if count else "no frames given"
        if skipped:
            got += f", {len(skipped)} of them unusable"
        if count:
            got += f" ({pairs_total} pair{'s' if pairs_total != 1 else ''} of consecutive " \
                   f"usable frames)"
        raise _too_short(got)
    prep_s = time.perf_counter() - t0

    held_set = FramePairs(runs)                   # the pairs (k, k+1), not augmented
    held_idx = list(range(HOLD_EVERY // 2, len(held_set), HOLD_EVERY)) or [len(held_set) // 2]
    hold = {held_set.index[i] for i in held_idx}
    train_set = FramePairs(runs, cfg.frame_gaps, cfg.augmentation, cfg.seed)
    train_idx = np.array([i for i, key in enumerate(train_set.index) if key not in hold])
    batch = min(cfg.batch_size, len(train_idx))
    per_epoch = len(train_idx) // batch
    if steps is None and time_budget is None:
        steps = DEFAULT_EPOCHS * per_epoch

    model, dev = odo.model, odo.device
    if check:
        tc = time.perf_counter()
        reference = _trajectory(odo, frames, "p2pl", progress)
        check_before = _distance(reference, _trajectory(odo, frames, None, progress))
        check_s = time.perf_counter() - tc
    amp = cfg.amp and dev.type == "cuda"
    rate = cfg.lr if lr is None else float(lr)
    _check_levels(model, held_set, dev)
    initial = _snapshot(model)
    # No weight average, whatever the recipe's ema_decay: over the few hundred steps of an
    # adaptation an average with the recipes' decays stays near the weights of the first
    # step, and the held-back loss already picks the state kept.
    optimizer = make_optimizer(model, cfg, rate)

    def held_loss() -> float:
        """The mean loss of the held-back pairs; NaN for a network whose output is not
        finite (such a state is never kept)."""
        model.eval()
        total = 0.0
        with torch.no_grad():
            for a in range(0, len(held_idx), batch):
                items = [held_set[i] for i in held_idx[a:a + batch]]
                try:
                    out = batch_loss(model, to_device(collate_pairs(items), dev), amp,
                                     cfg.unchecked_kernels)
                except ValueError as err:
                    if not _non_finite(err):
                        raise
                    return math.nan
                total += float(out.total) * len(items)
        return total / len(held_idx)

    step, stopped, sums, history, bar = 0, "steps", [], [], None
    pending = []      # the latest steps' losses, on the device, not yet read

    def read_losses() -> bool:
        """The pending losses into ``sums`` (one wait for the device); False if one of them
        is not finite."""
        values = torch.stack(pending).tolist() if pending else []
        pending.clear()
        for value in values:
            if not math.isfinite(value):
                return False
            sums.append(value)
        return True

    def evaluate() -> float:
        loss = held_loss()
        history.append({"step": step, "held_loss": loss,
                        "train_loss": float(np.mean(sums)) if sums else None,
                        "seconds": round(time.perf_counter() - t0, 3)})
        sums.clear()
        if bar is not None:
            bar.set_postfix_str(f"held-back loss {loss:.4f}")
        return loss

    try:
        before = evaluate()
        best, last = (before, 0, initial), before
        bar = _bar(progress, steps, "adapt: training", "step")
        epoch = 0
        while stopped == "steps" and (steps is None or step < steps):
            train_set.set_epoch(epoch)
            order = train_idx[np.random.default_rng([cfg.seed, epoch]).permutation(
                len(train_idx))]
            for b in range(per_epoch):
                if time_budget is not None and time.perf_counter() - t0 >= time_budget:
                    stopped = "time_budget"
                    break
                model.train()
                items = [train_set[int(i)] for i in order[b * batch:(b + 1) * batch]]
                finite = True
                try:
                    loss = optimisation_step(model, optimizer,
                                             to_device(collate_pairs(items), dev), amp,
                                             cfg.unchecked_kernels)
                    pending.append(loss.total.detach())
                except ValueError as err:
                    if not _non_finite(err):
                        raise
                    finite = False
                step += 1
                if not finite or len(pending) >= LOSS_READ_EVERY or step == steps or \
                        step % per_epoch == 0:
                    finite = read_losses() and finite
                if not finite:
                    stopped = "non-finite loss"
                    break
                if bar is not None:
                    bar.update(1)
                if step == steps:
                    break
                if step % per_epoch == 0:            # after every epoch
                    last = evaluate()
                    if last < best[0]:
                        best = (last, step, _snapshot(model))
            epoch += 1
        if not read_losses():                        # a time budget's last steps
            stopped = "non-finite loss"
        if stopped == "non-finite loss":
            last = math.nan
        elif step > history[-1]["step"]:
            last = evaluate()
            if last < best[0]:
                best = (last, step, _snapshot(model))
        loss_kept, kept_step, state = best
        model.load_state_dict(state)
        if bar is not None:
            bar.close()
            bar = None
        verdict = None
        if check:
            tc = time.perf_counter()
            after = check_before if kept_step == 0 else \
                _distance(reference, _trajectory(odo, frames, None, progress))
            passed = kept_step == 0 or after < check_before
            if not passed:
                model.load_state_dict(initial)
                loss_kept, kept_step = before, 0
            verdict = {"reference": "the hybrid mode (refine='p2pl') with the weights as they "
                       "were", "metric": "t_rel", "before": round(check_before, 4),
                       "after": round(after, 4), "passed": bool(passed),
                       "seconds": round(check_s + time.perf_counter() - tc, 3)}
    except BaseException:
        model.load_state_dict(initial)
        raise
    finally:
        model.eval()
        if bar is not None:
            bar.close()
    kept = "initial" if kept_step == 0 else "last" if kept_step == step else "earlier"
    summary = AdaptSummary(
        steps=step, epochs=round(step * batch / len(train_idx), 3), batch_size=batch, lr=rate,
        frames=count, train_pairs=len(train_idx), held_pairs=len(held_idx),
        loss_before=before, loss_after=loss_kept, loss_last=last, kept=kept,
        kept_step=kept_step, stopped=stopped, seconds=round(time.perf_counter() - t0, 3),
        preprocess_seconds=round(prep_s, 3), recipe=recipe,
        skipped_frames=skipped, history=history, check=verdict)
    odo.adapted = summary
    return summary


def _non_finite(err: ValueError) -> bool:
    """Whether a kernel's input check refused non-finite coordinates: the network's poses
    went non-finite (checked kernels raise where unchecked ones give a NaN loss)."""
    return "non-finite" in str(err)


def _check_levels(model: torch.nn.Module, pairs: FramePairs, dev: torch.device) -> None:
    """ValueError unless the network returns the per-level poses the loss trains (one
    pair's forward)."""
    item = collate_pairs([pairs[0]])
    with torch.no_grad():
        out = model(*(item[k].to(dev) for k in ("src_points", "src_normals", "tgt_points",
                                                "tgt_normals")))
    if not all(hasattr(out, a) for a in ("rotations", "translations", "levels")):
        raise ValueError("Odometry.adapt: the network's output has no per-level poses "
                         "(rotations, translations, levels) for the loss to train")


def refuse_shipped(path, what: str) -> Path:
    """``path`` resolved (symbolic links followed), or ValueError naming ``what`` when it
    lies in the shipped weights folder, which is never written."""
    shipped = Path(WEIGHTS_DIR).resolve()
    target = Path(path).resolve()
    if target == shipped or shipped in target.parents:
        raise ValueError(f"{what}: {path} is in the shipped weights folder {shipped}, which "
                         f"is never written; save the adapted weights elsewhere")
    return target


def save_checkpoint(odo, path) -> Path:
    """Write ``odo``'s network to ``path`` atomically: ``{"format", "kind": "adapted",
    "config": the training recipe (TrainConfig.to_dict(), the network's included), "model":
    state dict, "meta": where the weights came from and what adapt did}``, readable with
    ``weights_only=True`` by :func:`unpwc_svdlo.loading.load_weights`. Refuses a path inside
    the shipped weights folder (ValueError)."""
    path = Path(path)
    target = refuse_shipped(path, "Odometry.save")
    if target.is_dir():
        raise ValueError(f"Odometry.save: {path} is a folder; give a file name such as "
                         f"{path / 'adapted.pt'}")
    cfg, recipe = training_config(odo)
    summary = getattr(odo, "adapted", None)
    meta = {"kind": "adapted", "base_weights": str(odo.weights_source or ""),
            "recipe": recipe, "adapt": summary.to_dict() if summary is not None else None}
    ckpt = {"format": FORMAT, "kind": "adapted", "config": cfg.to_dict(),
            "model": {k: v.detach().cpu() for k, v in odo.model.state_dict().items()},
            "meta": meta}
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(ckpt, target)
    return path
