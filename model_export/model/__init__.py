"""MMRNet: a dual-backbone Mask R-CNN fused by multi-scale soft gates.

``build_model(config)`` makes the model of a ``ModelConfig``; ``MMRNet`` composes built parts
(backbones, fusion, FPN, RPN, RoI heads); ``FUSIONS`` is the variant -> fusion registry.
The torch parts are imported on first use, so the config (``config.py``) is read without torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from model_export.model.config import TRUNKS, VARIANTS, ModelConfig, model_config

_TORCH_PARTS = {
    "build_model": "model_export.model.builder",
    "FUSIONS": "model_export.model.fusion",
    "MMRNet": "model_export.model.mmrnet",
}

__all__ = ["FUSIONS", "TRUNKS", "VARIANTS", "MMRNet", "ModelConfig", "build_model", "model_config"]


def __getattr__(name: str) -> Any:
    if name in _TORCH_PARTS:
        return getattr(importlib.import_module(_TORCH_PARTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
