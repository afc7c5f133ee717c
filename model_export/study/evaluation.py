"""What the study measures on each checkpoint (torch): AP and MC per split, and for the bundled
model the reliability of MC, the sensor-fault sweep and the gate maps.

Detections, MC and the health -> condition decision go through the service's own data plane
(``service.dataplane``), as in ``model_export.evaluation.metrics``.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model_export.checkpoint.load import load_checkpoint
from model_export.checkpoint.meta import RunInfo
from model_export.common.conditions import unimodal
from model_export.data.dataset import BinPickingDataset, letterbox_scene, model_depth
from model_export.evaluation.metrics import (
    ALL_DETECTIONS,
    CATCH,
    GOOD_IOU,
    SHIFTED_VAL,
    DetectionRecord,
    Predictor,
    coco_ap,
    coco_results,
    evaluate_split,
    presence_of,
)
from model_export.evaluation.predict import TorchPredictor
from model_export.model import MMRNet
from model_export.study.faults import FAULTS, apply_fault
from model_export.study.options import StudyOptions
from model_export.study.result import (
    Count,
    FaultResult,
    FaultRun,
    GateMap,
    GateMeans,
    Gates,
    Reliability,
    SplitSummary,
    Thresholds,
    VariantResult,
)
from model_export.study.statistics import (
    THRESHOLD_STEP,
    choose_threshold,
    flag_stats,
    reliability,
)
from model_export.study.variants import (
    BUNDLED,
    REPORTED,
    SPLITS,
    TABLE_B_CONDITIONS,
    VARIANTS,
)
from service.contract import MODALITIES, Condition, Modality
from service.dataplane.conditions import decide_condition, depth_refused
from service.dataplane.errors import NoUsableModalityError
from service.dataplane.postprocess import consistency, detections_at
from service.perception.preprocess import normalize_rgb
from service.perception.sensor_health import check_depth, check_rgb


@dataclass
class BundledMeasurements:
    """What only the bundled model is measured for."""

    reliability: Reliability
    faults: dict[str, FaultResult] | None = None
    fault_scenes: int | None = None
    gates: Gates | None = None
    gate_maps: list[GateMap] = field(default_factory=list)


def evaluate_variant(
    key: str, path: Path, options: StudyOptions
) -> tuple[VariantResult, BundledMeasurements | None]:
    """Evaluate one checkpoint on its splits; the bundled model also gets reliability, faults
    and gate maps."""
    t0 = time.monotonic()
    model, meta = load_checkpoint(path)
    info = RunInfo.from_meta(path, meta)
    expected = VARIANTS[key]
    warnings = []
    if info.variant != expected.variant:
        warnings.append(f"checkpoint variant is {info.variant!r}, expected {expected.variant!r}")
    de = info.dynamic_ensemble
    if de is not None and expected.variant == "gated" and bool(de) != expected.dynamic_ensemble:
        warnings.append(f"trained with dynamic_ensemble={de}, expected {expected.dynamic_ensemble}")
    predictor = TorchPredictor(model)
    size = (model.config.input_height, model.config.input_width)
    summaries: dict[str, SplitSummary] = {}
    records: dict[str, list[DetectionRecord]] = {}
    for split in SPLITS if key == BUNDLED else ("test", "test-novel"):
        root = options.split_root(split)
        if root is None:
            continue
        dataset = BinPickingDataset(root, size, limit=options.split_limit(split))
        ev = evaluate_split(predictor, dataset, split, options.score_threshold)
        summaries[split], records[split] = ev.summary, ev.detections
    result = VariantResult(info, warnings, summaries)
    bundled = measure_bundled(model, predictor, records, options) if key == BUNDLED else None
    result.eval_wall_s = time.monotonic() - t0
    return result, bundled


def measure_bundled(
    model: MMRNet,
    predictor: Predictor,
    records: dict[str, list[DetectionRecord]],
    options: StudyOptions,
) -> BundledMeasurements:
    """Reliability and threshold, the fault sweep (test subset) and the gate maps."""
    out = BundledMeasurements(reliability_section(records))
    size = (model.config.input_height, model.config.input_width)
    test_root = options.split_root("test")
    if test_root is not None and options.fault_scenes > 0:
        dataset = BinPickingDataset(test_root, size, limit=options.fault_scenes)
        out.fault_scenes = len(dataset)
        out.faults = evaluate_faults(
            predictor,
            dataset,
            ["none", *FAULTS],
            options.score_threshold,
            out.reliability.threshold.mc_mask,
            options.seed or 0,
        )
    if test_root is not None and model.config.variant == "gated":
        dataset = BinPickingDataset(test_root, size, limit=options.gate_scenes)
        out.gate_maps = gate_maps(model, dataset, options.gate_scenes)
        out.gates = Gates(gate_summary(out.gate_maps), len(out.gate_maps))
    return out


# The signals a threshold is chosen for (Thresholds' fields) -> the DetectionRecord field read.
SIGNALS = {"mc_mask": "mc_mask", "confidence": "score"}


def reliability_section(records: dict[str, list[DetectionRecord]]) -> Reliability:
    """Reliability on the reported splits, the thresholds chosen on the shifted validation split
    (as the pick risk's operating point is: one rule), and what they flag where reported."""
    out = Reliability(
        rule=(
            f"the lowest MC-mask threshold t (step {THRESHOLD_STEP}) for which 'MC mask < t' "
            f"flags at least {CATCH:.0%} of the bad fused detections on {SHIFTED_VAL}, the "
            f"validation split shifted from training (bad: best mask IoU with ground truth "
            f"< {GOOD_IOU})"
        ),
        by_split={s: reliability(records[s]) for s in REPORTED if s in records},
    )
    chosen_on = records.get(SHIFTED_VAL, [])
    if chosen_on:
        bad = np.array([r.bad for r in chosen_on])
        out.chosen_on = Count(len(chosen_on), int(bad.sum()))
        out.threshold = Thresholds(
            **{
                signal: choose_threshold([getattr(r, field) for r in chosen_on], bad)
                for signal, field in SIGNALS.items()
            }
        )
    for split in REPORTED:
        if not records.get(split):
            continue
        bad = np.array([r.bad for r in records[split]])
        out.flags[split] = {
            signal: flag_stats(
                np.array([getattr(r, field) for r in records[split]]),
                bad,
                getattr(out.threshold, signal),
            )
            for signal, field in SIGNALS.items()
        }
    return out


@dataclass(frozen=True)
class _ObjectMC:
    image_id: int
    box: float
    mask: float


@dataclass
class _FaultTally:
    """One (fault, health check on/off) cell of the sweep, while it runs."""

    results: list[dict] = field(default_factory=list)
    objects: list[_ObjectMC] = field(default_factory=list)
    modes: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    reasons: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def run(self, dataset: BinPickingDataset, mc_threshold: float | None) -> FaultRun:
        mc_mask = np.array([o.mask for o in self.objects])
        flagged = None
        if mc_threshold is not None and len(mc_mask):
            flagged = float((mc_mask < mc_threshold).mean())
        return FaultRun(
            ap=coco_ap(dataset, self.results),
            image_mc_box=image_mc(self.objects, "box"),
            image_mc_mask=image_mc(self.objects, "mask"),
            modes=dict(self.modes),
            health_failures=dict(self.reasons),
            mc_scored_objects=len(self.objects),
            flagged_below_mc_threshold=flagged,
        )


def image_mc(objects: list[_ObjectMC], kind: str) -> float | None:
    """Image-level MC (mean over images of the mean object MC), as ``evaluate_split``."""
    by_image: dict[int, list[float]] = defaultdict(list)
    for o in objects:
        by_image[o.image_id].append(getattr(o, kind))
    return float(np.mean([np.mean(v) for v in by_image.values()])) if by_image else None


def evaluate_faults(
    predictor: Predictor,
    dataset: BinPickingDataset,
    faults: list[str],
    score_threshold: float,
    mc_threshold: float | None,
    seed: int,
) -> dict[str, FaultResult]:
    """AP and MC of one model under each fault, with the service's health check on and off.

    Health on: ``check_rgb`` / ``check_depth`` (the dataset's thresholds: the model's depth
    limits, default RGB ones) on the faulted raw frame and a depth map that preprocessing
    refuses decide the condition, by the service's ``decide_condition``; an absent modality is
    zeroed with presence 0; no usable modality = no detections (the service answers 422).
    Health off: presence is always [1, 1]. Scenes are letterboxed as the service does uploads.
    """
    from tqdm import tqdm

    thresholds, prep = dataset.health, dataset.preprocessing
    tally = {(f, h): _FaultTally() for f in faults for h in ("on", "off")}
    raws = [dataset.load_raw(i) for i in range(len(dataset))]
    jobs = [(f, i) for f in faults for i in range(len(dataset))]
    for fault, index in tqdm(jobs, desc="faults"):
        image_id = dataset.images[index]["id"]
        rng = np.random.default_rng((seed, index, faults.index(fault)))
        scene = apply_fault(raws[index], fault, rng)
        health = {
            Modality.RGB: check_rgb(scene.rgb, thresholds),
            Modality.DEPTH: check_depth(scene.depth_m, prep.depth_range, thresholds),
        }
        letterbox = dataset.letterbox(index)
        small = letterbox_scene(scene, letterbox, prep)
        rgb_in = normalize_rgb(small.rgb, prep.rgb_mean, prep.rgb_std)
        depth, usable = model_depth(small.depth_m, letterbox, prep)
        depth_in = depth[None]
        verdicts = dict(health)
        if health[Modality.DEPTH].ok and not usable:
            verdicts[Modality.DEPTH] = depth_refused()
        both = predictor(rgb_in, depth_in, presence_of(Condition.FUSED))
        for state in ("off", "on"):
            t = tally[(fault, state)]
            condition = Condition.FUSED
            if state == "on":
                for m, h in verdicts.items():
                    if not h.ok:
                        t.reasons[f"{m}:{h.reason}"] += 1
                try:
                    condition = decide_condition(health, depth_usable=usable)
                except NoUsableModalityError:
                    t.modes["rejected"] += 1
                    continue
            prediction = both
            if condition is not Condition.FUSED:
                present = condition.modalities
                rgb_x = rgb_in if Modality.RGB in present else np.zeros_like(rgb_in)
                depth_x = depth_in if Modality.DEPTH in present else np.zeros_like(depth_in)
                prediction = predictor(rgb_x, depth_x, presence_of(condition))
            t.modes[condition] += 1
            fused = prediction.passes[Condition.FUSED]
            every = detections_at(fused, ALL_DETECTIONS, letterbox)
            t.results.extend(coco_results(image_id, every))
            if condition is not Condition.FUSED:
                continue  # the service scores MC only with both modalities
            kept = {
                c: detections_at(p, score_threshold, letterbox)
                for c, p in prediction.passes.items()
            }
            mc = consistency(kept[Condition.FUSED], {m: kept[unimodal(m)] for m in MODALITIES})
            t.objects += [
                _ObjectMC(image_id, float(mc.box.object_mc[k]), float(mc.mask.object_mc[k]))
                for k in range(len(kept[Condition.FUSED]))
            ]
    return {
        f: FaultResult(on=tally[(f, "on")].run(dataset, mc_threshold),
                       off=tally[(f, "off")].run(dataset, mc_threshold))
        for f in faults
    }  # fmt: skip


def gate_maps(model: MMRNet, dataset: BinPickingDataset, scenes: int) -> list[GateMap]:
    """Fused-pass gate weights [2, h, w] of the first scenes under every input condition."""
    predictor = TorchPredictor(model, conditions=(Condition.FUSED,))
    out = []
    for index in range(min(scenes, len(dataset))):
        sample = dataset[index]
        gates = {}
        for condition in TABLE_B_CONDITIONS:
            presence = presence_of(condition)
            rgb, depth = sample.rgb * presence[0], sample.depth * presence[1]
            gates[condition] = predictor(rgb, depth, presence).gate_weights
        raw = dataset.load_raw(index)
        out.append(GateMap(sample.image_id, raw.rgb, sample.depth[0], gates))
    return out


def gate_summary(maps: list[GateMap]) -> dict[Condition, GateMeans]:
    """Mean RGB and depth gate weight per condition over the scenes."""
    out = {}
    for condition in TABLE_B_CONDITIONS:
        gates = [m.gates[condition] for m in maps if m.gates[condition] is not None]
        if gates:
            out[condition] = GateMeans(
                rgb=float(np.mean([g[0].mean() for g in gates])),
                depth=float(np.mean([g[1].mean() for g in gates])),
            )
    return out
