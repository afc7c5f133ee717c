"""One inference interface over eager torch models and exported ONNX files.

Evaluation, the study and the parity test call a ``Predictor`` and get, per pass,
plain numpy detections: exactly what the service receives from onnxruntime.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

PASSES = ("fused", "rgb", "depth")


@dataclass(frozen=True)
class PassDetections:
    boxes: np.ndarray  # float32 [N, 4] xyxy, model-input pixels
    scores: np.ndarray  # float32 [N]
    masks: np.ndarray  # float32 [N, M, M] box-frame probabilities


@dataclass(frozen=True)
class Prediction:
    passes: dict[str, PassDetections]
    gate_weights: np.ndarray | None  # [2, h, w] or None for ungated variants


def pass_presences(presence: np.ndarray) -> dict[str, np.ndarray]:
    """The presence vector of each pass: fused uses it as given, unimodal passes mask it."""
    return {
        "fused": presence,
        "rgb": presence * np.array([1, 0], np.float32),
        "depth": presence * np.array([0, 1], np.float32),
    }


class TorchPredictor:
    """Eager torch model; backbones run once and are shared by the requested passes."""

    def __init__(self, model, passes: tuple[str, ...] = PASSES) -> None:
        import torch

        self.torch = torch
        self.model = model.eval()
        self.passes = passes

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, presence: np.ndarray) -> Prediction:
        torch = self.torch
        with torch.inference_mode():
            rgb_t = torch.from_numpy(rgb)[None]
            depth_t = torch.from_numpy(depth)[None]
            pres = torch.from_numpy(presence.astype(np.float32))[None]
            features = self.model.extract(rgb_t, depth_t, pres)
            out: dict[str, PassDetections] = {}
            gates = None
            for name in self.passes:
                p = torch.from_numpy(pass_presences(presence.astype(np.float32))[name])[None]
                det, _, weights = self.model.detect(features, p, tuple(rgb.shape[-2:]))
                d = det[0]
                out[name] = PassDetections(
                    d["boxes"].numpy(), d["scores"].numpy(), d["masks"][:, 0].numpy()
                )
                if name == "fused" and "1" in weights:
                    gates = weights["1"][0].mean(dim=1).numpy()
        return Prediction(out, gates)


class OnnxPredictor:
    """An exported model run by onnxruntime (the same call the service makes)."""

    def __init__(self, path: str | Path, threads: int = 2) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, presence: np.ndarray) -> Prediction:
        values = self.session.run(
            None,
            {
                "rgb": rgb[None].astype(np.float32),
                "depth": depth[None].astype(np.float32),
                "presence": presence.astype(np.float32),
            },
        )
        named = dict(zip(self.output_names, values, strict=True))
        passes = {
            p: PassDetections(named[f"{p}_boxes"], named[f"{p}_scores"], named[f"{p}_masks"])
            for p in PASSES
            if f"{p}_boxes" in named
        }
        return Prediction(passes, named.get("gate_weights"))
