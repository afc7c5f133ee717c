"""One inference interface over eager torch models and exported ONNX files.

Evaluation, the study and the parity checks call a predictor as
``predictor(rgb [3, H, W], depth [1, H, W], presence [2]) -> ModelOutput`` and get, per
condition (``service.contract.Condition``), plain numpy detections: the service's own types,
from the service's own ONNX runner.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model_export.common.conditions import condition_of
from service.contract import CONDITIONS, Condition
from service.inference.session import ModelOutput, OnnxModel, PassOutput

if TYPE_CHECKING:  # torch: not imported to run an ONNX file
    from model_export.model import MMRNet


class TorchPredictor:
    """Eager torch model; backbones run once and are shared by the requested passes."""

    def __init__(self, model: MMRNet, conditions: Sequence[Condition | str] = CONDITIONS) -> None:
        import torch

        self.torch = torch
        self.model = model.eval()
        self.conditions = tuple(condition_of(c) for c in conditions)

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, presence: np.ndarray) -> ModelOutput:
        torch = self.torch
        with torch.inference_mode():
            rgb_t = torch.from_numpy(rgb)[None]
            depth_t = torch.from_numpy(depth)[None]
            pres = torch.from_numpy(presence.astype(np.float32))[None]
            features = self.model.extract(rgb_t, depth_t, pres)
            detections, gate_map = self.model.detect_passes(
                features, pres, tuple(rgb.shape[-2:]), self.conditions
            )
        out = {
            c: PassOutput(d["boxes"].numpy(), d["scores"].numpy(), d["masks"][:, 0].numpy())
            for c, d in detections.items()
        }
        return ModelOutput(out, gate_map.numpy() if gate_map is not None else None)


class OnnxPredictor:
    """An exported model, run by the service's ``OnnxModel``: what is evaluated is what serves."""

    def __init__(self, path: str | Path, threads: int = 2) -> None:
        self.model = OnnxModel(path, intra_op_threads=threads)
        self.session = self.model.session

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, presence: np.ndarray) -> ModelOutput:
        return self.model.run(rgb, depth[0], (float(presence[0]), float(presence[1])))
