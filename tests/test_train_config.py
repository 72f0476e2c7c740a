"""TrainConfig: the paper's defaults, JSON round trips, overrides and clear errors."""

import json
from pathlib import Path

import pytest

from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.model import ModelConfig
from unpwc_svdlo.train import TrainConfig, apply_overrides

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_are_the_papers():
    cfg = TrainConfig()
    assert cfg.betas == (0.9, 0.99) and cfg.weight_decay == 1e-5 and cfg.lr == 1e-3
    assert cfg.lr_step == 20 and cfg.lr_gamma == 0.5 and cfg.batch_size == 10
    assert cfg.amp is False and cfg.frame_gaps == (1,)
    assert cfg.model == ModelConfig() and cfg.preprocess == PreprocessConfig()
    assert cfg.preprocess.num_points == cfg.model.num_points[0] == 8192


def test_shipped_configs_load():
    assert TrainConfig.load(CONFIGS / "default.json") == TrainConfig()
    lite = TrainConfig.load(CONFIGS / "lite.json")
    assert lite.model == ModelConfig.lite()
    assert lite.preprocess.num_points == ModelConfig.lite().num_points[0]


def test_json_round_trip(tmp_path):
    cfg = TrainConfig(model=ModelConfig.lite(head="multi_svd"),
                      preprocess=PreprocessConfig(num_points=4096, voxel_size=0.4),
                      batch_size=4, amp=True, max_steps_per_epoch=7, betas=(0.8, 0.9),
                      frame_gaps=[1, 2])
    cfg.save(tmp_path / "c.json")
    back = TrainConfig.load(tmp_path / "c.json")
    assert back == cfg and isinstance(back.betas, tuple) and back.frame_gaps == (1, 2)
    assert json.loads((tmp_path / "c.json").read_text())["model"]["head"] == "multi_svd"


def test_partial_config_keeps_defaults_and_follows_the_network_size(tmp_path):
    (tmp_path / "p.json").write_text(json.dumps({"model": {"num_points": [512, 128, 64, 32],
                                                           "context_points": 16},
                                                 "epochs": 3}))
    cfg = TrainConfig.load(tmp_path / "p.json")
    assert cfg.epochs == 3 and cfg.preprocess.num_points == 512 and cfg.lr == 1e-3


def test_unknown_keys_are_named(tmp_path):
    for bad, names in [({"learning_rate": 1.0}, "learning_rate"),
                       ({"model": {"widht": 1.0}}, "model.widht"),
                       ({"preprocess": {"voxel": 0.1}, "foo": 1}, "preprocess.voxel")]:
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="unknown keys") as err:
            TrainConfig.load(tmp_path / "bad.json")
        assert names in str(err.value) and "bad.json" in str(err.value)


def test_bad_files_and_values(tmp_path):
    with pytest.raises(FileNotFoundError, match="no config file"):
        TrainConfig.load(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        TrainConfig.load(tmp_path / "x.json")
    with pytest.raises(ValueError, match="preprocess.num_points"):
        TrainConfig(preprocess=PreprocessConfig(num_points=100))
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="betas"):
        TrainConfig(betas=(0.9,))
    for gaps in ([], [0, 1], [1, 1], 2, [1.5], [True]):
        with pytest.raises(ValueError, match="frame_gaps"):
            TrainConfig(frame_gaps=gaps)
    for kw in ({"reverse_prob": 2.0}, {"yaw_max_deg": -5.0}, {"reverse_prob": None},
               {"ema_decay": 1.0}, {"ema_decay": -0.1}, {"ema_decay": "0.9"},
               {"scale_max": 0.5}, {"scale_max": 3.0}, {"turn_max_deg": 20.0},
               {"tilt_max_deg": -1.0}, {"tilt_max_deg": 11.0}, {"unchecked_kernels": 1},
               {"unchecked_kernels": "true"}, {"keep_epochs": 1}, {"keep_epochs": "yes"},
               {"dropout_max": 0.95}, {"dropout_max": -0.1}, {"drop_lowest_extra_max": 0.6},
               {"range_noise_m": 0.3}, {"range_noise_m": "0.01"}, {"height_max_m": -0.2},
               {"height_max_m": 1.5}):
        with pytest.raises(ValueError, match=f"TrainConfig: {next(iter(kw))} must be"):
            TrainConfig(**kw)


def test_configs_without_frame_gaps_keep_consecutive_pairs(tmp_path):
    d = TrainConfig().to_dict()
    del d["frame_gaps"]            # a run saved before the option existed
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").frame_gaps == (1,)
    del d["reverse_prob"], d["yaw_max_deg"]          # nor the augmentation: off
    (tmp_path / "old.json").write_text(json.dumps(d))
    old = TrainConfig.load(tmp_path / "old.json")
    assert (old.reverse_prob, old.yaw_max_deg) == (0.0, 0.0)
    del d["scale_max"]                               # nor the scaling: off
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").scale_max == 1.0
    del d["turn_max_deg"]                            # nor the turn
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").turn_max_deg == 0.0
    del d["tilt_max_deg"]                            # nor the tilt
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").tilt_max_deg == 0.0
    del d["dropout_max"], d["drop_lowest_extra_max"], d["range_noise_m"], d["height_max_m"]
    (tmp_path / "old.json").write_text(json.dumps(d))   # nor the sensor-side parts: off
    old = TrainConfig.load(tmp_path / "old.json")
    assert not old.augmentation.thins and old.height_max_m == 0.0
    del d["keep_epochs"]                             # nor the epoch files: none
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").keep_epochs is False
    del d["unchecked_kernels"]                       # nor the unchecked step: checked
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").unchecked_kernels is False
    del d["ema_decay"]                               # nor the weight average
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").ema_decay == 0.0
    del d["preprocess"]["loss_remove_ground"]        # nor the loss clouds' ground: removed
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrainConfig.load(tmp_path / "old.json").preprocess.loss_remove_ground is True
    kept = apply_overrides(TrainConfig(), {"preprocess.loss_remove_ground": False})
    assert kept.preprocess.loss_remove_ground is False
    assert apply_overrides(TrainConfig(), {"frame_gaps": [1, 3]}).frame_gaps == (1, 3)


def test_overrides():
    cfg = apply_overrides(TrainConfig(), {"batch_size": 4, "model.width": 0.5,
                                          "preprocess": {"voxel_size": 0.5}})
    assert cfg.batch_size == 4 and cfg.model.width == 0.5 and cfg.preprocess.voxel_size == 0.5
    small = apply_overrides(TrainConfig(), {"model.num_points": [256, 64, 32, 16],
                                            "model.context_points": 8})
    assert small.preprocess.num_points == 256
    with pytest.raises(ValueError, match="unknown keys"):
        apply_overrides(TrainConfig(), {"model.nope": 1})
    with pytest.raises(ValueError, match="unknown keys"):
        apply_overrides(TrainConfig(), {"optimizer.lr": 1})


@pytest.mark.parametrize("name", ["default", "lite"])
def test_shipped_weights_config_matches_its_json(name):
    """Each shipped checkpoint's model config is the one its weights ran with, and the
    config file shipped beside it says the same (the neighbourhood sizes each was trained
    with: default.pt the paper's 9 predictor neighbours, lite 16)."""
    import torch

    from unpwc_svdlo.odometry import WEIGHTS_DIR
    ck = torch.load(WEIGHTS_DIR / f"{name}.pt", weights_only=True, map_location="cpu")
    shipped = json.loads((WEIGHTS_DIR / f"{name}_config.json").read_text())["model"]
    assert ck["config"]["model"] == shipped
    assert shipped["predictor_k"] == {"default": 9, "lite": 16}[name]
