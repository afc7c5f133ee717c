"""``mmrnet fit-risk``: fit the pick-risk model of an exported model and measure it.

    mmrnet fit-risk --onnx models/mmrnet_default.onnx --fit data/val-novel \\
        --report data/test-novel data/test --card models/mmrnet_default.json

Fits on a split that is shifted from training (val-novel: other cameras, containers, light and
objects), chooses the operating point there by the rule "flag at least --catch of the bad
detections, then as few good ones as possible", writes ``<onnx stem>.risk.json`` beside the
model, and reports on splits it never saw: AUROC of the risk against plain confidence and
against MC with a 95% image-bootstrap interval of the gain, what the operating point flags,
and the calibration error. The figures go into the model card under ``pick_risk``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from model_export.evaluation import CATCH
from model_export.risk.collect import Evidence, collect
from service.inference.provenance import file_sha256
from service.perception.risk import RiskModel

RULE = "flag at least {catch:.0%} of bad detections on {split}, then as few good ones as possible"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--onnx", required=True, type=Path, help="the exported model")
    parser.add_argument(
        "--fit", required=True, type=Path, help="split to fit on (shifted from training)"
    )
    parser.add_argument(
        "--report", nargs="*", type=Path, default=[], help="splits to measure on (never fitted)"
    )
    parser.add_argument(
        "--out", type=Path, help="risk model JSON (default: beside the ONNX, <stem>.risk.json)"
    )
    parser.add_argument("--card", type=Path, help="model card JSON to record the figures in")
    parser.add_argument(
        "--catch",
        type=float,
        default=CATCH,
        help="share of bad detections the operating point must flag on the fit split "
        "(default: the one rule of every pick-safety operating point)",
    )
    parser.add_argument("--limit", type=int, help="use only the first N scenes of each split")
    parser.add_argument("--seed", type=int, default=0, help="seed of the trees and the folds")


def measure(model: RiskModel, evidence: Evidence, mc_threshold: float) -> dict[str, Any]:
    """How the risk, confidence and MC find bad detections on one split."""
    # scikit-learn is a training extra: imported when the command runs, not for `mmrnet --help`.
    from model_export.risk.metrics import (
        auroc,
        bootstrap_auroc_gain,
        expected_calibration_error,
        flag_rates,
        reliability,
    )

    bad = evidence.bad
    risk = model.risk(evidence.features)
    confidence = -evidence.column("score")  # low confidence = risky
    mc = -evidence.column("mc_mask")
    baselines = {"confidence": auroc(bad, confidence), "mc_mask": auroc(bad, mc)}
    strongest = max(baselines, key=baselines.__getitem__)
    gain, lo, hi = bootstrap_auroc_gain(
        bad, risk, confidence if strongest == "confidence" else mc, evidence.image_ids
    )
    return {
        "detections": len(bad),
        "images": len(np.unique(evidence.image_ids)),
        "bad_share": float(bad.mean()),
        "auroc": {"risk": auroc(bad, risk), **baselines},
        "gain_over_best_baseline": {"baseline": strongest, "gain": gain, "ci95": [lo, hi]},
        "at_operating_point": flag_rates(bad, risk >= model.threshold),
        "mc_policy_at_threshold": {
            "mc_mask_threshold": mc_threshold,
            **flag_rates(bad, evidence.column("mc_mask") < mc_threshold),
        },
        "ece": expected_calibration_error(bad, risk),
        "reliability": reliability(bad, risk),
    }


def run(args: argparse.Namespace) -> int:
    from model_export.risk.fit import fit_risk
    from model_export.risk.metrics import flag_rates
    from service.inference.session import OnnxModel
    from service.settings import Settings

    # The evidence needs no verdicts: collect under the MC policy, which needs no risk model.
    settings = Settings(model_path=args.onnx, safety_policy="mc")
    model = OnnxModel(args.onnx, settings.intra_op_threads, settings.inter_op_threads)
    sha = file_sha256(args.onnx)
    fit_evidence = collect(model, args.fit, settings, args.limit)
    meta = {
        "model": args.onnx.name,
        "model_sha256": sha,
        "fit_split": str(args.fit),
        "rule": RULE.format(catch=args.catch, split=args.fit.name),
        "command": args.command_line,
        "score_threshold": settings.score_threshold,
    }
    risk_model, oof_risk = fit_risk(
        fit_evidence.features, fit_evidence.bad, fit_evidence.image_ids, args.catch, args.seed, meta
    )
    out = args.out or args.onnx.with_name(f"{args.onnx.stem}.risk.json")
    out.write_text(json.dumps(risk_model.to_json(), indent=1) + "\n")
    print(f"wrote {out} (operating point: risk >= {risk_model.threshold:.3f} is unsafe)")
    summary: dict[str, Any] = {
        "file": out.name,
        "sha256": file_sha256(out),
        "threshold": risk_model.threshold,
        "rule": meta["rule"],
        "command": args.command_line,
        "fit": {
            "split": str(args.fit),
            "detections": len(fit_evidence.bad),
            "bad_share": float(fit_evidence.bad.mean()),
            "out_of_fold_at_operating_point": flag_rates(
                fit_evidence.bad, oof_risk >= risk_model.threshold
            ),
        },
        "splits": {},
    }
    for split in args.report:
        evidence = collect(model, split, settings, args.limit)
        summary["splits"][split.name] = measure(risk_model, evidence, settings.mc_mask_threshold)
        s = summary["splits"][split.name]
        print(
            f"{split.name}: AUROC risk {s['auroc']['risk']:.3f} vs confidence "
            f"{s['auroc']['confidence']:.3f}, MC {s['auroc']['mc_mask']:.3f}; gain "
            f"{s['gain_over_best_baseline']['gain']:+.3f} "
            f"[{s['gain_over_best_baseline']['ci95'][0]:+.3f}, "
            f"{s['gain_over_best_baseline']['ci95'][1]:+.3f}]; flags "
            f"{s['at_operating_point']['bad_flagged']:.0%} of bad, "
            f"{s['at_operating_point']['good_flagged']:.0%} of good; ECE {s['ece']:.3f}"
        )
    if args.card:
        from model_export.card import write_card

        card = json.loads(args.card.read_text())
        card["pick_risk"] = summary
        write_card(card, args.card)
        print(f"recorded in {args.card} and its Markdown")
    return 0
