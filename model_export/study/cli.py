"""The ``mmrnet study`` command: options, then runs -> evaluation -> claims -> figures -> report.

``study.json`` is the :class:`~model_export.study.result.StudyResult`; ``report.md`` is rendered
from it alone, so a saved ``study.json`` re-renders the same report.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

from model_export.common.machine import hardware_description
from model_export.study.claims import claims
from model_export.study.figures import plot_figures
from model_export.study.options import StudyOptions
from model_export.study.report import render_report
from model_export.study.result import GateMap, StudyResult
from model_export.study.variants import SPLITS, VARIANTS
from service.settings import Settings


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
    parser.add_argument(
        "--require-service-default",
        action="store_true",
        help="exit 3 (after writing the report) unless the service already defaults to the "
        "chosen MC threshold: what the release script checks before measuring the served policy",
    )


def service_default_mc_mask() -> float:
    return float(Settings.model_fields["mc_mask_threshold"].default)


def run(args: argparse.Namespace) -> int:
    # torch: imported by the command, not by `mmrnet --help`.
    import torch

    from model_export.study.evaluation import evaluate_variant
    from model_export.study.runs import find_checkpoints, train_missing

    t0 = time.monotonic()
    options = StudyOptions.from_args(args)
    torch.set_num_threads(options.threads)
    cv2.setNumThreads(options.threads)
    options.out.mkdir(parents=True, exist_ok=True)
    checkpoints = find_checkpoints(options)
    study = StudyResult(
        command=options.command,
        generated=time.strftime("%Y-%m-%d %H:%M"),
        hardware=hardware_description(),
        threads=options.threads,
        score_threshold=options.score_threshold,
        service_default_mc_mask=service_default_mc_mask(),
        requested=list(options.variants),
    )
    if options.train:
        study.trained_now = train_missing(options, checkpoints)
    missing = [k for k, p in checkpoints.items() if p is None]
    if missing:
        print(f"[study] not trained (reported as such): {', '.join(missing)}", flush=True)
    gate_maps: list[GateMap] = []
    for key, path in checkpoints.items():
        if path is None:
            continue
        print(f"[study] evaluating {key}: {path}", flush=True)
        study.variants[key], bundled = evaluate_variant(key, path, options)
        if bundled is not None:
            study.reliability, study.gates = bundled.reliability, bundled.gates
            study.faults, study.fault_scenes = bundled.faults, bundled.fault_scenes
            gate_maps = bundled.gate_maps
    study.scenes = {
        s: next((v.splits[s].num_scenes for v in study.variants.values() if s in v.splits), 0)
        for s in SPLITS
    }
    study.scenes["faults"] = study.fault_scenes or 0
    study.claims = claims(study)
    study.figures = plot_figures(study, gate_maps, options.out)
    study.wall_s = time.monotonic() - t0
    write_study(study, options.out)
    report = (options.out / "report.md").read_text()
    thr = None if study.reliability is None else study.reliability.threshold.mc_mask
    print(report)
    print(f"[study] wrote {options.out / 'report.md'}, {options.out / 'study.json'}, "
          f"{len(study.figures)} figures")  # fmt: skip
    print(
        "[study] RECOMMENDED mc_mask_threshold = "
        + (f"{thr:.2f}" if thr is not None else "none (see report)"),
        flush=True,
    )
    if args.require_service_default and thr != study.service_default_mc_mask:
        print(
            f"[study] the service defaults to mc_mask_threshold {study.service_default_mc_mask}: "
            "set the chosen value in service/settings.py (and docs/api.md), then go on",
            file=sys.stderr,
        )
        return 3
    return 0


def write_study(study: StudyResult, out: Path) -> None:
    """``study.json`` and the ``report.md`` rendered from it."""
    (out / "study.json").write_text(json.dumps(study.to_json(), indent=2) + "\n")
    (out / "report.md").write_text(render_report(study))
