"""The UnPWC-SVDLO network: a PointPWC-like scene-flow backbone with point-to-plane pose
heads, fused coarse to fine (see docs/architecture.md)."""

from unpwc_svdlo.model.config import HEADS, ModelConfig
from unpwc_svdlo.model.network import ModelOutput, UnPWCSVDLO, count_parameters

__all__ = ["HEADS", "ModelConfig", "ModelOutput", "UnPWCSVDLO", "count_parameters"]
