"""Evaluate a dynamic-input model at other camera shapes: fused mask AP and the MC-scored call's
time per (split, short side), measured by ``shapes``; ``--card`` records the table in the model
card as ``input_shapes``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from model_export.common.machine import cpu_model
from model_export.evaluation.shapes import evaluate_shapes, render
from model_export.export.card import write_card


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--onnx", required=True, type=Path, help="a dynamic-input ONNX model")
    parser.add_argument(
        "--data",
        required=True,
        type=Path,
        nargs="+",
        help="split directories: the same scenes rendered at several aspect ratios",
    )
    parser.add_argument(
        "--short-sides", type=int, nargs="+", default=[240, 360, 480], help="short sides to feed"
    )
    parser.add_argument("--limit", type=int, help="only the first N scenes of each split")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--out", type=Path, help="write the rows as JSON here")
    parser.add_argument("--card", type=Path, help="model card JSON to record the rows in")


def run(args: argparse.Namespace) -> int:
    rows = evaluate_shapes(args.onnx, args.data, args.short_sides, args.limit, args.threads)
    print(render(rows))
    record = {
        "command": args.command_line,
        "cpu": cpu_model(),
        "threads": args.threads,
        "rows": [asdict(r) for r in rows],
    }
    if args.out:
        args.out.write_text(json.dumps(record, indent=2) + "\n")
    if args.card:
        card = json.loads(args.card.read_text())
        card["input_shapes"] = record
        write_card(card, args.card)
        print(f"updated {args.card}")
    return 0
