"""``mmrnet fault-sweep``: silent sensor faults through the service's dataplane, measured.

    mmrnet fault-sweep --onnx models/mmrnet_default.onnx --data data/test-novel --limit 60 \\
        --out docs/study/silent_faults

Every scene is sent clean and under each silent fault (``silent_faults.SILENT_FAULTS``) at each
severity, as PNG bytes through ``run_segment``, so the health check, MC, risk and pick-safety
verdicts are the service's own. Per fault and severity it measures: how often the health check
caught it anyway, fused mask AP, how many bad detections pick_safe still passes and how many
good ones it blocks (under the risk policy and under the MC policy), and how well image-level MC
(overall and the faulted modality's S_m) separates faulted frames from clean ones (AUROC),
against mean detection confidence doing the same.
Writes OUT.json, OUT.md and OUT.png.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from model_export.evaluation.metrics import GOOD_IOU
from model_export.risk.collect import best_ious
from model_export.risk.report import auroc_or_chance, render_sweep
from model_export.risk.silent_faults import HELD_OUT_OF_RISK_FIT, SILENT_FAULTS, scene_bytes
from service.contract import Condition, Modality
from service.dataplane.model import SegmentationModel
from service.dataplane.result import SegmentParams, SegmentResult
from service.dataplane.safety import PickPolicy, decide_safety
from service.dataplane.segment import pick_policy, run_segment
from service.perception.risk import RiskModel
from service.settings import Settings

POLICIES = ("risk", "mc")  # both safety policies, whichever the service defaults to
# What "MC separates a fault" means: at the family's strongest severity, image MC or the faulted
# modality's S_m tells faulted frames from clean ones with an AUROC this far above mean
# confidence (the bar of the silent-fault issue).
SEPARATES = 0.10
# A fault that costs less fused mask AP than this at its strongest leaves the masks nearly as
# they were: there is little for the passes to disagree on, and little harm in passing it.
HARMLESS_AP = 3.0


def frame_record(
    result: SegmentResult, truth: list[dict], policies: Mapping[str, PickPolicy]
) -> dict[str, Any]:
    """What one answer says about its frame and its objects, judged by each policy as the
    service's ``decide_safety`` would (``result.policy`` is only the one it was served with)."""
    fused = result.mode is Condition.FUSED and result.mc is not None
    iou = best_ious(result, truth)
    bad = iou < GOOD_IOU
    scores = np.array([o.score for o in result.objects])
    image_mc = result.mc.mask.image_mc if result.mc is not None else None
    record: dict[str, Any] = {
        "fused": fused,
        "mean_confidence": float(scores.mean()) if len(scores) else 0.0,
        "objects": len(scores),
        "bad": int(bad.sum()),
        "good": int((~bad).sum()),
        "coco": [
            {"score": o.score, "segmentation": o.rle, "category_id": 1} for o in result.objects
        ],
    }
    for name, policy in policies.items():
        unsafe = np.array(
            [
                bool(decide_safety(result.mode, o.score, o.mc, policy, o.risk, image_mc))
                for o in result.objects
            ],
            bool,
        )
        # The price of a verdict beside its catch: a policy that blocks all passes no bad one.
        record[f"bad_passed_{name}"] = int((~unsafe & bad).sum())
        record[f"good_blocked_{name}"] = int((unsafe & ~bad).sum())
    if result.rgb_sharpness is not None:
        record["rgb_sharpness"] = result.rgb_sharpness
    if fused and result.mc is not None:
        mask = result.mc.mask
        record["image_mc"] = mask.image_mc if mask.image_mc is not None else 0.0
        for m in Modality:
            value = mask.modality_mc.get(m)
            record[f"s_{m.value}"] = value if value is not None else 0.0
    return record


def mask_ap(root: Path, image_ids: list[int], records: list[dict[str, Any]]) -> float:
    """COCO mask AP (x100) of the records' detections against the split's ground truth."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(root / "annotations.json"))
        results = [
            {**det, "image_id": image_id}
            for image_id, record in zip(image_ids, records, strict=True)
            for det in record["coco"]
        ]
        if not results:
            return 0.0
        evaluation = COCOeval(gt, gt.loadRes(results), "segm")
        evaluation.params.imgIds = image_ids
        evaluation.evaluate()
        evaluation.accumulate()
        evaluation.summarize()
    return float(evaluation.stats[0] * 100)


def separation(clean: list[dict], faulted: list[dict], key: str) -> float | None:
    """AUROC of a low ``key`` for telling faulted frames from clean ones (both fused)."""
    from sklearn.metrics import roc_auc_score

    pairs = [(0, r[key]) for r in clean if key in r] + [(1, r[key]) for r in faulted if key in r]
    labels = [p[0] for p in pairs]
    if len(set(labels)) < 2:
        return None
    return float(roc_auc_score(labels, [-p[1] for p in pairs]))


def summarise(
    root: Path,
    ids: list[int],
    clean: list[dict],
    faulted: list[dict],
    m: Modality,
    policies: Iterable[str],
) -> dict[str, Any]:
    """One fault at one severity (or the clean frames); ``policies``: those the frames were
    judged by (``frame_record``)."""
    bad = sum(r["bad"] for r in faulted)
    good = sum(r["good"] for r in faulted)
    fused = [r for r in faulted if r["fused"]]
    return {
        "caught_by_health": 1.0 - len(fused) / max(len(faulted), 1),
        "mask_ap": mask_ap(root, ids, faulted),
        "bad_detections": bad,
        **{
            f"{kind}_{policy}": sum(r[f"{kind}_{policy}"] for r in faulted) / max(total, 1)
            for policy in policies
            for kind, total in (("bad_passed", bad), ("good_blocked", good))
        },
        "auroc_image_mc": separation(clean, fused, "image_mc"),
        "auroc_modality_mc": separation(clean, fused, f"s_{m.value}"),
        "auroc_confidence": separation([r for r in clean if r["fused"]], fused, "mean_confidence"),
        # Not MC: the frame's own edge sharpness (every frame with usable RGB).
        "auroc_rgb_sharpness": separation(clean, faulted, "rgb_sharpness"),
    }


def verdict(family: Mapping[str, Any], clean_ap: float) -> dict[str, Any]:
    """Whether MC separates one fault family, judged at its strongest (last) severity:
    ``separated``, ``harmless`` (not separated, but it costs < ``HARMLESS_AP`` mask AP) or
    ``missed`` (it costs the masks and MC does not see it)."""
    severity, r = list(family["severities"].items())[-1]
    auroc = functools.partial(auroc_or_chance, r)
    signals = {"image MC": auroc("auroc_image_mc"), "S_m": auroc("auroc_modality_mc")}
    signal = max(signals, key=signals.__getitem__)
    margin = signals[signal] - auroc("auroc_confidence")
    ap_cost = clean_ap - r["mask_ap"]
    harm = "harmless" if ap_cost < HARMLESS_AP else "missed"
    kind = "separated" if margin >= SEPARATES else harm
    return {
        "kind": kind,
        "severity": severity,
        "signal": signal,
        "auroc_modality_mc": r["auroc_modality_mc"],
        "margin_over_confidence": margin,
        "mask_ap_cost": ap_cost,
    }


def sweep(
    model: SegmentationModel,
    risk: RiskModel | None,
    root: Path,
    settings: Settings,
    limit: int | None,
    seed: int,
) -> dict[str, Any]:
    from tqdm import tqdm

    from model_export.data.dataset import BinPickingDataset

    dataset = BinPickingDataset(root, limit=limit)
    params = SegmentParams.defaults(settings, model.info.score_threshold)
    served = pick_policy(params, settings, risk)
    policies = {
        p: replace(served, safety_policy=p) for p in POLICIES if p == "mc" or risk is not None
    }
    truth: dict[int, list[dict]] = dataset.annotations
    ids = [im["id"] for im in dataset.images]
    records: dict[tuple[str, float], list[dict]] = defaultdict(list)
    jobs = [("clean", 0.0)] + [(f.name, s) for f in SILENT_FAULTS.values() for s in f.severities]
    for index in tqdm(range(len(dataset)), desc="fault sweep"):
        raw = dataset.load_raw(index)
        for name, severity in jobs:
            rng = np.random.default_rng((seed, index, jobs.index((name, severity))))
            scene = raw if name == "clean" else SILENT_FAULTS[name].apply(raw, rng, severity)
            result = run_segment(
                model, settings, params, *scene_bytes(scene), f"sweep-{index}", risk
            )
            records[(name, severity)].append(frame_record(result, truth[ids[index]], policies))
    clean = records[("clean", 0.0)]
    out: dict[str, Any] = {
        "data": str(root),
        "scenes": len(dataset),
        # Clean against clean: no AUROC to speak of.
        "clean": summarise(root, ids, clean, clean, Modality.RGB, policies)
        | dict.fromkeys(
            ("auroc_image_mc", "auroc_modality_mc", "auroc_confidence", "auroc_rgb_sharpness")
        ),
        "verdict_rule": {"separates": SEPARATES, "harmless_ap": HARMLESS_AP},
        "faults": {},
    }
    for fault in SILENT_FAULTS.values():
        family: dict[str, Any] = {
            "modality": fault.modality.value,
            "in_risk_fit": fault.name not in HELD_OUT_OF_RISK_FIT,
            "note": fault.note,
            "severities": {
                fault.description.format(s=s): summarise(
                    root, ids, clean, records[(fault.name, s)], fault.modality, policies
                )
                for s in fault.severities
            },
        }
        family["verdict"] = verdict(family, out["clean"]["mask_ap"])
        out["faults"][fault.name] = family
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--onnx", required=True, type=Path, help="the exported model")
    parser.add_argument("--data", required=True, type=Path, help="a split (mmrnet sim layout)")
    parser.add_argument("--out", required=True, type=Path, help="OUT.json, OUT.md, OUT.png")
    parser.add_argument("--limit", type=int, default=60, help="scenes to use")
    parser.add_argument("--seed", type=int, default=0, help="seed of the faults' random draws")


def run(args: argparse.Namespace) -> int:
    from service.inference.provenance import file_sha256, load_risk_model
    from service.inference.session import OnnxModel

    settings = Settings(model_path=args.onnx)
    model = OnnxModel(args.onnx, settings.intra_op_threads, settings.inter_op_threads)
    risk = load_risk_model(settings, file_sha256(args.onnx))
    result = sweep(model, risk, args.data, settings, args.limit, args.seed)
    result["command"] = args.command_line
    result["safety_policy"] = settings.safety_policy
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    render_sweep(result, args.out)
    print(f"wrote {args.out}.json, .md and .png")
    return 0
