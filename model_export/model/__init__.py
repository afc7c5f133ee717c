"""MMRNet: a dual-backbone Mask R-CNN fused by multi-scale soft gates."""

from model_export.model.config import VARIANTS, ModelConfig
from model_export.model.mmrnet import MMRNet, build_model

__all__ = ["VARIANTS", "MMRNet", "ModelConfig", "build_model"]
