"""Release a model fine-tuned on a cell: a served model directory, or a refusal with the figures.

``mmrnet release-cell`` runs the project's own commands on the cell's labelled frames (the
dataset ``mmrnet label-import`` writes: ``CELL/train`` and ``CELL/heldout``), each recorded in
the card it writes:

1. export the checkpoint (ONNX, card, float16 weights) and check onnxruntime against torch;
2. evaluate it and the model serving the cell now (``--baseline``) on the held-out frames; a
   candidate whose fused mask AP does not beat the baseline's by ``--min-gain`` is refused, and
   with ``--retain`` one that forgets more than ``--max-forgetting`` of the baseline's AP there
   (exit status 3, the figures printed, nothing left behind);
3. refit the pick risk and its frame guard on half of the held-out scenes (frames the candidate
   never trained on, so its errors are the cell's) and measure it on the other half;
4. quantize to INT8 (calibrated on the cell's training frames) and gate it on the held-out
   frames; an INT8 model that fails its gate is not shipped.

Everything is written to ``OUT.partial`` and renamed to ``OUT`` at the end, so a refused or
failed release leaves no model directory behind; point ``MMRNET_MODEL_PATH`` at the ONNX in
``OUT`` and reload (``POST /v1/model/reload``) to serve it.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

from model_export.data.subsets import split_scenes
from model_export.export.card import write_card
from service.cli import main as mmrnet  # each step is one of the project's own commands

REFUSED = 3  # exit status of a candidate that is not better than the baseline


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path, help="the fine-tuned checkpoint")
    parser.add_argument(
        "--cell",
        required=True,
        type=Path,
        help="the cell's labelled frames: DIR/train, DIR/heldout",
    )
    parser.add_argument(
        "--baseline",
        required=True,
        type=Path,
        help="the ONNX model serving the cell now (the candidate must beat it)",
    )
    parser.add_argument("--out", required=True, type=Path, help="the model directory to write")
    parser.add_argument("--name", default="mmrnet_cell", help="the model's name (file stem)")
    parser.add_argument("--version", default="0.1.0", help="the model's version")
    parser.add_argument(
        "--min-gain",
        type=float,
        default=0.0,
        help="fused mask AP points the candidate must gain over the baseline on held-out frames",
    )
    parser.add_argument(
        "--retain",
        type=Path,
        help="a split the candidate must keep its AP on (e.g. data/test: what it knew before)",
    )
    parser.add_argument(
        "--max-forgetting",
        type=float,
        default=2.0,
        help="fused mask AP points the candidate may lose against the baseline on --retain",
    )
    parser.add_argument("--limit", type=int, help="use only the first N scenes of --retain")
    parser.add_argument("--no-int8", action="store_true", help="skip the INT8 model")
    parser.add_argument("--seed", type=int, default=0, help="seed of the risk's fit/report halves")


def run(args: argparse.Namespace) -> int:
    heldout, train = args.cell / "heldout", args.cell / "train"
    for split in (heldout, train):
        if not (split / "annotations.json").is_file():
            raise SystemExit(
                f"{split}/annotations.json not found: write it with mmrnet label-import"
            )
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: release into a new directory")
    work = args.out.with_name(args.out.name + ".partial")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    model, card = work / f"{args.name}.onnx", work / f"{args.name}.json"

    def step(*argv: str) -> None:
        status = mmrnet([str(a) for a in argv])
        if status:
            raise SystemExit(f"release-cell: `mmrnet {' '.join(map(str, argv))}` failed ({status})")

    step(
        "export", "--checkpoint", args.checkpoint, "--out", model, "--name", args.name,
        "--version", args.version, "--weights", work / f"{args.name}.weights.pt",
        "--verify", heldout,
    )  # fmt: skip
    step("eval", "--onnx", model, "--data", heldout, "--out", work / "eval", "--card", card)
    step("eval", "--onnx", args.baseline, "--data", heldout, "--out", work / "eval-baseline")
    gate = {
        "heldout": str(heldout),
        "candidate": fused_mask_ap(work / "eval", heldout.name),
        "baseline": fused_mask_ap(work / "eval-baseline", heldout.name),
        "baseline_model": str(args.baseline),
        "min_gain": args.min_gain,
    }
    refusals = []
    if gate["candidate"] - gate["baseline"] <= args.min_gain:
        refusals.append(
            f"held-out fused mask AP {gate['candidate']:.1f} against the baseline's "
            f"{gate['baseline']:.1f}: a gain of {gate['candidate'] - gate['baseline']:+.1f}, "
            f"not above {args.min_gain:g}"
        )
    if args.retain is not None:
        limit = ["--limit", str(args.limit)] if args.limit else []
        step("eval", "--onnx", model, "--data", args.retain, "--out", work / "retain", *limit)
        step(
            "eval", "--onnx", args.baseline, "--data", args.retain,
            "--out", work / "retain-baseline", *limit,
        )  # fmt: skip
        kept = fused_mask_ap(work / "retain", args.retain.name)
        before = fused_mask_ap(work / "retain-baseline", args.retain.name)
        gate["retain"] = {"split": str(args.retain), "candidate": kept, "baseline": before}
        if before - kept > args.max_forgetting:
            refusals.append(
                f"{args.retain} fused mask AP {kept:.1f} against the baseline's {before:.1f}: "
                f"forgets {before - kept:.1f}, more than {args.max_forgetting:g}"
            )
    gate["passed"] = not refusals
    if refusals:
        print("release-cell REFUSED: " + "; ".join(refusals))
        print(json.dumps(gate))
        shutil.rmtree(work)
        return REFUSED
    record(card, "cell_release", gate)

    fit, report = split_scenes(heldout, work / "risk-splits", args.seed)
    step("fit-risk", "--onnx", model, "--fit", fit, "--report", report, "--card", card)
    if not args.no_int8:
        int8 = work / f"{args.name}.int8.onnx"
        int8_card = int8.with_suffix(".json")
        step(
            "quantize", "--onnx", model, "--out", int8, "--calibration", train,
            "--float-nodes", "/depth/", "--gate-split", heldout.name,
        )  # fmt: skip
        step(
            "eval",
            "--onnx",
            int8,
            "--data",
            heldout,
            "--out",
            work / "eval-int8",
            "--card",
            int8_card,
        )
        gate_result = json.loads(int8_card.read_text())["quantization"]["quality_gate"]
        if gate_result and gate_result["passed"]:
            step("fit-risk", "--onnx", int8, "--fit", fit, "--report", report, "--card", int8_card)
        else:
            print(f"INT8 failed its gate ({gate_result and gate_result['reason']}): not shipped")
            for path in work.glob(f"{args.name}.int8.*"):
                path.unlink()
    shutil.rmtree(work / "risk-splits")
    work.rename(args.out)
    print(
        f"released {args.out}: held-out fused mask AP {gate['candidate']:.1f} "
        f"(baseline {gate['baseline']:.1f}); serve {args.out / model.name} (docs/cell.md)"
    )
    return 0


def fused_mask_ap(eval_dir: Path, split: str) -> float:
    """The fused mask AP ``mmrnet eval`` measured on ``split``."""
    report = json.loads((eval_dir / "eval.json").read_text())
    return float(report["splits"][split]["ap"]["fused"]["mask_ap"])


def record(card_path: Path, key: str, value: Any) -> None:
    """Add ``key`` to a model card, rendering it again."""
    card = json.loads(card_path.read_text())
    card[key] = value
    write_card(card, card_path)
