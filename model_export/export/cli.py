"""Export a trained checkpoint to ONNX (TorchScript exporter) and write its model card.

The graph takes ``rgb``, ``depth`` and ``presence`` and returns the detections of
the fused pass and both unimodal passes, computed from one run of each backbone,
plus the fused pass's gate weights (docs/contracts.md, section 3).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from model_export.checkpoint.meta import add_test_time_arguments, test_time_overrides
from model_export.export.card import model_card, write_card
from model_export.export.graph import OPSET, export_onnx, verify_parity
from service.contract import CONDITIONS, Condition

# What the commands after export record in the card (eval, fit-risk, geometry-eval,
# eval-shapes, release-cell): a re-export of the very same file keeps them.
MEASUREMENTS = ("evaluation", "pick_risk", "geometry_3d", "input_shapes", "cell_release")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path, help="training checkpoint")
    parser.add_argument("--out", required=True, type=Path, help="output .onnx path")
    parser.add_argument(
        "--passes",
        choices=["all", "fused"],
        default="all",
        help="all: fused + RGB-only + depth-only (MC scoring); fused: the fused pass alone",
    )
    parser.add_argument("--name", help="model name (default: the output file's stem)")
    parser.add_argument("--version", default="0.1.0", help="model version")
    parser.add_argument(
        "--verify",
        type=Path,
        metavar="DATA",
        help="compare onnxruntime with eager torch on scenes of this split; record it in the card",
    )
    parser.add_argument("--verify-scenes", type=int, default=5, help="scenes used by --verify")
    parser.add_argument(
        "--weights",
        type=Path,
        metavar="PATH",
        help="also write the weights (float16, the schedule's segments in their metadata) for "
        "`mmrnet train --init-from`; the model is rounded to float16 before export, so these "
        "weights reproduce the ONNX file exactly",
    )
    add_test_time_arguments(parser)


def run(args: argparse.Namespace) -> int:
    # torch: imported by the command, not by `mmrnet --help`.
    from model_export.checkpoint.load import load_checkpoint

    model, meta = load_checkpoint(args.checkpoint, test_time_overrides(args))
    if args.weights:
        from model_export.checkpoint.weights import round_to_float16

        round_to_float16(model)
    conditions = CONDITIONS if args.passes == "all" else (Condition.FUSED,)
    name = args.name or args.out.stem
    export_onnx(model, args.out, conditions, name, args.version)
    card = model_card(model, meta, args.checkpoint, args.out, name, args.version, conditions, OPSET)
    card_path = args.out.with_suffix(".json")
    if card_path.exists():
        card = with_earlier_measurements(card, json.loads(card_path.read_text()))
    if args.verify:
        card["onnx_parity"] = verify_parity(model, args.out, args.verify, args.verify_scenes)
        print(f"onnxruntime vs eager torch: {card['onnx_parity']}")
    if args.weights:
        from model_export.checkpoint.weights import save_weights

        card["weights"] = {"file": args.weights.name, "float16": True}
        metadata = {
            "source": f"{args.checkpoint} step {meta.get('step')}, exported as {args.out.name}",
            "onnx_sha256": card["sha256"],
            "segments": card["training"].get("segments", []),
        }
        save_weights(model.state_dict(), args.weights, metadata, model.config)
        print(f"wrote {args.weights} ({args.weights.stat().st_size / 2**20:.1f} MiB)")
    write_card(card, card_path)
    print(f"wrote {args.out} ({args.out.stat().st_size / 2**20:.1f} MiB) and {card_path}")
    return 0


def with_earlier_measurements(card: dict[str, Any], earlier: dict[str, Any]) -> dict[str, Any]:
    """``card`` with ``earlier``'s measurements where those measured this very file."""
    if earlier.get("sha256") != card["sha256"]:
        return card
    return card | {k: earlier[k] for k in MEASUREMENTS if k in earlier}
