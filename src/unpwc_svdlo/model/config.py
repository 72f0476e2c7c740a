"""The network's configuration: one dataclass, saved with every run as plain JSON."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

# The paper's ablation heads (its Table "ablation"), behind one switch.
HEADS = ("mlp", "svd_po2po", "svd_po2pl", "multi_svd", "multi_svd_refine")


@dataclass
class ModelConfig:
    """Sizes of the PointPWC-like backbone and the pose head.

    ``num_points`` are the level sizes C0..C3 (the paper: 8192, 2048, 512, 256); level 0 is
    the preprocessed cloud itself. ``width`` scales every channel count (1.0: PointPWC's
    widths, about 7.7 M parameters; the 'lite' configuration uses less). ``head`` picks
    the pose head: ``multi_svd_refine`` (the paper's method, the default), ``multi_svd``
    (a pose per level, no refinement), ``svd_po2pl`` (the point-to-plane solve at level 0
    only), ``svd_po2po`` (Kabsch on level-0 flow correspondences), ``mlp`` (level-0 flow
    through a shared MLP, max-pool and fully connected layers to r, t).
    """

    head: str = "multi_svd_refine"
    num_points: tuple[int, ...] = (8192, 2048, 512, 256)
    width: float = 1.0
    conv_k: int = 16        # PointConv neighbourhood (feature pyramid)
    cost_k: int = 32        # cost-volume neighbourhoods (point-to-patch, patch-to-patch)
    predictor_k: int = 9    # PointConv neighbourhood inside the flow predictor
    flow_clamp: float = 20.0  # metres; the predicted residual flow is clamped to +-this
    context_points: int = 64  # PointPWC's extra coarsest level: features only, no pose (0: off)

    def __post_init__(self):
        self.num_points = tuple(int(n) for n in self.num_points)
        if self.head not in HEADS:
            raise ValueError(f"ModelConfig: head must be one of {HEADS}, got {self.head!r}")
        if len(self.num_points) != 4:
            raise ValueError(f"ModelConfig: num_points must give the 4 level sizes C0..C3, got "
                             f"{self.num_points}")
        if any(b > a for a, b in zip(self.num_points, self.num_points[1:])) or \
                min(self.num_points) < 1:
            raise ValueError(f"ModelConfig: num_points must be positive and non-increasing, "
                             f"got {self.num_points}")
        if not self.width > 0:
            raise ValueError(f"ModelConfig: width must be positive, got {self.width}")
        if not 0 <= self.context_points <= self.num_points[3]:
            raise ValueError(f"ModelConfig: context_points must be in [0, C3], got "
                             f"{self.context_points}")
        for name in ("conv_k", "cost_k", "predictor_k"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig: {name} must be >= 1, got {getattr(self, name)}")

    @classmethod
    def lite(cls, **overrides) -> "ModelConfig":
        """The documented CPU configuration: quarter widths, half-size levels, smaller
        neighbourhoods (see docs/architecture.md). Its predictor_k is 16, what the shipped
        lite weights were trained with; a PointConv's weights hold only for the
        neighbourhood size they were trained with."""
        base = dict(num_points=(4096, 1024, 256, 128), width=0.25, conv_k=8, cost_k=16,
                    predictor_k=16, context_points=32)
        base.update(overrides)
        return cls(**base)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["num_points"] = list(self.num_points)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {sorted(unknown)}")
        return cls(**d)
