"""The UnPWC-SVDLO network: a PointPWC-like scene-flow backbone with point-to-plane pose
heads, fused coarse to fine (see docs/architecture.md)."""

from unpwc_svdlo.model.config import HEADS, ModelConfig

__all__ = ["HEADS", "ModelConfig"]
