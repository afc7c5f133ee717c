"""Reproduce the paper's study (Tables 1-5, Figure 1) on this project's data, from checkpoints.

Finds a checkpoint per variant (``--runs DIR/VARIANT/last.pt`` or ``--checkpoint V=PATH``),
trains the missing comparison variants with ``--train`` (the same ``mmrnet train`` code, data,
schedule and seed), evaluates what exists and writes a Markdown report, JSON and figures. Every
number in the report is measured here; missing variants are reported as "not trained".

Tables A and B compare runs of one common schedule (``gated`` is the method); the bundled
service model ``default`` has its own, longer schedule, so it is an extra, labelled row there and
the model of Table C, the reliability analysis, the threshold, the faults and the gate maps::

    mmrnet study --train --runs runs/study --checkpoint default=runs/default/bundled_step6000.pt \
        --train-steps 1000 --data-root data --out docs/study --limit 100 --train-scenes 100 \
        --fault-scenes 25 --threads 2

``default`` is the bundled model's checkpoint, trained by the command recorded in
models/mmrnet_default.json; ``--train`` never trains it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model_export.evaluate import CONDITION_PRESENCE, CONDITIONS, GOOD_IOU

SPLITS = ("train", "val", "test", "test-novel")
TARGET_BAD_RECALL = 0.8  # the pick-unsafe MC threshold must flag this share of bad detections
THRESHOLD_STEP = 0.01
BUSY_RUN_S = 900  # a checkpoint newer than this may belong to a running job: do not resume it
MIN_BAD_FOR_CLAIMS = 20  # fewer bad detections than this: AUROC and threshold are indicative


@dataclass(frozen=True)
class Variant:
    """One model of the study and how ``mmrnet train`` makes it."""

    key: str
    label: str
    paper_name: str
    train_args: tuple[str, ...]
    variant: str
    dynamic_ensemble: bool


VARIANTS: dict[str, Variant] = {
    v.key: v
    for v in (
        Variant("rgb", "RGB only", "Baseline-RGB", ("--variant", "rgb"), "rgb", False),
        Variant("depth", "depth only", "Baseline-Depth", ("--variant", "depth"), "depth", False),
        Variant(
            "concat",
            "concat fusion (UOAIS-style)",
            "Baseline-Fusion",
            ("--variant", "concat", "--no-dynamic-ensemble"),
            "concat",
            False,
        ),
        Variant(
            "gated_nodel",
            "gated (MSG) fusion",
            "MSG Fusion",
            ("--variant", "gated", "--no-dynamic-ensemble"),
            "gated",
            False,
        ),
        Variant(
            "gated",
            "gated + dynamic ensemble",
            "MSG Fusion + dynamic ensemble",
            ("--variant", "gated"),
            "gated",
            True,
        ),
        Variant(
            "default",
            "bundled service model (gated + dynamic ensemble, its own longer schedule)",
            "MSG Fusion + dynamic ensemble",
            (),  # never trained by the study: its model card has the command
            "gated",
            True,
        ),
    )
}
# The bundled service model: trained by the command in its model card, never by --train, and
# not on the comparison schedule, so Tables A/B show it only as an extra, labelled row.
BUNDLED = "default"
BUNDLED_CARD = "models/mmrnet_default.json"
TABLE_A = ("rgb", "depth", "concat", "gated_nodel", "gated")
TABLE_B = ("concat", "gated_nodel", "gated")
# --train copies the schedule of the first of these that exists (never the bundled model's)
SCHEDULE_REFERENCE = ("gated", "gated_nodel", "concat", "rgb", "depth")

# Reference values from ../shared/paper/mmrnet.tex (MetaGraspNet real data), shown beside ours.
PAPER = {
    "table1": {  # class-agnostic (box AP, mask AP) on test and test-novel
        "rgb": {"test": (83.6, 78.9), "test-novel": (29.7, 32.7)},
        "depth": {"test": (77.2, 72.0), "test-novel": (32.3, 32.1)},
        "concat": {"test": (82.8, 78.8), "test-novel": (28.7, 33.1)},
        "gated_nodel": {"test": (84.5, 80.3), "test-novel": (30.8, 35.0)},
    },
    "table2": {  # box AP, box MC, mask AP, mask MC, RGB off box/mask AP, depth off box/mask AP
        "concat": (82.8, 43.0, 78.8, 41.0, 0.0, 0.0, 75.2, 68.6),
        "gated_nodel": (84.5, 39.1, 80.3, 36.7, 0.6, 0.3, 78.1, 74.3),
        "gated": (84.9, 82.9, 80.2, 84.7, 76.6, 69.6, 84.0, 79.3),
    },
    "table3": {"train": (91.4, 92.7), "test": (82.9, 84.7), "test-novel": (73.4, 73.7)},
}


# -- reliability statistics (numpy only) -------------------------------------------------------
def average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``values``, ties sharing their average rank."""
    values = np.asarray(values, dtype=np.float64)
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + 1 + ends) / 2.0)[inverse]


def auroc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for finding ``positive`` (Mann-Whitney U).

    Ties count one half. None when either class is empty.
    """
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = average_ranks(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def bootstrap_auroc_diff(
    a: np.ndarray, b: np.ndarray, positive: np.ndarray, n: int = 500, seed: int = 0
) -> tuple[float, float] | None:
    """95% bootstrap interval of auroc(a) - auroc(b) over resampled detections."""
    rng = np.random.default_rng(seed)
    positive = np.asarray(positive, dtype=bool)
    diffs = []
    for _ in range(n):
        idx = rng.integers(0, len(positive), len(positive))
        ra, rb = auroc(a[idx], positive[idx]), auroc(b[idx], positive[idx])
        if ra is not None and rb is not None:
            diffs.append(ra - rb)
    if len(diffs) < n // 2:
        return None
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return float(lo), float(hi)


def risk_coverage(trust: np.ndarray, bad: np.ndarray) -> dict[str, list[float]]:
    """Keep detections with ``trust >= t`` for every distinct t (most trusted first).

    Returns ascending ``coverage`` (kept fraction), ``risk`` (bad share of the kept ones) and
    the ``threshold`` giving each point.
    """
    trust = np.asarray(trust, dtype=np.float64)
    bad = np.asarray(bad, dtype=bool)
    if len(trust) == 0:
        return {"coverage": [], "risk": [], "threshold": []}
    order = np.argsort(-trust, kind="stable")
    s, b = trust[order], bad[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]
    kept = last + 1
    return {
        "coverage": (kept / len(s)).tolist(),
        "risk": (np.cumsum(b)[last] / kept).tolist(),
        "threshold": s[last].tolist(),
    }


def area_under_risk_coverage(curve: dict[str, list[float]]) -> float | None:
    """Step integral of risk over coverage (lower is better)."""
    if not curve["coverage"]:
        return None
    cov = np.r_[0.0, curve["coverage"]]
    return float(np.sum(np.diff(cov) * np.asarray(curve["risk"])))


def reliability_bins(signal: np.ndarray, good: np.ndarray, bins: int = 10) -> list[dict]:
    """Per bin of ``signal`` in [0, 1]: count, mean signal and observed share of good ones."""
    signal = np.clip(np.asarray(signal, dtype=np.float64), 0.0, 1.0)
    good = np.asarray(good, dtype=bool)
    index = np.minimum((signal * bins).astype(int), bins - 1)
    out = []
    for i in range(bins):
        sel = index == i
        out.append(
            {
                "lo": i / bins,
                "hi": (i + 1) / bins,
                "count": int(sel.sum()),
                "mean_signal": float(signal[sel].mean()) if sel.any() else None,
                "good_rate": float(good[sel].mean()) if sel.any() else None,
            }
        )
    return out


def choose_threshold(
    values: np.ndarray,
    bad: np.ndarray,
    target: float = TARGET_BAD_RECALL,
    step: float = THRESHOLD_STEP,
) -> float | None:
    """The lowest threshold t on a ``step`` grid in [0, 1] for which ``values < t`` flags at
    least ``target`` of the bad detections (the service flags MC below its threshold).

    None when there is no bad detection or no t <= 1 reaches the target.
    """
    values = np.asarray(values, dtype=np.float64)
    bad_values = values[np.asarray(bad, dtype=bool)]
    if len(bad_values) == 0:
        return None
    for t in np.round(np.arange(0.0, 1.0 + step / 2, step), 6):
        if float((bad_values < t).mean()) >= target - 1e-12:
            return float(t)
    return None


def flag_stats(values: np.ndarray, bad: np.ndarray, threshold: float | None) -> dict[str, Any]:
    """Share of bad detections caught and of good ones lost when flagging ``values < t``."""
    values = np.asarray(values, dtype=np.float64)
    bad = np.asarray(bad, dtype=bool)
    if threshold is None:
        return {"threshold": None, "bad_caught": None, "good_lost": None, "flagged": None}
    flagged = values < threshold
    return {
        "threshold": threshold,
        "bad": int(bad.sum()),
        "good": int((~bad).sum()),
        "bad_caught": float(flagged[bad].mean()) if bad.any() else None,
        "good_lost": float(flagged[~bad].mean()) if (~bad).any() else None,
        "flagged": float(flagged.mean()) if len(flagged) else None,
    }


def reliability(records: list[dict[str, Any]]) -> dict[str, Any]:
    """AUROC, risk-coverage and reliability bins of MC and confidence on fused detections."""
    mc = np.array([r["mc_mask"] for r in records], np.float64)
    mc_box = np.array([r["mc_box"] for r in records], np.float64)
    conf = np.array([r["score"] for r in records], np.float64)
    bad = np.array([r["gt_iou"] < GOOD_IOU for r in records], bool)
    curves = {"mc_mask": risk_coverage(mc, bad), "confidence": risk_coverage(conf, bad)}
    return {
        "detections": len(records),
        "bad": int(bad.sum()),
        "auroc": {
            "mc_mask": auroc(1 - mc, bad),
            "mc_box": auroc(1 - mc_box, bad),
            "confidence": auroc(1 - conf, bad),
        },
        "auroc_diff_ci": bootstrap_auroc_diff(1 - mc, 1 - conf, bad) if len(bad) > 1 else None,
        "risk_coverage": {k: _thin(c) for k, c in curves.items()},
        "aurc": {k: area_under_risk_coverage(c) for k, c in curves.items()},
        "bins": {"mc_mask": reliability_bins(mc, ~bad), "confidence": reliability_bins(conf, ~bad)},
    }


def _thin(curve: dict[str, list[float]], points: int = 300) -> dict[str, list[float]]:
    n = len(curve["coverage"])
    if n <= points:
        return curve
    idx = np.unique(np.linspace(0, n - 1, points).round().astype(int))
    return {k: [v[i] for i in idx] for k, v in curve.items()}


# -- checkpoints and training --------------------------------------------------------------------
def read_meta(path: Path) -> dict[str, Any]:
    """Checkpoint metadata (no weights): step, elapsed_s, hardware, settings, config."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=False)
    return {k: v for k, v in state.items() if k not in ("model", "optimizer")}


def checkpoint_info(path: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """What the report says about one training run."""
    settings = meta.get("settings", {})
    steps = settings.get("steps")
    budget = settings.get("time_budget_s")
    step, elapsed = meta.get("step", 0), meta.get("elapsed_s", 0.0)
    complete = bool((steps and step >= steps) or (budget and elapsed >= budget))
    return {
        "path": str(path),
        "variant": meta.get("config", {}).get("variant"),
        "dynamic_ensemble": settings.get("dynamic_ensemble"),
        "step": step,
        "steps": steps,
        "elapsed_s": elapsed,
        "time_budget_s": budget,
        "hardware": meta.get("hardware"),
        "command": settings.get("command"),
        "profile": settings.get("profile"),
        "size": settings.get("size"),
        "seed": settings.get("seed"),
        "complete": complete,
    }


def find_checkpoints(args: argparse.Namespace) -> dict[str, Path | None]:
    """variant key -> last.pt path (explicit --checkpoint first, then --runs/KEY/last.pt)."""
    explicit: dict[str, Path] = {}
    for item in args.checkpoint or []:
        key, sep, path = item.partition("=")
        if not sep or key not in VARIANTS:
            raise SystemExit(f"--checkpoint expects VARIANT=PATH with VARIANT in {list(VARIANTS)}")
        explicit[key] = Path(path)
    found: dict[str, Path | None] = {}
    for key in args.variants:
        path = explicit.get(key) or (args.runs / key / "last.pt" if args.runs else None)
        found[key] = path if path is not None and path.is_file() else None
        if key in explicit and found[key] is None:
            raise SystemExit(f"--checkpoint {key}={explicit[key]}: no such file")
    return found


def training_argv(
    key: str, args: argparse.Namespace, reference: dict[str, Any] | None
) -> list[str]:
    """The ``mmrnet train`` arguments for a variant: the schedule of ``reference`` (settings of
    an existing run, so all variants share it) unless the study's --train-* options say
    otherwise."""
    ref = reference or {}
    profile = args.train_profile or ref.get("profile") or "cpu"
    size = ref.get("size") or (240, 320)
    argv = ["train", "--data", str(args.data_root / "train"), "--out", str(args.runs / key)]
    if (args.data_root / "val" / "annotations.json").is_file():
        argv += ["--val", str(args.data_root / "val")]
    argv += ["--profile", profile, "--size", f"{size[0]}x{size[1]}"]
    argv += ["--seed", str(args.seed if args.seed is not None else ref.get("seed", 0))]
    argv += ["--threads", str(args.threads), "--resume"]
    steps = args.train_steps or (ref.get("steps") if not args.train_profile else None)
    if steps:
        argv += ["--steps", str(steps)]
    if not args.train_profile:
        for flag, name in (("--batch-size", "batch_size"), ("--lr", "lr"), ("--limit", "limit")):
            if ref.get(name) is not None:
                argv += [flag, str(ref[name])]
    budget_min = args.time_budget or (
        ref["time_budget_s"] / 60 if ref.get("time_budget_s") and not args.train_profile else None
    )
    if budget_min:
        argv += ["--time-budget", f"{budget_min:g}"]
    return argv + list(VARIANTS[key].train_args)


def train_missing(
    args: argparse.Namespace, checkpoints: dict[str, Path | None]
) -> dict[str, list[str]]:
    """Train (or resume) every comparison variant without a complete checkpoint, with the
    schedule of an existing comparison run; returns the commands. The bundled model is never
    trained here (its model card records how it was)."""
    from service.cli import main as cli_main

    comparison = {k: p for k, p in checkpoints.items() if k != BUNDLED}
    metas = {k: read_meta(p) for k, p in comparison.items() if p is not None}
    reference = next((metas[k].get("settings") for k in SCHEDULE_REFERENCE if k in metas), None)
    commands = {}
    for key, path in comparison.items():
        if path is not None and checkpoint_info(path, metas[key])["complete"]:
            continue
        if path is not None and path != args.runs / key / "last.pt":
            continue  # an explicit, partial checkpoint elsewhere: evaluate it as it is
        if path is not None and time.time() - path.stat().st_mtime < BUSY_RUN_S:
            print(f"[study] {key}: {path} was written in the last {BUSY_RUN_S // 60} min; "
                  "a training run seems active, not resuming it", flush=True)  # fmt: skip
            continue
        argv = training_argv(key, args, reference)
        print(f"[study] training {key}: mmrnet {' '.join(argv)}", flush=True)
        if cli_main(argv) != 0:
            raise SystemExit(f"training {key} failed")
        commands[key] = argv
        checkpoints[key] = args.runs / key / "last.pt"
    return commands


# -- evaluation -----------------------------------------------------------------------------------
def split_limit(split: str, args: argparse.Namespace) -> int | None:
    if split == "train":
        return args.train_scenes or args.limit or 300
    return args.limit


def image_mc(records: list[dict[str, Any]], kind: str) -> float | None:
    """Image-level MC (mean over images of the mean object MC), as ``evaluate_split``."""
    by_image: dict[int, list[float]] = defaultdict(list)
    for r in records:
        by_image[r["image_id"]].append(r[f"mc_{kind}"])
    return float(np.mean([np.mean(v) for v in by_image.values()])) if by_image else None


def evaluate_faults(
    predictor,
    dataset,
    faults: list[str],
    score_threshold: float,
    mc_threshold: float | None,
    seed: int,
) -> dict[str, Any]:
    """AP and MC of one model under each fault, with the service's health check on and off.

    Health on: ``check_rgb`` / ``check_depth`` (default thresholds) on the faulted raw frame
    and a depth map that preprocessing refuses decide presence, as ``service.api.pipeline``
    does; a failed modality is zeroed with presence 0; both failed = no detections (the
    service answers 422). Health off: presence is always [1, 1].
    """
    from tqdm import tqdm

    from model_export.data.dataset import resize_scene
    from model_export.evaluate import coco_ap, coco_results, pasted
    from model_export.faults import apply_fault
    from service.perception.consistency import mc_scores
    from service.perception.preprocess import DepthUnusableError, normalize_rgb, preprocess_depth
    from service.perception.sensor_health import HealthThresholds, check_depth, check_rgb

    thresholds = HealthThresholds()
    acc = {
        (f, h): {
            "results": [],
            "records": [],
            "modes": defaultdict(int),
            "reasons": defaultdict(int),
        }
        for f in faults
        for h in ("on", "off")
    }
    raws = [dataset.load_raw(i) for i in range(len(dataset))]
    jobs = [(f, i) for f in faults for i in range(len(dataset))]
    for fault, index in tqdm(jobs, desc="faults"):
        image_id = dataset.images[index]["id"]
        rng = np.random.default_rng((seed, index, faults.index(fault)))
        scene = apply_fault(raws[index], fault, rng)
        health = {"rgb": check_rgb(scene.rgb, thresholds), "depth": check_depth(scene.depth_m)}
        small = resize_scene(scene, dataset.size)
        rgb_in = normalize_rgb(small.rgb)
        try:
            depth_in = preprocess_depth(small.depth_m).normalized[None]
            usable = True
        except DepthUnusableError:
            depth_in, usable = np.zeros((1, *small.depth_m.shape), np.float32), False
        ok = {"rgb": health["rgb"].ok, "depth": health["depth"].ok and usable}
        off = predictor(rgb_in, depth_in, np.array([1, 1], np.float32))
        for state in ("off", "on"):
            a = acc[(fault, state)]
            if state == "on":
                for m, h in health.items():
                    if not h.ok:
                        a["reasons"][f"{m}:{h.reason}"] += 1
                if health["depth"].ok and not usable:
                    a["reasons"]["depth:depth_unusable"] += 1
            if state == "off" or all(ok.values()):
                pred, mode = off, "fused"
            elif not any(ok.values()):
                a["modes"]["rejected"] += 1
                continue
            else:
                presence = np.array([ok["rgb"], ok["depth"]], np.float32)
                rgb_x = rgb_in if ok["rgb"] else np.zeros_like(rgb_in)
                depth_x = depth_in if ok["depth"] else np.zeros_like(depth_in)
                pred = predictor(rgb_x, depth_x, presence)
                mode = "rgb_only" if ok["rgb"] else "depth_only"
            a["modes"][mode] += 1
            fused = pred.passes["fused"]
            a["results"].extend(coco_results(image_id, fused, dataset, index))
            if mode != "fused":
                continue  # the service scores MC only with both modalities
            kept = {}
            for name, det in pred.passes.items():
                keep = det.scores >= score_threshold
                boxes, rles = pasted(det, dataset, index)
                kept[name] = (boxes[keep], [r for r, k in zip(rles, keep, strict=True) if k])
            mc = mc_scores(*kept["fused"], {m: kept[m] for m in ("rgb", "depth")})
            for k in range(len(kept["fused"][0])):
                a["records"].append(
                    {
                        "image_id": image_id,
                        "mc_box": float(mc.box.object_mc[k]),
                        "mc_mask": float(mc.mask.object_mc[k]),
                    }
                )
    out: dict[str, Any] = {}
    for (fault, state), a in acc.items():
        mc_mask = np.array([r["mc_mask"] for r in a["records"]])
        out.setdefault(fault, {})[state] = {
            "ap": coco_ap(dataset, a["results"]),
            "image_mc_box": image_mc(a["records"], "box"),
            "image_mc_mask": image_mc(a["records"], "mask"),
            "modes": dict(a["modes"]),
            "health_failures": dict(a["reasons"]),
            "mc_scored_objects": len(a["records"]),
            "flagged_below_mc_threshold": float((mc_mask < mc_threshold).mean())
            if mc_threshold is not None and len(mc_mask)
            else None,
        }
    return out


def gate_maps(model, dataset, scenes: int) -> list[dict[str, Any]]:
    """Fused-pass gate weights [2, h, w] of the first scenes under every input condition."""
    from model_export.predict import TorchPredictor

    predictor = TorchPredictor(model, passes=("fused",))
    out = []
    for index in range(min(scenes, len(dataset))):
        sample = dataset[index]
        raw = dataset.load_raw(index)
        entry: dict[str, Any] = {"image_id": sample.image_id, "rgb": raw.rgb, "gates": {}}
        entry["depth"] = sample.depth[0]
        for condition in CONDITIONS:
            presence = CONDITION_PRESENCE[condition]
            rgb = sample.rgb * presence[0]
            depth = sample.depth * presence[1]
            gates = predictor(rgb, depth, presence).gate_weights
            entry["gates"][condition] = gates
        out.append(entry)
    return out


def gate_summary(maps: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean RGB and depth gate weight per condition over the scenes."""
    out: dict[str, Any] = {}
    for condition in CONDITIONS:
        gates = [m["gates"][condition] for m in maps if m["gates"][condition] is not None]
        if gates:
            out[condition] = {
                "rgb": float(np.mean([g[0].mean() for g in gates])),
                "depth": float(np.mean([g[1].mean() for g in gates])),
            }
    return out


def evaluate_variant(
    key: str, path: Path, args: argparse.Namespace, study: dict[str, Any]
) -> dict[str, Any]:
    """Evaluate one checkpoint on its splits; the bundled model also gets reliability, faults
    and gate maps (written into ``study``)."""
    from model_export.data.dataset import BinPickingDataset
    from model_export.evaluate import evaluate_split
    from model_export.predict import TorchPredictor
    from model_export.training import load_checkpoint

    t0 = time.monotonic()
    model, meta = load_checkpoint(path)
    info = checkpoint_info(path, meta)
    expected = VARIANTS[key]
    warnings = []
    if info["variant"] != expected.variant:
        warnings.append(f"checkpoint variant is {info['variant']!r}, expected {expected.variant!r}")
    de = info["dynamic_ensemble"]
    if de is not None and expected.variant == "gated" and bool(de) != expected.dynamic_ensemble:
        warnings.append(f"trained with dynamic_ensemble={de}, expected {expected.dynamic_ensemble}")
    predictor = TorchPredictor(model)
    size = (model.config.input_height, model.config.input_width)
    splits = SPLITS if key == BUNDLED else ("test", "test-novel")
    evaluations, records = {}, {}
    for split in splits:
        root = args.data_root / split
        if not (root / "annotations.json").is_file():
            continue
        dataset = BinPickingDataset(root, size, limit=split_limit(split, args))
        ev = evaluate_split(predictor, dataset, split, args.score_threshold)
        evaluations[split] = ev.summary()
        records[split] = ev.detections
    result = {"checkpoint": info, "warnings": warnings, "splits": evaluations}
    if key == BUNDLED:
        study["reliability"] = reliability_section(records)
        threshold = study["reliability"]["threshold"]["mc_mask"]
        test_root = args.data_root / "test"
        if (test_root / "annotations.json").is_file() and args.fault_scenes > 0:
            from model_export.faults import FAULTS

            dataset = BinPickingDataset(test_root, size, limit=args.fault_scenes)
            study["fault_scenes"] = len(dataset)
            study["faults"] = evaluate_faults(
                predictor,
                dataset,
                ["none", *FAULTS],
                args.score_threshold,
                threshold,
                args.seed or 0,
            )
        if (test_root / "annotations.json").is_file() and model.config.variant == "gated":
            dataset = BinPickingDataset(test_root, size, limit=args.gate_scenes)
            maps = gate_maps(model, dataset, args.gate_scenes)
            study["gates"] = {"summary": gate_summary(maps), "scenes": len(maps)}
            if maps:
                plot_gates(maps, args.out / "gates.png")
                study["gates"]["figure"] = "gates.png"
    result["eval_wall_s"] = time.monotonic() - t0
    return result


def reliability_section(records: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Reliability on test, the threshold chosen on val, and what it flags on test."""
    out: dict[str, Any] = {
        "rule": (
            f"the lowest MC-mask threshold t (step {THRESHOLD_STEP}) for which 'MC mask < t' "
            f"flags at least {TARGET_BAD_RECALL:.0%} of the bad fused detections on the "
            f"validation split (bad: best mask IoU with ground truth < {GOOD_IOU})"
        ),
        "by_split": {s: reliability(r) for s, r in records.items() if s in ("test", "test-novel")},
        "threshold": {"mc_mask": None, "confidence": None},
        "on_test": {},
    }
    val = records.get("val", [])
    if val:
        bad = np.array([r["gt_iou"] < GOOD_IOU for r in val])
        out["val"] = {"detections": len(val), "bad": int(bad.sum())}
        out["threshold"]["mc_mask"] = choose_threshold([r["mc_mask"] for r in val], bad)
        out["threshold"]["confidence"] = choose_threshold([r["score"] for r in val], bad)
    test = records.get("test", [])
    if test:
        bad = np.array([r["gt_iou"] < GOOD_IOU for r in test])
        for kind, field in (("mc_mask", "mc_mask"), ("confidence", "score")):
            values = np.array([r[field] for r in test])
            out["on_test"][kind] = flag_stats(values, bad, out["threshold"][kind])
    return out


# -- figures --------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_gates(maps: list[dict[str, Any]], path: Path) -> None:
    """Rows: scenes; columns: RGB, depth, then RGB / depth gate weight per condition."""
    plt = _plt()
    cols = 2 + 2 * len(CONDITIONS)
    fig, axes = plt.subplots(
        len(maps), cols, figsize=(2.0 * cols, 1.7 * len(maps)), squeeze=False, layout="constrained"
    )
    titles = {"both": "both", "rgb_off": "RGB off", "depth_off": "depth off"}
    image = None
    for row, m in zip(axes, maps, strict=True):
        row[0].imshow(m["rgb"])
        row[1].imshow(m["depth"], cmap="gray")
        for c, condition in enumerate(CONDITIONS):
            gates = m["gates"][condition]
            for j, name in enumerate(("RGB", "depth")):
                ax = row[2 + 2 * c + j]
                if gates is not None:
                    image = ax.imshow(gates[j], cmap="viridis", vmin=0, vmax=1)
                ax.set_title(f"{titles[condition]}: {name} gate", fontsize=7)
    axes[0, 0].set_title("RGB", fontsize=7)
    axes[0, 1].set_title("depth (preprocessed)", fontsize=7)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.6, label="gate weight")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_reliability(rel: dict[str, Any], out: Path) -> list[str]:
    """risk_coverage.png and reliability_diagram.png for the test split."""
    plt = _plt()
    labels = {"mc_mask": "MC mask", "confidence": "confidence"}
    fig, ax = plt.subplots(figsize=(5, 4))
    for kind, curve in rel["risk_coverage"].items():
        ax.step(curve["coverage"], curve["risk"], where="post", label=labels[kind])
    ax.set(xlabel="coverage (kept fraction)", ylabel="risk (bad share of kept)", xlim=(0, 1))
    ax.set_title("risk-coverage, fused detections (test)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "risk_coverage.png", dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, kind in zip(axes, ("mc_mask", "confidence"), strict=True):
        bins = [b for b in rel["bins"][kind] if b["count"]]
        centers = [(b["lo"] + b["hi"]) / 2 for b in bins]
        ax.bar(centers, [b["good_rate"] for b in bins], width=0.09, alpha=0.7, label="observed")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="ideal")
        for x, b in zip(centers, bins, strict=True):
            ax.annotate(str(b["count"]), (x, b["good_rate"]), ha="center", va="bottom", fontsize=7)
        ax.set(xlim=(0, 1), ylim=(0, 1.05), xlabel=labels[kind], ylabel="share of good detections")
        ax.set_title(f"reliability: {labels[kind]}")
        ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "reliability_diagram.png", dpi=100)
    plt.close(fig)
    return ["risk_coverage.png", "reliability_diagram.png"]


def plot_tables(study: dict[str, Any], out: Path) -> list[str]:
    """table_a.png (mask AP per variant), table_b.png (conditions), mc_by_split.png, faults.png."""
    plt = _plt()
    written = []
    ev = study["variants"]
    keys = [k for k in _table_rows(study, TABLE_A) if k in ev]
    if keys:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        x = np.arange(len(keys))
        for i, split in enumerate(("test", "test-novel")):
            vals = [ev[k]["splits"].get(split, {}).get("ap", {}).get("both", {}) for k in keys]
            ax.bar(x + (i - 0.5) * 0.4, [v.get("mask_ap", 0) for v in vals], 0.4, label=split)
        ax.set(ylabel="mask AP", title="Table A: mask AP by variant")
        ax.set_xticks(x, [_tick(study, k) for k in keys], fontsize=8)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "table_a.png", dpi=100)
        plt.close(fig)
        written.append("table_a.png")
    keys_b = [k for k in _table_rows(study, TABLE_B) if k in ev and "test" in ev[k]["splits"]]
    if keys_b:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        x = np.arange(len(keys_b))
        for i, c in enumerate(CONDITIONS):
            vals = [ev[k]["splits"]["test"]["ap"][c]["mask_ap"] for k in keys_b]
            ax.bar(x + (i - 1) * 0.27, vals, 0.27, label=c)
        ax.set(ylabel="mask AP (test)")
        ax.set_xticks(x, [_tick(study, k) for k in keys_b], fontsize=8)
        ax.set_title("Table B: input conditions")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "table_b.png", dpi=100)
        plt.close(fig)
        written.append("table_b.png")
    if BUNDLED in ev:
        splits = [s for s in ("train", "test", "test-novel") if s in ev[BUNDLED]["splits"]]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        x = np.arange(len(splits))
        for i, kind in enumerate(("image_box", "image_mask")):
            vals = [100 * (ev[BUNDLED]["splits"][s]["mc"][kind] or 0) for s in splits]
            ax.bar(x + (i - 0.5) * 0.4, vals, 0.4, label=kind.replace("image_", "MC "))
        ax.set(xticks=x, xticklabels=splits, ylabel="image MC x100", title="MC by split")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "mc_by_split.png", dpi=100)
        plt.close(fig)
        written.append("mc_by_split.png")
    if study.get("faults"):
        names = list(study["faults"])
        fig, ax = plt.subplots(figsize=(9, 3.8))
        x = np.arange(len(names))
        for i, state in enumerate(("off", "on")):
            vals = [study["faults"][n][state]["ap"]["mask_ap"] for n in names]
            ax.bar(x + (i - 0.5) * 0.4, vals, 0.4, label=f"health check {state}")
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=30, ha="right")
        ax.set(ylabel="mask AP", title="default model under sensor faults (test subset)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "faults.png", dpi=100)
        plt.close(fig)
        written.append("faults.png")
    return written


# -- claims: the paper's statements checked against our numbers ----------------------------------
def _ap(study: dict[str, Any], key: str, split: str, cond: str = "both", kind: str = "mask"):
    v = study["variants"].get(key, {}).get("splits", {}).get(split)
    return None if v is None else v["ap"][cond][f"{kind}_ap"]


def _mc(study: dict[str, Any], key: str, split: str, kind: str = "mask") -> float | None:
    v = study["variants"].get(key, {}).get("splits", {}).get(split)
    m = None if v is None else v["mc"][f"image_{kind}"]
    return None if m is None else 100 * m


def _pct(part: float | None, whole: float | None) -> float | None:
    if part is None or whole is None or whole <= 0:
        return None
    return 100.0 * part / whole


def _kept(study: dict[str, Any], key: str, cond: str) -> float | None:
    """Test mask AP of ``key`` under ``cond`` (rgb_off, depth_off) as a % of its fused AP."""
    return _pct(_ap(study, key, "test", cond), _ap(study, key, "test"))


def _claim(
    cid: str, text: str, paper: str, ours: str | None, ok: bool | None, criterion: str
) -> dict[str, Any]:
    verdict = "not measurable" if ok is None else ("matches" if ok else "differs")
    return {
        "id": cid,
        "claim": text,
        "paper": paper,
        "ours": ours or "missing inputs (variant not trained or split absent)",
        "criterion": criterion,
        "verdict": verdict,
    }


def claims(study: dict[str, Any]) -> list[dict[str, Any]]:
    """Each of the paper's statements, the numbers we measured for it and a verdict.

    Claims about the method (A, B) compare runs of the common schedule only (``gated`` with
    dynamic ensemble, ``gated_nodel`` without); claims about the shipped model (C, R) use the
    bundled one.
    """
    out = []
    g, r, d = (_ap(study, k, "test") for k in ("gated_nodel", "rgb", "depth"))
    out.append(
        _claim(
            "A1",
            "Gated fusion beats each single modality (test mask AP)",
            "80.3 vs RGB 78.9, depth 72.0",
            None if None in (g, r, d) else f"{g:.1f} vs RGB {r:.1f}, depth {d:.1f}",
            None if None in (g, r, d) else g > max(r, d),
            "gated > max(RGB, depth)",
        )
    )
    out.append(
        _claim(
            "A2",
            "RGB beats depth on seen objects (test mask AP)",
            "78.9 vs 72.0",
            None if None in (r, d) else f"{r:.1f} vs {d:.1f}",
            None if None in (r, d) else r > d,
            "RGB > depth",
        )
    )
    rn, dn = _ap(study, "rgb", "test-novel"), _ap(study, "depth", "test-novel")
    ok = None if None in (r, d, rn, dn) else (rn - dn) < (r - d)
    out.append(
        _claim(
            "A3",
            "Depth closes the gap to RGB on novel objects",
            "RGB - depth mask AP: 6.9 (test) -> 0.6 (test-novel)",
            None if ok is None else f"{r - d:+.1f} (test) -> {rn - dn:+.1f} (test-novel)",
            ok,
            "gap on test-novel < gap on test",
        )
    )
    for cid, key, paper in (
        ("B1", "gated_nodel", "0.3 of 80.3 (0.4%)"),
        ("B2", "concat", "0.0 of 78.8 (0%)"),
    ):
        both, off = _ap(study, key, "test"), _ap(study, key, "test", "rgb_off")
        ratio = _pct(off, both)
        out.append(
            _claim(
                cid,
                f"Without dynamic ensemble, {VARIANTS[key].label} collapses with RGB off",
                paper,
                None
                if ratio is None
                else f"RGB-off mask AP {off:.1f} of {both:.1f} ({ratio:.0f}%)",
                None if ratio is None else ratio < 10,
                "RGB-off mask AP < 10% of fused",
            )
        )
    both, off = _ap(study, "gated", "test"), _ap(study, "gated", "test", "rgb_off")
    ratio = _pct(off, both)
    base = _kept(study, "gated_nodel", "rgb_off")
    out.append(
        _claim(
            "B3",
            "With dynamic ensemble, RGB off keeps most of the fused mask AP",
            "69.6 of 80.2 (87%)",
            None
            if ratio is None
            else f"{off:.1f} of {both:.1f} ({ratio:.0f}%)"
            + ("" if base is None else f"; without dynamic ensemble {base:.0f}%"),
            None if ratio is None else ratio >= 50 and (base is None or ratio > base),
            ">= 50% of fused, and above the model without dynamic ensemble (if trained)",
        )
    )
    off = _ap(study, "gated", "test", "depth_off")
    ratio = _pct(off, both)
    out.append(
        _claim(
            "B4",
            "With dynamic ensemble, depth off costs little",
            "79.3 of 80.2 (99%)",
            None if ratio is None else f"{off:.1f} of {both:.1f} ({ratio:.0f}%)",
            None if ratio is None else ratio >= 80,
            "depth-off mask AP >= 80% of fused",
        )
    )
    m_de, m_no = _mc(study, "gated", "test"), _mc(study, "gated_nodel", "test")
    out.append(
        _claim(
            "B5",
            "Dynamic ensemble raises the MC score",
            "mask MC 84.7 vs 36.7",
            None if None in (m_de, m_no) else f"mask MC {m_de:.1f} vs {m_no:.1f}",
            None if None in (m_de, m_no) else m_de > m_no,
            "image mask MC with > without dynamic ensemble",
        )
    )
    a_de, a_no = _ap(study, "gated", "test"), _ap(study, "gated_nodel", "test")
    out.append(
        _claim(
            "B6",
            "Dynamic ensemble costs little fused AP",
            "mask AP 80.2 vs 80.3 (-0.1)",
            None if None in (a_de, a_no) else f"{a_de:.1f} vs {a_no:.1f} ({a_de - a_no:+.1f})",
            None if None in (a_de, a_no) else a_de - a_no >= -2.0,
            "fused mask AP drops by at most 2 points",
        )
    )
    for kind in ("box", "mask"):
        vals = [_mc(study, BUNDLED, s, kind) for s in ("train", "test", "test-novel")]
        ok = None if None in vals else vals[0] > vals[1] > vals[2]
        paper = {"box": "91.4 > 82.9 > 73.4", "mask": "92.7 > 84.7 > 73.7"}[kind]
        out.append(
            _claim(
                f"C1-{kind}",
                f"{kind} MC falls from train to test to test-novel",
                paper,
                None if ok is None else " / ".join(f"{v:.1f}" for v in vals),
                ok,
                "train > test > test-novel",
            )
        )
    mats = study["variants"].get(BUNDLED, {}).get("splits", {}).get("test-novel", {})
    by_mat = mats.get("mc", {}).get("by_material", {}) if mats else {}
    for material, worse in (("transparent", "depth"), ("specular", "depth"), ("dark", "rgb")):
        m = by_mat.get(material)
        rgb_mc = None if m is None else m["mask_rgb"]
        dep_mc = None if m is None else m["mask_depth"]
        ok = None
        ours = None
        if rgb_mc is not None and dep_mc is not None:
            ok = dep_mc < rgb_mc if worse == "depth" else rgb_mc < dep_mc
            ours = (
                f"RGB-only {100 * rgb_mc:.1f}, depth-only {100 * dep_mc:.1f} ({m['objects']} obj.)"
            )
        out.append(
            _claim(
                f"C2-{material}",
                f"A sensor-corrupting material shows as lower {worse}-only MC ({material})",
                "eyeglasses: RGB-only 69.6, depth-only 58.0",
                ours,
                ok,
                f"{worse}-only mask MC < the other (test-novel)",
            )
        )
    rel = study.get("reliability", {}).get("by_split", {}).get("test")
    a_mc = rel["auroc"]["mc_mask"] if rel else None
    a_cf = rel["auroc"]["confidence"] if rel else None
    ci = rel.get("auroc_diff_ci") if rel else None
    ours = None
    if a_mc is not None and a_cf is not None:
        ours = f"AUROC {a_mc:.3f} (1 - MC) vs {a_cf:.3f} (1 - confidence)"
        if ci:
            ours += f"; difference 95% CI [{ci[0]:+.3f}, {ci[1]:+.3f}]"
    out.append(
        _claim(
            "R1",
            "MC is a better indicator of bad detections than confidence",
            "shown qualitatively (confidence ~0.999 on poor detections)",
            ours,
            None if ours is None else a_mc > a_cf,
            "AUROC of 1 - MC mask > AUROC of 1 - confidence (test)",
        )
    )
    return out


# -- report ---------------------------------------------------------------------------------------
def _f(v: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "n/a" if v is None else f"{v * scale:.{digits}f}"


def _dur(seconds: float | None) -> str:
    if not seconds:
        return "n/a"
    h, rem = divmod(int(seconds), 3600)
    return f"{h}h{rem // 60:02d}m" if h else f"{rem // 60}m{rem % 60:02d}s"


def _status(study: dict[str, Any], key: str) -> str:
    ev = study["variants"].get(key)
    if ev is None:
        return "not trained"
    c = ev["checkpoint"]
    return "" if c["complete"] else f" (partial: step {c['step']} of {c['steps']})"


def render_report(study: dict[str, Any]) -> str:
    """The Markdown report, entirely from the measured ``study`` dictionary."""
    ev = study["variants"]
    rel = study.get("reliability", {})
    thr = rel.get("threshold", {}).get("mc_mask")
    L: list[str] = [
        "# MMRNet study on the simulated bin-picking data",
        "",
        "Reproduces the protocol of the paper (../shared/paper/mmrnet.tex, Tables 1-5 and "
        "Figure 1) on this project's simulated RGB-D data. Every number below was measured by "
        "`mmrnet study` from the checkpoints listed under *Runs*; the paper's numbers "
        "(MetaGraspNet real data, ResNet-50, ImageNet-pretrained) are shown for reference only.",
        "",
        "Tables A and B compare runs trained on one common schedule (see *Runs*). The bundled "
        f"service model `{BUNDLED}` has its own, longer schedule (the command in its model card, "
        f"{BUNDLED_CARD}): it appears there only as an extra, labelled row, and it is the model "
        "measured in Table C, the reliability analysis, the threshold, the sensor faults and the "
        "gate heatmaps.",
        "",
        f"Generated {study['generated']} by `{study['command']}` "
        f"on {study['hardware']} in {_dur(study['wall_s'])}.",
        "",
        "## Pick-unsafe threshold",
        "",
    ]
    if thr is not None:
        on_test = rel["on_test"].get("mc_mask", {})
        L += [
            f"**Recommended default `mc_mask_threshold` = {thr:.2f}** "
            f"(the service currently defaults to {study['service_default_mc_mask']:.2f}; "
            "the lead engineer sets the service default from this value).",
            "",
            f"Rule: {rel['rule']}. Chosen on {rel['val']['detections']} validation detections "
            f"({rel['val']['bad']} bad). On test it flags "
            f"{_f(on_test.get('bad_caught'), 100)}% of the bad detections and "
            f"{_f(on_test.get('good_lost'), 100)}% of the good ones "
            f"({on_test.get('bad', 0)} bad, {on_test.get('good', 0)} good); in the service "
            f"{_f(on_test.get('flagged'), 100)}% of all fused test detections would be "
            "marked pick-unsafe by the MC-mask rule.",
        ]
        conf = rel["on_test"].get("confidence", {})
        if conf.get("threshold") is not None:
            L.append(
                f"The same rule applied to the confidence score gives a threshold of "
                f"{conf['threshold']:.2f}, which on test catches {_f(conf['bad_caught'], 100)}% "
                f"of bad detections and loses {_f(conf['good_lost'], 100)}% of good ones."
            )
        if rel["val"]["bad"] < MIN_BAD_FOR_CLAIMS:
            L.append(
                f"\n*Only {rel['val']['bad']} bad validation detections: the threshold is "
                "indicative; regenerate on more scenes before relying on it.*"
            )
    else:
        why = (
            f"the bundled model `{BUNDLED}` is not available"
            if BUNDLED not in ev
            else "no validation split, no bad validation detection, or no threshold <= 1 "
            "reaches the target"
        )
        L.append(f"**No threshold chosen**: {why}.")
    L += ["", "## Summary: where our results match the paper", ""]
    L += ["| | claim | paper | ours | criterion | verdict |", "|---|---|---|---|---|---|"]
    for c in study["claims"]:
        L.append(
            f"| {c['id']} | {c['claim']} | {c['paper']} | {c['ours']} | {c['criterion']} "
            f"| **{c['verdict']}** |"
        )
    counts = defaultdict(int)
    for c in study["claims"]:
        counts[c["verdict"]] += 1
    L += [
        "",
        f"Of {len(study['claims'])} checks, {counts['matches']} match the paper, "
        f"{counts['differs']} differ and {counts['not measurable']} cannot be measured yet "
        "(missing variants or splits).",
        "",
        "## Runs",
        "",
        "| variant | paper name | checkpoint | steps | wall time | hardware | training command |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, v in VARIANTS.items():
        if key not in study["requested"]:
            continue
        e = ev.get(key)
        if e is None and key == BUNDLED:
            L.append(
                f"| {key} | {v.paper_name} | {_absent(key)} | | | | the command in {BUNDLED_CARD} "
                f"(`mmrnet study --train` does not train it); pass `--checkpoint {key}=PATH` |"
            )
            continue
        if e is None:
            L.append(
                f"| {key} | {v.paper_name} | {_absent(key)} | | | | "
                f"`mmrnet train {' '.join(v.train_args)} ...` (or `mmrnet study --train`) |"
            )
            continue
        c = e["checkpoint"]
        L.append(
            f"| {key} | {v.paper_name} | `{c['path']}`{_status(study, key)} | {c['step']} "
            f"| {_dur(c['elapsed_s'])} | {c['hardware']} | `{c['command']}` |"
        )
        for w in e["warnings"]:
            L.append(f"|  | **warning** | {w} | | | | |")
    sc = study["scenes"]
    L += [
        "",
        f"Scenes evaluated per split: {', '.join(f'{k} {v}' for k, v in sc.items())}. "
        f"AP is COCO AP@[.5:.95] x100 (pycocotools), class-agnostic; MC uses fused detections "
        f"with score >= {study['score_threshold']} (the service's rule) and is x100. "
        "Image MC is the mean over images of the per-image MC, as in the paper.",
        "",
        "## Table A (paper Table 1): modality fusion",
        "",
        "| variant | test box AP | test mask AP | test-novel box AP | test-novel mask AP "
        "| paper test box/mask | paper novel box/mask |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in _table_rows(study, TABLE_A):
        p = PAPER["table1"].get(key)
        ref = (
            (f"{p['test'][0]} / {p['test'][1]}", f"{p['test-novel'][0]} / {p['test-novel'][1]}")
            if p
            else ("-", "-")
        )
        label = _row_label(study, key)
        if key not in ev:
            L.append(f"| {label} | " + " | ".join([_absent(key)] * 4) + f" | {ref[0]} | {ref[1]} |")
            continue
        cells = [
            _f(_ap(study, key, s, "both", k))
            for s in ("test", "test-novel")
            for k in ("box", "mask")
        ]
        L.append(f"| {label} | {' | '.join(cells)} | {ref[0]} | {ref[1]} |")
    L += [
        *_bundled_note(study),
        *_figure(study, "table_a.png", "mask AP by variant"),
        "",
        "## Table B (paper Table 2): dynamic ensemble and missing modalities (test)",
        "",
        "| variant | box AP | box MC | mask AP | mask MC | RGB off box AP | RGB off mask AP "
        "| depth off box AP | depth off mask AP |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key in _table_rows(study, TABLE_B):
        label = _row_label(study, key)
        if key not in ev or "test" not in ev[key]["splits"]:
            L.append(f"| {label} | " + " | ".join([_absent(key)] * 8) + " |")
        else:
            cells = [
                _f(_ap(study, key, "test", "both", "box")),
                _f(_mc(study, key, "test", "box")),
                _f(_ap(study, key, "test", "both", "mask")),
                _f(_mc(study, key, "test", "mask")),
                _f(_ap(study, key, "test", "rgb_off", "box")),
                _f(_ap(study, key, "test", "rgb_off", "mask")),
                _f(_ap(study, key, "test", "depth_off", "box")),
                _f(_ap(study, key, "test", "depth_off", "mask")),
            ]
            L.append(f"| {label} | {' | '.join(cells)} |")
        p = PAPER["table2"].get(key)
        if p is not None:
            L.append(f"| *paper: {VARIANTS[key].paper_name}* | " + " | ".join(map(str, p)) + " |")
    L += _bundled_note(study)
    L += ["", *_retention_sentences(study), *_figure(study, "table_b.png", "conditions"), ""]
    L += _table_c(study)
    L += _reliability_md(study)
    L += _faults_md(study)
    L += _gates_md(study)
    L += [
        "## Regenerate",
        "",
        "See [README.md](README.md). This report: "
        f"`{study['command']}` (study wall time {_dur(study['wall_s'])}).",
        "",
    ]
    return "\n".join(L)


def _table_rows(study: dict[str, Any], comparison: tuple[str, ...]) -> list[str]:
    """The requested rows of a comparison table, then the bundled model as its extra row."""
    return [k for k in (*comparison, BUNDLED) if k in study["requested"]]


def _row_label(study: dict[str, Any], key: str) -> str:
    """A table row's label; the bundled model's names the steps of its own schedule."""
    e = study["variants"].get(key)
    if key != BUNDLED:
        return VARIANTS[key].label + ("" if e is None else _status(study, key))
    return (
        f"{BUNDLED} (bundled)"
        if e is None
        else f"{BUNDLED} (bundled, {e['checkpoint']['step']} steps)"
    )


def _tick(study: dict[str, Any], key: str) -> str:
    """A figure's x tick: the variant key, with the bundled model's schedule spelled out."""
    return _row_label(study, key) if key == BUNDLED else key


def _absent(key: str) -> str:
    """What a table cell says for a variant without a checkpoint."""
    return "no checkpoint" if key == BUNDLED else "not trained"


def _bundled_note(study: dict[str, Any]) -> list[str]:
    """The sentence under Tables A/B that sets the bundled row apart from the comparison."""
    if BUNDLED not in study["requested"]:
        return []
    steps = sorted({e["checkpoint"]["step"] for k, e in study["variants"].items() if k != BUNDLED})
    at = f" (step {', '.join(map(str, steps))})" if steps else ""
    return [
        "",
        f"*{_row_label(study, BUNDLED)}*: the bundled service model on its own schedule, shown "
        f"for what that schedule buys; the rows above it share one schedule{at}, see *Runs*.",
    ]


def _figure(study: dict[str, Any], name: str, alt: str) -> list[str]:
    return ["", f"![{alt}]({name})"] if name in study.get("figures", []) else []


def _retention_sentences(study: dict[str, Any]) -> list[str]:
    out = []
    for key in _table_rows(study, TABLE_B):
        both = _ap(study, key, "test")
        if both is None:
            continue
        parts = []
        for cond, name in (("rgb_off", "RGB-off"), ("depth_off", "depth-off")):
            ratio = _kept(study, key, cond)
            if ratio is not None:
                parts.append(f"{name} mask AP is {ratio:.0f}% of fused")
        if parts:
            out.append(f"- {_row_label(study, key)}: " + "; ".join(parts) + f" ({both:.1f}).")
    return [*out, *_dominant_modality_sentence(study)]


def _dominant_modality_sentence(study: dict[str, Any]) -> list[str]:
    """Which modality carries our data, and so which one's loss the no-ensemble fusions feel.

    The paper's collapse is with RGB off because RGB is its stronger modality; the test is
    the same with the roles read from our own single-modality baselines (Table A).
    """
    rgb, depth = _ap(study, "rgb", "test"), _ap(study, "depth", "test")
    if rgb is None or depth is None:
        return []
    if depth > rgb:
        (strong, strong_ap), (weak, weak_ap), cond = ("depth", depth), ("RGB", rgb), "depth_off"
    else:
        (strong, strong_ap), (weak, weak_ap), cond = ("RGB", rgb), ("depth", depth), "rgb_off"
    kept = {key: _kept(study, key, cond) for key in TABLE_B}
    if any(v is None for v in kept.values()):
        return []
    return [
        "",
        f"In our data {strong} is the stronger single modality (test mask AP {strong}-only "
        f"{strong_ap:.1f} vs {weak}-only {weak_ap:.1f}; the paper's RGB is), so "
        f"the loss that hurts the fusions trained without dynamic ensemble is {strong} off: "
        f"they keep {kept['concat']:.0f}% (concat) and {kept['gated_nodel']:.0f}% (gated) of "
        f"their fused mask AP, against {kept['gated']:.0f}% with dynamic ensemble. That is the "
        "paper's RGB-off collapse with the roles of the modalities swapped.",
    ]


def _table_c(study: dict[str, Any]) -> list[str]:
    d = study["variants"].get(BUNDLED)
    L = ["## Table C (paper Tables 3-5): MC score of the bundled default model", ""]
    if d is None:
        return [*L, f"The bundled model has no checkpoint (`--checkpoint {BUNDLED}=PATH`).", ""]
    L += [
        "### By split (paper Table 3)",
        "",
        "| split | scenes | image MC box | image MC mask | object MC mask | paper box / mask |",
        "|---|---|---|---|---|---|",
    ]
    for split in ("train", "val", "test", "test-novel"):
        s = d["splits"].get(split)
        if s is None:
            continue
        p = PAPER["table3"].get(split)
        L.append(
            f"| {split} | {s['num_scenes']} | {_f(s['mc']['image_box'], 100)} "
            f"| {_f(s['mc']['image_mask'], 100)} | {_f(s['mc']['mask'], 100)} "
            f"| {'-' if p is None else f'{p[0]} / {p[1]}'} |"
        )
    vals = [_mc(study, BUNDLED, s) for s in ("train", "test", "test-novel")]
    if None not in vals:
        L += [
            "",
            f"Mask MC on test-novel is {vals[2] - vals[0]:+.1f} points from train and "
            f"{vals[2] - vals[1]:+.1f} from test (paper: -19.0 and -11.0).",
        ]
    L += [
        *_figure(study, "mc_by_split.png", "MC by split"),
        "",
        "### By material (paper Tables 4-5): fused detections matched to ground truth "
        f"(mask IoU >= {GOOD_IOU})",
        "",
        "| split | material | objects | MC box | MC mask | mask MC RGB-only | mask MC depth-only "
        "| depth-only - RGB-only |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for split in ("test", "test-novel"):
        s = d["splits"].get(split)
        if s is None:
            continue
        for material, m in s["mc"]["by_material"].items():
            gap = (
                None
                if m["mask_rgb"] is None or m["mask_depth"] is None
                else m["mask_depth"] - m["mask_rgb"]
            )
            L.append(
                f"| {split} | {material} | {m['objects']} | {_f(m['box'], 100)} "
                f"| {_f(m['mask'], 100)} | {_f(m['mask_rgb'], 100)} | {_f(m['mask_depth'], 100)} "
                f"| {_f(gap, 100)} |"
            )
    s = d["splits"].get("test-novel") or d["splits"].get("test")
    if s and s["mc"]["by_material"]:
        ranked = sorted(
            ((m, v) for m, v in s["mc"]["by_material"].items() if v["mask"] is not None),
            key=lambda mv: mv[1]["mask"],
        )
        if ranked:
            lo, hi = ranked[0], ranked[-1]
            L += [
                "",
                f"Lowest mask MC: {lo[0]} ({_f(lo[1]['mask'], 100)}); highest: {hi[0]} "
                f"({_f(hi[1]['mask'], 100)}).",
            ]
    return [*L, ""]


def _reliability_md(study: dict[str, Any]) -> list[str]:
    rel = study.get("reliability")
    L = ["## Reliability indicator: MC vs confidence", ""]
    if not rel or not rel["by_split"]:
        return [*L, "Not measured (the bundled default model or the test split is missing).", ""]
    L += [
        f"Fused detections (score >= {study['score_threshold']}) are *bad* when their best mask "
        f"IoU with ground truth is < {GOOD_IOU}. AUROC: probability that a random bad "
        "detection is ranked less trustworthy than a random good one (0.5 = chance). AURC: "
        "area under the risk-coverage curve (lower is better).",
        "",
        "| split | detections | bad | AUROC 1 - MC mask | AUROC 1 - MC box | AUROC 1 - confidence "
        "| AURC MC mask | AURC confidence |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for split, r in rel["by_split"].items():
        a = r["auroc"]
        L.append(
            f"| {split} | {r['detections']} | {r['bad']} | {_f(a['mc_mask'], 1, 3)} "
            f"| {_f(a['mc_box'], 1, 3)} | {_f(a['confidence'], 1, 3)} "
            f"| {_f(r['aurc']['mc_mask'], 1, 3)} | {_f(r['aurc']['confidence'], 1, 3)} |"
        )
    t = rel["by_split"].get("test")
    if t and t["auroc"]["mc_mask"] is not None and t["auroc"]["confidence"] is not None:
        diff = t["auroc"]["mc_mask"] - t["auroc"]["confidence"]
        word = "better" if diff > 0 else "worse" if diff < 0 else "no better"
        ci = t.get("auroc_diff_ci")
        sig = ""
        if ci:
            sig = (
                " (the 95% bootstrap interval of the difference excludes 0)"
                if ci[0] > 0 or ci[1] < 0
                else f" (but the 95% bootstrap interval [{ci[0]:+.3f}, {ci[1]:+.3f}] includes 0)"
            )
        L += [
            "",
            f"On test, 1 - MC mask separates bad from good detections {word} than 1 - confidence"
            f": AUROC {t['auroc']['mc_mask']:.3f} vs {t['auroc']['confidence']:.3f} "
            f"({diff:+.3f}){sig}.",
        ]
        if t["bad"] < MIN_BAD_FOR_CLAIMS:
            L.append(f"Only {t['bad']} bad detections: indicative, not conclusive.")
    L += [
        *_figure(study, "risk_coverage.png", "risk-coverage"),
        *_figure(study, "reliability_diagram.png", "reliability diagram"),
        "",
    ]
    return L


def _faults_md(study: dict[str, Any]) -> list[str]:
    from model_export.faults import FAULTS

    faults = study.get("faults")
    L = ["## Sensor faults (bundled default model)", ""]
    if not faults:
        return [*L, "Not measured (the bundled default model or the test split is missing).", ""]
    thr = study.get("reliability", {}).get("threshold", {}).get("mc_mask")
    n = study["scenes"].get("faults", 0)
    L += [
        f"The first {n} test scenes, each fault applied to the raw frame (stored size) before "
        "preprocessing. *Health on*: the service's `check_rgb` / `check_depth` "
        "(`service/perception/sensor_health.py`, default `HealthThresholds`) decide presence; "
        "a failed modality is zeroed with presence 0 and the image runs in degraded mode, where "
        "the service computes no MC (all objects are pick-unsafe under the default "
        "`degraded_policy`). *Health off*: presence is always [1, 1].",
        "",
        "| fault | what | health | modes (fused/RGB-only/depth-only/rejected) | box AP | mask AP "
        f"| image MC box | image MC mask | flagged MC mask < {_f(thr, 1, 2)} | health failures |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in faults.items():
        what = FAULTS[name].description if name in FAULTS else "clean frames"
        for state in ("off", "on"):
            s = r[state]
            m = s["modes"]
            modes = "/".join(
                str(m.get(k, 0)) for k in ("fused", "rgb_only", "depth_only", "rejected")
            )
            share = s["flagged_below_mc_threshold"]
            flagged = "n/a" if share is None else f"{100 * share:.1f}%"
            fails = ", ".join(f"{k} x{v}" for k, v in s["health_failures"].items()) or "-"
            L.append(
                f"| {name} | {what} | {state} | {modes} | {_f(s['ap']['box_ap'])} "
                f"| {_f(s['ap']['mask_ap'])} | {_f(s['image_mc_box'], 100)} "
                f"| {_f(s['image_mc_mask'], 100)} | {flagged} | {fails if state == 'on' else '-'} |"
            )
    clean = faults.get("none", {}).get("off", {}).get("ap", {}).get("mask_ap")
    L += ["", "What the health check buys (mask AP, health on minus off):", ""]
    for name, r in faults.items():
        if name == "none":
            continue
        on, off = r["on"]["ap"]["mask_ap"], r["off"]["ap"]["mask_ap"]
        flagged = sum(r["on"]["modes"].get(k, 0) for k in ("rgb_only", "depth_only", "rejected"))
        keep = f"; {_pct(on, clean):.0f}% of clean" if _pct(on, clean) is not None else ""
        L.append(
            f"- {name}: {on - off:+.1f} ({off:.1f} -> {on:.1f}{keep}); the check took a modality "
            f"away in {flagged} of {n} scenes."
        )
    return [*L, *_figure(study, "faults.png", "faults"), ""]


def _gates_md(study: dict[str, Any]) -> list[str]:
    g = study.get("gates")
    L = ["## Gate heatmaps (paper Figure 1)", ""]
    if not g or not g.get("summary"):
        return [*L, "Not measured (needs the gated bundled default model and the test split).", ""]
    L += [
        f"Fused-pass gate weight per modality at stride 8, averaged over channels, for the first "
        f"{g['scenes']} test scenes (yellow high, purple low). An absent modality is masked out "
        "of the gate softmax, so its weight is 0 by construction and the present one gets 1.",
        "",
        "| condition | mean RGB gate | mean depth gate |",
        "|---|---|---|",
    ]
    for cond, v in g["summary"].items():
        L.append(f"| {cond} | {v['rgb']:.3f} | {v['depth']:.3f} |")
    both = g["summary"].get("both")
    if both:
        lead = "RGB" if both["rgb"] > both["depth"] else "depth"
        L += [
            "",
            f"With both inputs the gates favour {lead} on average "
            f"({max(both['rgb'], both['depth']):.2f} vs {min(both['rgb'], both['depth']):.2f}): "
            + ("as in" if lead == "RGB" else "unlike")
            + " the paper, whose gates favour RGB with depth weighted at object edges.",
        ]
    return [*L, *_figure(study, "gates.png", "gate heatmaps"), ""]


# -- CLI ------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data-root",
        type=Path,
        default=Path("data"),
        help="folder with the splits train/, val/, test/, test-novel/ (mmrnet sim layout)",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("docs/study"), help="where report.md, study.json, *.png go"
    )
    parser.add_argument(
        "--runs",
        type=Path,
        default=Path("runs"),
        help="folder of training runs: RUNS/<variant>/last.pt for variants " + ", ".join(VARIANTS),
    )
    parser.add_argument(
        "--checkpoint",
        action="append",
        metavar="VARIANT=PATH",
        help="use this checkpoint for a variant (repeatable; overrides --runs)",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=list(VARIANTS),
        choices=list(VARIANTS),
        help="variants the study covers",
    )
    parser.add_argument(
        "--train",
        action="store_true",
        help="train (or resume) the comparison variants (all but the bundled default) without a "
        "complete checkpoint into RUNS/<variant>, with the schedule of an existing comparison run "
        "unless --train-* say otherwise",
    )
    parser.add_argument("--train-profile", help="mmrnet train --profile for --train (cpu, gpu)")
    parser.add_argument("--train-steps", type=int, help="mmrnet train --steps for --train")
    parser.add_argument("--time-budget", type=float, help="minutes per training run (--train)")
    parser.add_argument(
        "--seed", type=int, help="training seed for --train (unset: the reference run's, else 0)"
    )
    parser.add_argument(
        "--limit", type=int, help="evaluate only the first N scenes of each split (unset: all)"
    )
    parser.add_argument(
        "--train-scenes",
        type=int,
        help="scenes of the train split for the MC-by-split table (unset: --limit, else 300)",
    )
    parser.add_argument(
        "--fault-scenes", type=int, default=50, help="test scenes per sensor fault (0: skip)"
    )
    parser.add_argument("--gate-scenes", type=int, default=3, help="scenes in the gate figure")
    parser.add_argument(
        "--score-threshold",
        type=float,
        default=0.5,
        help="detections at or above this take part in MC and reliability (the service's default)",
    )
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (torch, OpenCV)")


def _hardware() -> str:
    try:
        import torch

        if torch.cuda.is_available():
            return torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return f"{platform.processor() or platform.machine()} CPU, {os.cpu_count()} cores"


def _service_default_mc_mask() -> float:
    from service.settings import Settings

    return float(Settings.model_fields["mc_mask_threshold"].default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def run(args: argparse.Namespace) -> int:
    import cv2
    import torch

    t0 = time.monotonic()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoints = find_checkpoints(args)
    study: dict[str, Any] = {
        "command": getattr(args, "command_line", "mmrnet study"),
        "generated": time.strftime("%Y-%m-%d %H:%M"),
        "hardware": _hardware(),
        "threads": args.threads,
        "score_threshold": args.score_threshold,
        "service_default_mc_mask": _service_default_mc_mask(),
        "requested": list(args.variants),
        "variants": {},
        "trained_now": {},
    }
    if args.train:
        study["trained_now"] = train_missing(args, checkpoints)
    missing = [k for k, p in checkpoints.items() if p is None]
    if missing:
        print(f"[study] not trained (reported as such): {', '.join(missing)}", flush=True)
    for key, path in checkpoints.items():
        if path is not None:
            print(f"[study] evaluating {key}: {path}", flush=True)
            study["variants"][key] = evaluate_variant(key, path, args, study)
    study["scenes"] = {
        s: next(
            (e["splits"][s]["num_scenes"] for e in study["variants"].values() if s in e["splits"]),
            0,
        )
        for s in SPLITS
    }
    study["scenes"]["faults"] = study.get("fault_scenes", 0)
    study["claims"] = claims(study)
    figures = plot_tables(study, args.out)
    test_rel = study.get("reliability", {}).get("by_split", {}).get("test")
    if test_rel and test_rel["detections"]:
        figures += plot_reliability(test_rel, args.out)
    if study.get("gates", {}).get("figure"):
        figures.append("gates.png")
    study["figures"] = figures
    study["wall_s"] = time.monotonic() - t0
    (args.out / "study.json").write_text(json.dumps(study, indent=2, default=_json_default) + "\n")
    report = render_report(study)
    (args.out / "report.md").write_text(report)
    thr = study.get("reliability", {}).get("threshold", {}).get("mc_mask")
    print(report)
    print(
        f"[study] wrote {args.out / 'report.md'}, {args.out / 'study.json'}, {len(figures)} figures"
    )
    print(
        "[study] RECOMMENDED mc_mask_threshold = "
        + (f"{thr:.2f}" if thr is not None else "none (see report)"),
        flush=True,
    )
    return 0
