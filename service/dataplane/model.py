"""What the dataplane needs of a model: its description and one call for all passes."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from service.inference.session import ModelInfo, ModelOutput


class SegmentationModel(Protocol):
    """A model following the ONNX contract (docs/contracts.md section 3).

    ``service.inference.session.OnnxModel`` is the one that serves; tests use small fakes.
    """

    info: ModelInfo

    def run(
        self, rgb: np.ndarray | None, depth: np.ndarray | None, presence: tuple[float, float]
    ) -> ModelOutput:
        """rgb float32 [3, H, W] and depth float32 [H, W] at the model size (None = absent);
        ``presence`` (rgb, depth) as ``Condition.presence``. Returns every pass the model has,
        looked up by ``Condition``, in model-input pixels."""
        ...
