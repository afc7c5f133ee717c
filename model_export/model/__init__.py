"""MMRNet: a dual-backbone Mask R-CNN fused by multi-scale soft gates.

``build_model(config)`` makes the model of a ``ModelConfig``; ``MMRNet`` composes built parts
(backbones, fusion, FPN, RPN, RoI heads); ``FUSIONS`` is the variant -> fusion registry.
"""

from model_export.model.builder import build_model
from model_export.model.config import TRUNKS, VARIANTS, ModelConfig, model_config
from model_export.model.fusion import FUSIONS
from model_export.model.mmrnet import MMRNet

__all__ = ["FUSIONS", "TRUNKS", "VARIANTS", "MMRNet", "ModelConfig", "build_model", "model_config"]
