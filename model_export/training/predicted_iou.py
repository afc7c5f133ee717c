"""Fit a trained detector's predicted-IoU head on its own detections (torch).

The detector is frozen and runs as it serves (inference mode: the three passes of a request
from one extraction, the model's score threshold and NMS); the head learns, for every
detection of every pass, the best mask IoU with any ground-truth object
(``model.predicted_iou.best_mask_iou``). So the head sees the detections the service scores,
not the training-time proposals, and it is refitted after every segment that moves the
detector's weights (``mmrnet train`` drops a stale head when it warm-starts).

The run directory gets a ``last.pt`` that ``mmrnet export`` reads like a trainer's; its
segments are the detector's, then this one.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.metrics import roc_auc_score
from torch.nn import functional as F

from model_export.card import dataset_info, hardware_description
from model_export.data.dataset import BinPickingDataset, Sample
from model_export.model import MMRNet, ModelConfig, build_model
from model_export.model.mmrnet import stack_passes
from model_export.model.predicted_iou import best_mask_iou
from model_export.training.loop import PREDICTED_IOU_HEAD, AugmentedView
from model_export.training.schedule import cosine_lr
from model_export.weights import load_init_weights
from service.contract import CONDITIONS, Condition

BAD_IOU = 0.5  # service/perception/risk.py: a detection below this IoU is bad
WARMUP = 50  # steps, or a tenth of a shorter run


@dataclass(frozen=True)
class HeadSettings:
    weights: Path  # the detector: a checkpoint, committed weights or an ONNX export
    data: Path
    val: Path | None
    out: Path
    steps: int = 1500
    batch_size: int = 2
    lr: float = 1e-3
    seed: int = 0
    threads: int = 2
    limit: int | None = None
    val_scenes: int = 60
    command: str | None = None

    def record(self) -> dict[str, Any]:
        return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class HeadBatch:
    """One image's detections over all passes (fused first), as the service would get them:
    the head's inputs, each detection's target and score, and how many are the fused pass's."""

    features: torch.Tensor  # [N, C, 14, 14]
    masks: torch.Tensor  # [N, 1, 28, 28]
    target: torch.Tensor  # [N] best mask IoU with ground truth
    scores: torch.Tensor  # [N]
    fused: int


def with_head(weights: Path) -> tuple[MMRNet, list[dict[str, Any]]]:
    """The detector of ``weights`` with a fresh predicted-IoU head, and its segments so far."""
    state_dict, config, metadata = load_init_weights(weights)
    model = build_model(ModelConfig(**{**config, "predicted_iou_head": True}))
    detector = {k: v for k, v in state_dict.items() if not k.startswith(PREDICTED_IOU_HEAD)}
    missing, unexpected = model.load_state_dict(detector, strict=False)
    if unexpected or any(not k.startswith(PREDICTED_IOU_HEAD) for k in missing):
        raise ValueError(f"{weights}: not this model's weights ({missing=}, {unexpected=})")
    return model, list(metadata.get("segments", []))


def head_batch(model: MMRNet, sample: Sample) -> HeadBatch:
    """``sample``'s detections by the frozen detector (no grad), with their targets."""
    rgb, depth = torch.from_numpy(sample.rgb)[None], torch.from_numpy(sample.depth)[None]
    presence = torch.from_numpy(sample.presence(Condition.FUSED))[None]
    shape = (rgb.shape[-2], rgb.shape[-1])
    with torch.no_grad():
        features = model.extract(rgb, depth, presence)
        fused = [
            model.fuse(
                features, presence * presence.new_tensor(c.presence), c is not Condition.FUSED
            )[0]
            for c in CONDITIONS
        ]
        pyramid, detections, _ = model.detect(stack_passes(fused), shape)
        pooled, masks = model.predicted_iou_inputs(pyramid, detections, shape)
        truth = torch.from_numpy(sample.masks)
        target = torch.cat(
            [best_mask_iou(d["masks"], d["boxes"], truth, shape) for d in detections]
        )
    scores = torch.cat([d["scores"] for d in detections])
    return HeadBatch(pooled, masks, target, scores, len(detections[0]["scores"]))


class HeadTrainer:
    def __init__(self, settings: HeadSettings) -> None:
        self.s = settings
        torch.set_num_threads(settings.threads)
        torch.manual_seed(settings.seed)
        self.model, self.prior_segments = with_head(settings.weights)
        self.model.eval()  # the detector runs as it serves; only the head learns
        for name, p in self.model.named_parameters():
            p.requires_grad_(name.startswith(PREDICTED_IOU_HEAD))
        assert self.model.predicted_iou_head is not None
        self.head = self.model.predicted_iou_head
        self.optimizer = torch.optim.AdamW(
            self.head.parameters(), lr=settings.lr, weight_decay=1e-4
        )
        self.size = (self.model.config.input_height, self.model.config.input_width)
        settings.out.mkdir(parents=True, exist_ok=True)

    def fit(self) -> dict[str, Any]:
        """Train, report on ``val`` (if given), save ``last.pt``; returns the report."""
        from tqdm import tqdm

        s = self.s
        data = AugmentedView(s.data, self.size, s.seed, s.limit)
        draws = np.random.default_rng(s.seed)
        started = time.monotonic()
        with open(s.out / "metrics.jsonl", "w") as log:
            for step in (bar := tqdm(range(s.steps), desc="predicted-IoU head")):
                lr = cosine_lr(step, min(WARMUP, s.steps // 10), step / s.steps, s.lr)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
                batches = [
                    head_batch(self.model, data[int(i)])
                    for i in draws.integers(len(data), size=s.batch_size)
                ]
                logit = torch.cat([self.head(b.features, b.masks) for b in batches])
                if not len(logit):
                    continue  # no detections in these scenes
                target = torch.cat([b.target for b in batches])
                loss = F.binary_cross_entropy_with_logits(logit, target)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                value = float(loss.detach())
                bar.set_postfix(loss=f"{value:.4f}")
                log.write(json.dumps({"step": step + 1, "loss": value, "lr": lr}) + "\n")
        elapsed = time.monotonic() - started
        report = self.validate() if s.val else {}
        self.save(elapsed, report)
        return report

    def validate(self) -> dict[str, Any]:
        """On the fused pass over ``val``: how well the predicted IoU finds bad detections
        (AUROC, beside the score's) and how close it comes to the true IoU."""
        from tqdm import tqdm

        assert self.s.val is not None
        val = BinPickingDataset(self.s.val, self.size, limit=self.s.val_scenes)
        predicted, truth, scores = [], [], []
        for i in tqdm(range(len(val)), desc="validate"):
            b = head_batch(self.model, val[i])
            with torch.no_grad():
                predicted.append(self.head(b.features, b.masks)[: b.fused].sigmoid().numpy())
            truth.append(b.target[: b.fused].numpy())
            scores.append(b.scores[: b.fused].numpy())
        p, t, score = (np.concatenate(a) for a in (predicted, truth, scores))
        bad = t < BAD_IOU
        report = {
            "split": str(self.s.val),
            "scenes": len(val),
            "detections": len(t),
            "bad": int(bad.sum()),
            "auroc_predicted_iou": round(float(roc_auc_score(bad, -p)), 4),
            "auroc_score": round(float(roc_auc_score(bad, -score)), 4),
            "mean_abs_error": round(float(np.abs(p - t).mean()), 4),
            "pearson": round(float(np.corrcoef(p, t)[0, 1]), 4),
        }
        print(json.dumps(report, indent=2), flush=True)
        return report

    def save(self, elapsed_s: float, report: dict[str, Any]) -> None:
        data = dataset_info(self.s.data)
        hardware = hardware_description(torch.device("cpu"))
        segment = {
            "command": self.s.command,
            "init_from": str(self.s.weights),
            "trains": "predicted_iou_head",  # the detector's weights stay as they were
            "data": data.get("path"),
            "data_seed": data.get("seed"),
            "data_generator": data.get("generator"),
            "train_scenes": data.get("num_scenes"),
            "steps": self.s.steps,
            "batch_size": self.s.batch_size,
            "peak_lr": self.s.lr,
            "wall_time_s": round(elapsed_s),
            "hardware": hardware,
            "world_size": 1,
            "validation": report,
        }
        state = {
            "model": self.model.state_dict(),
            "config": self.model.config.to_dict(),
            "segments": [*self.prior_segments, segment],
            "step": self.s.steps,
            "elapsed_s": elapsed_s,
            "settings": self.s.record(),
            "hardware": hardware,
        }
        # What the card says of the last run (as a trainer's run.json).
        run_info = {
            "command": self.s.command,
            "data": {"train": data, "val": dataset_info(self.s.val) if self.s.val else None},
            "settings": self.s.record(),
            "model": self.model.config.to_dict(),
            "train_scenes": data.get("num_scenes"),
            "hardware": hardware,
            "world_size": 1,
        }
        (self.s.out / "run.json").write_text(json.dumps(run_info, indent=2))
        tmp = self.s.out / "last.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(self.s.out / "last.pt")
