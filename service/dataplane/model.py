"""What the dataplane needs of a model: its description and one call for all passes; and
``OwnedOutputs``, which keeps no session memory alive past a call."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from service.inference.session import ModelInfo, ModelOutput, PassOutput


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


class OwnedOutputs:
    """``inner`` with outputs that own their memory (copies: well under 1 MB a call).

    onnxruntime's outputs are views of its session's memory arena (a numpy ``base`` that is a
    capsule), and one of them kept, e.g. gate weights in the request window, keeps the whole
    arena alive: after a reload, the replaced session's (~76 MB for the bundled model) stayed
    held until the window turned over, and each further reload added another."""

    def __init__(self, inner: SegmentationModel) -> None:
        self.inner = inner
        self.info = inner.info

    def run(
        self, rgb: np.ndarray | None, depth: np.ndarray | None, presence: tuple[float, float]
    ) -> ModelOutput:
        out = self.inner.run(rgb, depth, presence)
        passes = {
            c: PassOutput(p.boxes.copy(), p.scores.copy(), p.masks.copy())
            for c, p in out.passes.items()
        }
        gate = out.gate_weights.copy() if out.gate_weights is not None else None
        return ModelOutput(passes, gate)
