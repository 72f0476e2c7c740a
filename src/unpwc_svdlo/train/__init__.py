"""Unsupervised training: the paper's point-to-plane loss, the configuration, frame-pair
datasets and the trainer (checkpoints, exact resume, DDP through ``torchrun``).

``train_main(...)`` is what ``unpwc-svdlo train`` and ``python -m unpwc_svdlo.train`` call;
``load_checkpoint_weights(path)`` gives ``(ModelConfig, state_dict)`` for inference. See
docs/training.md.
"""

from unpwc_svdlo.train.augment import Augmentation
from unpwc_svdlo.train.checkpoint import load_checkpoint, load_checkpoint_weights
from unpwc_svdlo.train.config import TrainConfig, apply_overrides
from unpwc_svdlo.train.entry import build_trainer, train_main
from unpwc_svdlo.train.loss import (LossResult, loss_normals, pad_clouds,
                                    point_to_plane_residuals, unsupervised_loss)
from unpwc_svdlo.train.pairs import FramePairs, PreprocessedSequence, collate_pairs
from unpwc_svdlo.train.trainer import Trainer

__all__ = ["Augmentation", "FramePairs", "LossResult", "PreprocessedSequence", "TrainConfig", "Trainer",
           "apply_overrides", "build_trainer", "collate_pairs", "load_checkpoint",
           "load_checkpoint_weights", "loss_normals", "pad_clouds", "point_to_plane_residuals",
           "train_main", "unsupervised_loss"]
