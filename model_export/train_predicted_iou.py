"""Fit a trained detector's predicted-IoU head (``mmrnet train-predicted-iou``).

The step between ``mmrnet train`` and ``mmrnet export`` for a model whose pick risk reads the
predicted IoU: the detector stays frozen and the head learns the IoU of the detector's own
masks (model_export/training/predicted_iou.py). The run directory's ``last.pt`` exports like
a trainer's.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--weights",
        required=True,
        type=Path,
        help="the trained detector: a checkpoint (last.pt), models/*.weights.pt or an ONNX",
    )
    parser.add_argument("--data", required=True, type=Path, help="training split directory")
    parser.add_argument(
        "--val", type=Path, help="split to report the head on (AUROC for bad detections)"
    )
    parser.add_argument("--out", required=True, type=Path, help="run directory (last.pt)")
    parser.add_argument("--steps", type=int, default=1500, help="optimizer steps")
    parser.add_argument("--batch-size", type=int, default=2, help="scenes per step")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak AdamW learning rate")
    parser.add_argument("--seed", type=int, default=0, help="seed of the head and scene draws")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--limit", type=int, help="use only the first N training scenes")
    parser.add_argument("--val-scenes", type=int, default=60, help="scenes of --val to report on")


def run(args: argparse.Namespace) -> int:
    from model_export.training.predicted_iou import HeadSettings, HeadTrainer

    settings = HeadSettings(
        weights=args.weights,
        data=args.data,
        val=args.val,
        out=args.out,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        limit=args.limit,
        val_scenes=args.val_scenes,
        command=args.command_line,
    )
    HeadTrainer(settings).fit()
    return 0
