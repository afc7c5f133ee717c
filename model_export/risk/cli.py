"""``mmrnet fit-risk``: fit the pick-risk model of an exported model and measure it.

    mmrnet fit-risk --onnx models/mmrnet_default.onnx --fit data/val-novel \\
        --report data/test-novel data/test --card models/mmrnet_default.json

Fits on a split that is shifted from training (val-novel: other cameras, containers, light and
objects), with --fault-share of its scenes sent under a silent sensor fault (so the trees learn
what a quietly wrong modality looks like; two fault families are held out for the sweep), chooses
there the frame guard (the image mask MC below which 5% of its clean frames fall) and the
operating point by the rule "flag at least --catch of the bad detections, then as few good ones
as possible", writes ``<onnx stem>.risk.json`` beside the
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

from model_export.evaluation.metrics import CATCH
from model_export.risk.collect import Evidence, collect
from model_export.risk.silent_faults import HELD_OUT_OF_RISK_FIT, FaultMix
from service.dataplane.safety import risk_reasons
from service.inference.provenance import file_sha256
from service.perception.risk import FEATURES, RiskModel, risk_path_beside

RULE = (
    "a frame guard at the image mask MC below which {false_alarm:.0%} of {split}'s clean frames "
    "fall; then flag at least {catch:.0%} of bad detections on {split} ({faults:.0%} of its "
    "scenes under a silent fault), then as few good ones as possible"
)
# A share of faulted frames the trees learn from without outweighing the clean frames a cell
# mostly sends.
FAULT_SHARE = 0.3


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
    parser.add_argument(
        "--fault-share",
        type=float,
        default=FAULT_SHARE,
        help="share of the fit split's scenes sent under a silent sensor fault "
        f"(default {FAULT_SHARE}; never {', '.join(HELD_OUT_OF_RISK_FIT)})",
    )
    parser.add_argument("--limit", type=int, help="use only the first N scenes of each split")
    parser.add_argument("--seed", type=int, default=0, help="seed of the trees and the folds")


def policy_flags(model: RiskModel, x: np.ndarray, risk: np.ndarray) -> np.ndarray:
    """Which detections the risk policy marks unsafe (frame guard or risk), as the service does."""
    image_mc = x[:, FEATURES.index("image_mc_mask")]
    return np.array(
        [
            bool(risk_reasons(r, m, model.threshold, model.image_mc_threshold))
            for r, m in zip(risk, image_mc, strict=True)
        ],
        bool,
    )


def guarded_share(model: RiskModel, evidence: Evidence) -> float | None:
    """Share of a split's frames (with fused detections) that the frame guard stops."""
    from model_export.risk.fit import one_row_per_frame

    if model.image_mc_threshold is None:
        return None
    first = one_row_per_frame(evidence.image_ids)
    return float((evidence.column("image_mc_mask")[first] < model.image_mc_threshold).mean())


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
    unsafe = policy_flags(model, evidence.features, risk)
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
        "at_operating_point": flag_rates(bad, unsafe),
        "frames_guarded": guarded_share(model, evidence),
        "mc_policy_at_threshold": {
            "mc_mask_threshold": mc_threshold,
            **flag_rates(bad, evidence.column("mc_mask") < mc_threshold),
        },
        "ece": expected_calibration_error(bad, risk),
        "reliability": reliability(bad, risk),
    }


def run(args: argparse.Namespace) -> int:
    from model_export.risk.fit import FRAME_FALSE_ALARM, fit_risk
    from model_export.risk.metrics import flag_rates
    from service.inference.session import OnnxModel
    from service.settings import Settings

    # The evidence needs no verdicts: collect under the MC policy, which needs no risk model.
    settings = Settings(model_path=args.onnx, safety_policy="mc")
    model = OnnxModel(args.onnx, settings.intra_op_threads, settings.inter_op_threads)
    sha = file_sha256(args.onnx)
    faults = FaultMix(args.fault_share, args.seed)
    fit_evidence = collect(model, args.fit, settings, args.limit, faults=faults)
    meta = {
        "model": args.onnx.name,
        "model_sha256": sha,
        "fit_split": str(args.fit),
        "fit_faults": {"share": faults.share, "families": list(faults.families)},
        "rule": RULE.format(
            catch=args.catch,
            split=args.fit.name,
            faults=faults.share,
            false_alarm=FRAME_FALSE_ALARM,
        ),
        "command": args.command_line,
        "score_threshold": settings.score_threshold,
    }
    risk_model, oof_risk = fit_risk(
        fit_evidence.features,
        fit_evidence.bad,
        fit_evidence.image_ids,
        args.catch,
        args.seed,
        meta,
        clean=~fit_evidence.faulted,
    )
    oof_unsafe = policy_flags(risk_model, fit_evidence.features, oof_risk)
    out = args.out or risk_path_beside(args.onnx)
    out.write_text(json.dumps(risk_model.to_json(), indent=1) + "\n")
    print(
        f"wrote {out} (unsafe: risk >= {risk_model.threshold:.3f}, or a frame with image mask MC "
        f"< {risk_model.image_mc_threshold:.3f})"
    )
    summary: dict[str, Any] = {
        "file": out.name,
        "sha256": file_sha256(out),
        "threshold": risk_model.threshold,
        "image_mc_threshold": risk_model.image_mc_threshold,
        "rule": meta["rule"],
        "command": args.command_line,
        "fit": {
            "split": str(args.fit),
            "faults": meta["fit_faults"],
            "detections": len(fit_evidence.bad),
            "bad_share": float(fit_evidence.bad.mean()),
            "out_of_fold_at_operating_point": {
                frames: flag_rates(fit_evidence.bad[rows], oof_unsafe[rows])
                for frames, rows in (
                    ("all", np.ones(len(oof_risk), bool)),
                    ("clean", ~fit_evidence.faulted),
                    ("faulted", fit_evidence.faulted),
                )
                if rows.any()
            },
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
        from model_export.export.card import write_card

        card = json.loads(args.card.read_text())
        card["pick_risk"] = summary
        write_card(card, args.card)
        print(f"recorded in {args.card} and its Markdown")
    return 0
