"""The training configuration: one dataclass, loaded from and saved as plain JSON.

Defaults are the paper's (its "Implementation Details"): Adam with betas (0.9, 0.99) and
weight decay 1e-5, learning rate 1e-3 halved every 20 epochs (StepLR, gamma 0.5), batches of
10 frame pairs. The number of epochs is not given in the paper; 60 is our choice.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.model.config import ModelConfig
from unpwc_svdlo.train.augment import Augmentation, check_frame_gaps

__all__ = ["TrainConfig", "apply_overrides"]

_NESTED = {"model": ModelConfig, "preprocess": PreprocessConfig}


@dataclass
class TrainConfig:
    """Everything a training run needs besides the data paths.

    ``batch_size`` is the global batch: under DDP each of W processes takes
    ``batch_size / W`` pairs a step (it must divide). ``amp`` turns on bf16 autocast on
    CUDA (ignored on CPU). ``loss_normal_k`` is the plane-fit neighbourhood of the loss
    clouds' normals. ``max_steps_per_epoch`` caps the steps of an epoch (None: all).
    ``cache_on_device`` keeps the preprocessed frames on the training device instead of
    in CPU memory; ``preprocess_on_device`` runs the preprocessing there (much faster on a
    GPU). ``val_batch_size`` None means ``batch_size``. ``frame_gaps``: the training pairs
    are (k, k+g) for every g in it; (1,) is the paper's consecutive frames, (1, 2) adds the
    pairs two frames apart (twice the motion). ``reverse_prob`` and ``yaw_max_deg`` (both 0,
    off, by default) turn on the label-free pair augmentation (:attr:`augmentation`, which
    :class:`~unpwc_svdlo.train.pairs.FramePairs` draws from): pairs given backwards with that
    probability, both clouds of a pair turned by one random yaw in +-yaw_max_deg degrees;
    ``scale_max`` (1, off, by default) scales both clouds of a pair by one random factor in
    [1/scale_max, scale_max], log-uniform, and the pair's translation with them;
    ``turn_max_deg`` (0, off, by default) adds one random yaw in +-turn_max_deg degrees to a
    pair's motion, split between its two clouds as on an arc, and ``tilt_max_deg`` (0, off)
    the same about the sensor's y axis, a change of pitch. The sensor-side augmentation
    (each 0, off, by default) changes the network's input clouds only: ``dropout_max``
    (points dropped at random, up to that fraction of a cloud), ``drop_lowest_extra_max``
    (the lowest points dropped, up to that fraction: a larger U-drop), ``range_noise_m``
    (noise along each ray, that standard deviation at 20 m, growing with range), and
    ``height_max_m`` raises all of a pair's clouds by up to that many metres either way (a
    mounting height). ``ema_decay`` (0, off, by
    default) keeps an exponential moving average of the weights, updated after every step
    with that decay; validation scores it and ``best.pt`` holds it. ``unchecked_kernels``
    (off by default) runs each training step's forward and loss under
    :func:`unpwc_svdlo.ops.unchecked`: the CUDA kernels skip their synchronising data checks
    (the CPU kernels check regardless). ``keep_epochs`` (off by default) also writes each
    epoch's evaluated network (the weight average with EMA on) as ``epoch_NNN.pt``, so that
    a run's epochs can be compared on other data than its validation set. docs/training.md
    describes every field.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.99)
    weight_decay: float = 1e-5
    lr_step: int = 20          # epochs between learning-rate halvings (StepLR step_size)
    lr_gamma: float = 0.5
    batch_size: int = 10
    epochs: int = 60
    seed: int = 0
    amp: bool = False
    loss_normal_k: int = 16
    log_interval: int = 10     # steps between log lines
    num_workers: int = 0
    max_steps_per_epoch: int | None = None
    val_batch_size: int | None = None
    preprocess_on_device: bool = True
    cache_on_device: bool = False
    find_unused_parameters: bool = False  # DDP: set for heads that leave parameters unused
    frame_gaps: tuple[int, ...] = (1,)
    reverse_prob: float = 0.0
    yaw_max_deg: float = 0.0
    scale_max: float = 1.0
    turn_max_deg: float = 0.0
    tilt_max_deg: float = 0.0
    dropout_max: float = 0.0
    drop_lowest_extra_max: float = 0.0
    range_noise_m: float = 0.0
    height_max_m: float = 0.0
    ema_decay: float = 0.0
    unchecked_kernels: bool = False
    keep_epochs: bool = False

    def __post_init__(self):
        if isinstance(self.model, dict):
            self.model = ModelConfig.from_dict(self.model)
        if isinstance(self.preprocess, dict):
            self.preprocess = _preprocess_from_dict(self.preprocess)
        self.betas = tuple(float(b) for b in self.betas)
        self.frame_gaps = check_frame_gaps(self.frame_gaps, "TrainConfig: frame_gaps")
        self.augmentation.checked("TrainConfig")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"TrainConfig: betas must be two numbers in [0, 1), got {self.betas}")
        if self.preprocess.num_points != self.model.num_points[0]:
            raise ValueError(f"TrainConfig: preprocess.num_points ({self.preprocess.num_points}) "
                             f"must equal model.num_points[0] ({self.model.num_points[0]}), the "
                             f"size of the network's input cloud")
        positive = ("lr", "batch_size", "epochs", "lr_step", "log_interval")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig: {name} must be positive, got "
                                 f"{getattr(self, name)}")
        for name in ("max_steps_per_epoch", "val_batch_size"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"TrainConfig: {name} must be positive or null, got {v}")
        if not 0 < self.lr_gamma <= 1:
            raise ValueError(f"TrainConfig: lr_gamma must be in (0, 1], got {self.lr_gamma}")
        if self.weight_decay < 0 or self.num_workers < 0:
            raise ValueError("TrainConfig: weight_decay and num_workers must be >= 0")
        if not (isinstance(self.ema_decay, (int, float)) and 0.0 <= self.ema_decay < 1.0):
            raise ValueError(f"TrainConfig: ema_decay must be a number in [0, 1) (0: no "
                             f"weight average), got {self.ema_decay!r}")
        for name in ("unchecked_kernels", "keep_epochs"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TrainConfig: {name} must be true or false, got "
                                 f"{getattr(self, name)!r}")
        if self.loss_normal_k < 3:
            raise ValueError(f"TrainConfig: loss_normal_k must be >= 3, got {self.loss_normal_k}")

    @property
    def augmentation(self) -> Augmentation:
        """The pair augmentation these settings describe (the fields of
        :class:`~unpwc_svdlo.train.augment.Augmentation`, by the same names), for
        :class:`~unpwc_svdlo.train.pairs.FramePairs`."""
        return Augmentation(**{f.name: getattr(self, f.name)
                               for f in dataclasses.fields(Augmentation)})

    # JSON -----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["model"] = self.model.to_dict()
        d["preprocess"] = dataclasses.asdict(self.preprocess)
        d["betas"] = list(self.betas)
        d["frame_gaps"] = list(self.frame_gaps)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """From a (possibly partial) dict; missing keys keep their defaults, unknown keys at
        any level raise ``ValueError`` naming them. Without ``preprocess.num_points`` the
        network's C0 (``model.num_points[0]``) is used."""
        if not isinstance(d, dict):
            raise TypeError(f"TrainConfig: expected a JSON object, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        for key, sub in _NESTED.items():
            if isinstance(d.get(key), dict):
                known = {f.name for f in dataclasses.fields(sub)}
                unknown += [f"{key}.{k}" for k in sorted(set(d[key]) - known)]
        if unknown:
            raise ValueError(f"TrainConfig: unknown keys {unknown}")
        d = dict(d)
        model = ModelConfig.from_dict(d.get("model", {}))
        d["model"] = model
        pre = dict(d.get("preprocess", {}))
        pre.setdefault("num_points", model.num_points[0])
        d["preprocess"] = _preprocess_from_dict(pre)
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"TrainConfig: no config file {path}")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"TrainConfig: {path} is not valid JSON ({err})") from None
        try:
            return cls.from_dict(d)
        except (ValueError, TypeError) as err:
            raise type(err)(f"{path}: {err}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    def replace(self, **changes) -> "TrainConfig":
        return apply_overrides(self, changes)


def _preprocess_from_dict(d: dict) -> PreprocessConfig:
    known = {f.name for f in dataclasses.fields(PreprocessConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"PreprocessConfig: unknown keys {unknown}")
    return PreprocessConfig(**d)


def apply_overrides(cfg: TrainConfig, overrides: dict | None) -> TrainConfig:
    """A new config with ``overrides`` applied: keys are field names, dotted paths into the
    nested sections (``"model.width"``, ``"preprocess.voxel_size"``) or nested dicts
    (``{"model": {"width": 0.5}}``). Unknown keys raise ``ValueError`` naming them."""
    d = cfg.to_dict()
    for key, value in (overrides or {}).items():
        parts = str(key).split(".")
        if len(parts) > 2:
            raise ValueError(f"TrainConfig: unknown key {key!r}")
        if len(parts) == 2:
            section, name = parts
            if section not in _NESTED:
                raise ValueError(f"TrainConfig: unknown keys [{key!r}]")
            d[section] = {**d[section], name: value}
        elif key in _NESTED and isinstance(value, dict):
            d[key] = {**d[key], **value}
        else:
            d[key] = value
    overrides = overrides or {}
    changed_c0 = "model.num_points" in overrides or \
        "num_points" in (overrides.get("model") or {})
    pinned = "preprocess.num_points" in overrides or \
        "num_points" in (overrides.get("preprocess") or {})
    if changed_c0 and not pinned:
        d["preprocess"].pop("num_points", None)   # follow the network's C0
    return TrainConfig.from_dict(d)
