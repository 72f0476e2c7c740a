"""Checkpoint helpers: atomic writes, RNG round trips, weights-only loading."""

import random

import numpy as np
import pytest
import torch

from unpwc_svdlo.model import ModelConfig
from unpwc_svdlo.train.checkpoint import (FORMAT, atomic_save, load_checkpoint,
                                          load_checkpoint_weights, model_config_diff,
                                          rng_state, set_rng_state)


def draw():
    return (torch.rand(3).tolist(), np.random.rand(3).tolist(), np.random.randn(),
            [random.random() for _ in range(3)], random.gauss(0, 1))


def test_rng_state_round_trips_through_a_weights_only_file(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.randn()          # leave a cached gaussian in numpy's state
    random.gauss(0, 1)         # and in python's
    atomic_save({"rng": rng_state()}, tmp_path / "r.pt")
    first = draw()
    set_rng_state(torch.load(tmp_path / "r.pt", weights_only=True)["rng"])
    assert draw() == first


def test_atomic_save_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "last.pt"
    atomic_save({"a": torch.ones(2)}, path)
    with pytest.raises(Exception):
        atomic_save({"a": lambda: None}, path)      # cannot be pickled
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_load_checkpoint_checks_what_it_reads(tmp_path):
    cfg = ModelConfig.lite()
    good = {"format": FORMAT, "config": {"model": cfg.to_dict()}, "model": {"w": torch.ones(1)}}
    atomic_save(good, tmp_path / "good.pt")
    mcfg, state = load_checkpoint_weights(tmp_path / "good.pt")
    assert mcfg == cfg and torch.equal(state["w"], torch.ones(1))
    atomic_save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an unpwc_svdlo checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    atomic_save({**good, "format": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="format 99"):
        load_checkpoint(tmp_path / "future.pt")
    assert model_config_diff(cfg, ModelConfig.lite(width=0.5)) == ["width: 0.25 vs 0.5"]
