"""Evaluate a dynamic-input model at other camera shapes: fused mask AP and the MC-scored call's
time per (split, short side).

The splits are the same simulated scenes rendered at other aspect ratios (``mmrnet sim --size``
with the same seed: the same objects and camera, a wider view), so the rows compare the shapes
the model is fed, not the scenes. Each scene is fed as the service feeds an upload
(``Letterbox.at_short_side``); the time is one onnxruntime run of every pass (the MC-scored
call), its median over the split. The card keeps the table as ``input_shapes``.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export.data.dataset import BinPickingDataset
from model_export.evaluation.metrics import evaluate_ap
from model_export.evaluation.predict import OnnxPredictor
from service.contract import Condition
from service.inference.session import ModelOutput


@dataclass
class ShapeRow:
    split: str
    aspect: str  # the scenes' width:height, e.g. "4:3"
    short_side: int
    input: str  # the model input, HxW, of the split's first scene
    fused_mask_ap: float
    call_ms: float  # median MC-scored call (every pass, one onnxruntime run)


class TimedPredictor:
    """A predictor that records how long each call takes."""

    def __init__(self, predictor: OnnxPredictor) -> None:
        self.predictor = predictor
        self.seconds: list[float] = []

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, presence: np.ndarray) -> ModelOutput:
        t0 = time.perf_counter()
        out = self.predictor(rgb, depth, presence)
        self.seconds.append(time.perf_counter() - t0)
        return out


def aspect_name(width: int, height: int) -> str:
    """The nearest common camera aspect ratio's name."""
    common = {"4:3": 4 / 3, "16:9": 16 / 9, "16:10": 16 / 10, "1:1": 1.0, "10:9": 10 / 9}
    return min(common, key=lambda k: abs(common[k] - width / height))


def evaluate_shapes(
    onnx: Path, splits: list[Path], short_sides: list[int], limit: int | None, threads: int
) -> list[ShapeRow]:
    predictor = OnnxPredictor(onnx, threads)
    info = predictor.model.info
    if info.input_stride is None:
        raise SystemExit(f"{onnx} has a fixed input size: only a dynamic-input model has shapes")
    rows = []
    for root in splits:
        for side in short_sides:
            dataset = BinPickingDataset(root, limit=limit, short_side=side)
            timed = TimedPredictor(predictor)
            ap = evaluate_ap(timed, dataset, Condition.FUSED)
            first, box = dataset.images[0], dataset.letterbox(0)
            rows.append(
                ShapeRow(
                    split=root.name,
                    aspect=aspect_name(first["width"], first["height"]),
                    short_side=side,
                    input=f"{box.input_height}x{box.input_width}",
                    fused_mask_ap=ap.mask_ap,
                    call_ms=round(1000 * statistics.median(timed.seconds), 1),
                )
            )
            print(rows[-1], flush=True)
    return rows


def render(rows: list[ShapeRow]) -> str:
    lines = [
        "| split | aspect | short side | input | fused mask AP | MC-scored call, ms |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r.split} | {r.aspect} | {r.short_side} | {r.input} | {r.fused_mask_ap:.1f} | "
        f"{r.call_ms:.0f} |"
        for r in rows
    ]
    return "\n".join(lines)
