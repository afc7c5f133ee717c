"""The labelling round trip's two commands, ``mmrnet label-export`` and ``mmrnet label-import``
(docs/cell.md). Both exit 2 with one line per problem, each naming the file and the id, for an
input they refuse; neither writes anything then, and neither ever writes to the capture."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model_export.labelling.geometry import MIN_POLYGON_AREA, TOLERANCE
from model_export.labelling.ingest import import_labels
from model_export.labelling.job import LabellingError, export_job

EXIT_BAD_INPUT = 2


def _refused(exc: LabellingError) -> int:
    for problem in exc.problems:
        print(f"error: {problem}", file=sys.stderr)
    return EXIT_BAD_INPUT


class LabelExport:
    """Export a capture directory as a labelling job, the service's masks as COCO drafts.

    Images and polygon drafts for CVAT's "COCO 1.0" import and Label Studio's COCO converter.
    """

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("capture", type=Path, help="a capture directory (MMRNET_CAPTURE_DIR)")
        parser.add_argument("--out", required=True, type=Path, help="job directory to create")
        parser.add_argument(
            "--min-area",
            type=float,
            default=MIN_POLYGON_AREA,
            help="draft polygons smaller than this (px) are specks and dropped",
        )
        parser.add_argument(
            "--tolerance",
            type=float,
            default=TOLERANCE,
            help="polygon simplification (px): larger gives fewer vertices to drag",
        )

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        try:
            s = export_job(args.capture, args.out, args.min_area, args.tolerance)
        except LabellingError as exc:
            return _refused(exc)
        print(f"wrote {args.out}: {s.frames} frames, {s.drafts} draft masks")
        if s.specks_dropped:
            print(f"{s.specks_dropped} masks of the service were only specks: no draft for them")
        if s.evicted:
            print(f"{len(s.evicted)} scenes were evicted by the service while exporting: skipped")
        return 0


class LabelImport:
    """Import a labelling tool's COCO export of a job as train and held-out datasets.

    The dataset layout mmrnet train and mmrnet eval read, split by scene.
    """

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "coco",
            type=Path,
            help="the tool's COCO JSON (CVAT: annotations/instances_default.json; Label "
            "Studio: result.json)",
        )
        parser.add_argument("--job", required=True, type=Path, help="the label-export job")
        parser.add_argument("--out", required=True, type=Path, help="dataset directory to create")
        parser.add_argument(
            "--heldout-fraction",
            type=float,
            default=0.2,
            help="share of scenes held out (OUT/heldout, for mmrnet eval)",
        )
        parser.add_argument(
            "--seed", type=int, default=0, help="seed of the held-out draw (default 0)"
        )
        parser.add_argument(
            "--scene-pattern",
            help="regex on the request id naming a frame's scene (its first group, else the "
            "match): frames of one scene share a split; default: each frame is its own scene",
        )

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        try:
            s = import_labels(
                args.coco,
                args.job,
                args.out,
                args.heldout_fraction,
                args.seed,
                args.scene_pattern,
            )
        except LabellingError as exc:
            return _refused(exc)
        for split, n in s.splits.items():
            print(f"{args.out / split}: {n.frames} frames, {n.scenes} scenes, {n.objects} objects")
        if s.unlabelled:
            print(f"{s.unlabelled} frames of the job are not in the export (not labelled yet)")
        if s.empty:
            print(f"{s.empty} frames have no objects: kept as empty scenes")
        return 0
