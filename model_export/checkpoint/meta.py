"""What a trainer checkpoint (``last.pt``) says about its run, without building its model.

A checkpoint holds the weights (``model``, and ``ema``, the weight average that validation
measures and export ships), the optimizer state and the run's metadata: ``step``,
``elapsed_s``, ``config`` (the model), ``settings`` (``TrainSettings.record()``),
``hardware`` and ``segments`` (every stretch of training behind the weights, across warm
starts; checkpoints from before segments were recorded have none, and
:func:`segments_of` describes their run as one). torch is imported only to read the file.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

WEIGHT_KEYS = ("model", "ema", "optimizer")
# Inference-only settings that may differ from training without touching any weight.
TEST_TIME_FIELDS = (
    "rpn_pre_nms_test",
    "rpn_post_nms_test",
    "score_threshold",
    "detections_per_image",
    # Every trunk is fully convolutional: a model trained at one fixed shape can still be
    # exported with a dynamic input and fed each camera at its own aspect ratio.
    "dynamic_input",
)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The whole checkpoint (weights and metadata), on the CPU."""
    import torch

    return torch.load(path, map_location="cpu", weights_only=False)


def metadata(state: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint without its weights and optimizer state."""
    return {k: v for k, v in state.items() if k not in WEIGHT_KEYS}


def read_meta(path: str | Path) -> dict[str, Any]:
    """Checkpoint metadata: step, elapsed_s, hardware, settings, config, segments."""
    return metadata(read_checkpoint(path))


def is_weights_file(meta: dict[str, Any]) -> bool:
    """Whether ``meta`` is a committed weights file's: its segments, no run of its own."""
    return "settings" not in meta and bool(meta.get("segments"))


def is_complete(meta: dict[str, Any]) -> bool:
    """Whether the run finished its schedule: all its steps, or its whole time budget.

    False for a snapshot of a run still in progress; True for a committed weights file (its
    segments, no run of its own: the schedule behind it is finished).
    """
    if is_weights_file(meta):
        return True
    settings = meta.get("settings", {})
    steps, budget = settings.get("steps"), settings.get("time_budget_s")
    step, elapsed = meta.get("step", 0), meta.get("elapsed_s", 0.0)
    return bool((steps and step >= steps) or (budget and elapsed >= budget))


def segments_of(meta: dict[str, Any], run_info: dict[str, Any] | None = None) -> list[dict]:
    """The training segments behind a checkpoint's weights, oldest first.

    A checkpoint from before segments were recorded gives one segment, its own run, from its
    settings and the run's ``run.json`` (``run_info``) where there is one.
    """
    if meta.get("segments"):
        return list(meta["segments"])
    settings, info = meta.get("settings", {}), run_info or {}
    train = (info.get("data") or {}).get("train") or {}
    return [
        {
            "command": settings.get("command") or info.get("command"),
            "init_from": settings.get("init_from"),
            "data": train.get("path", settings.get("data")),
            "data_seed": train.get("seed"),
            "data_generator": train.get("generator"),
            "train_scenes": info.get("train_scenes"),
            "steps": meta.get("step"),
            "batch_size": settings.get("batch_size"),
            "peak_lr": settings.get("lr"),
            "wall_time_s": round(meta.get("elapsed_s", 0.0)),
            "hardware": meta.get("hardware"),
            "world_size": info.get("world_size", 1),
        }
    ]


def card_segments(card: dict[str, Any]) -> list[dict[str, Any]]:
    """A card's training segments; a card from before segments were recorded describes one."""
    t = card.get("training")
    if not t:
        return []
    if t.get("segments"):
        return list(t["segments"])
    train = t.get("data", {}).get("train", {})
    return [
        {
            "command": t.get("command"),
            "data": train.get("path"),
            "data_seed": train.get("seed"),
            "data_generator": train.get("generator"),
            "train_scenes": t.get("train_scenes"),
            "steps": t.get("steps"),
            "batch_size": t.get("batch_size"),
            "wall_time_s": t.get("wall_time_s"),
            "hardware": t.get("hardware"),
        }
    ]


@dataclass
class RunInfo:
    """What reports say about one training run (its checkpoint's metadata)."""

    path: str = ""
    variant: str | None = None
    dynamic_ensemble: bool | None = None
    step: int = 0
    steps: int | None = None
    elapsed_s: float = 0.0
    time_budget_s: float | None = None
    hardware: str | None = None
    command: str | None = None
    profile: str | None = None
    size: tuple[int, int] | None = None
    seed: int | None = None
    complete: bool = False

    @classmethod
    def from_meta(cls, path: str | Path, meta: dict[str, Any]) -> RunInfo:
        segments = meta.get("segments") or []
        if is_weights_file(meta):  # the finished schedule behind it, no run of its own
            steps = sum(s.get("steps") or 0 for s in segments)
            return cls(
                path=str(path),
                variant=meta.get("config", {}).get("variant"),
                step=steps,
                steps=steps,
                elapsed_s=float(sum(s.get("wall_time_s") or 0 for s in segments)),
                hardware=segments[-1].get("hardware"),
                command=segments[-1].get("command"),
                complete=True,
            )
        settings = meta.get("settings", {})
        size = settings.get("size")
        return cls(
            path=str(path),
            variant=meta.get("config", {}).get("variant"),
            dynamic_ensemble=settings.get("dynamic_ensemble"),
            step=meta.get("step", 0),
            steps=settings.get("steps"),
            elapsed_s=meta.get("elapsed_s", 0.0),
            time_budget_s=settings.get("time_budget_s"),
            hardware=meta.get("hardware"),
            command=settings.get("command"),
            profile=settings.get("profile"),
            size=None if size is None else (int(size[0]), int(size[1])),
            seed=settings.get("seed"),
            complete=is_complete(meta),
        )


def add_test_time_arguments(parser: argparse.ArgumentParser) -> None:
    """Inference-only settings (defaults: the checkpoint's), shared by export, eval and bench."""
    parser.add_argument(
        "--test-proposals",
        type=int,
        help="RPN proposals kept after NMS (default: the checkpoint's)",
    )
    parser.add_argument(
        "--test-pre-nms",
        type=int,
        help="RPN proposals per level before NMS (default: the checkpoint's)",
    )
    parser.add_argument(
        "--dynamic-input",
        action="store_const",
        const=True,
        help="dynamic height and width: fed at the upload's aspect ratio, short side the "
        "trained input's (default: the checkpoint's; pretrained-trunk models always are)",
    )


def test_time_overrides(args: argparse.Namespace) -> dict[str, int | bool | None]:
    """The ``load_checkpoint`` overrides ``add_test_time_arguments``' options ask for."""
    return {
        "rpn_post_nms_test": args.test_proposals,
        "rpn_pre_nms_test": args.test_pre_nms,
        "dynamic_input": args.dynamic_input,
    }
