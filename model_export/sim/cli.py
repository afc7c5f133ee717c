"""Generate a physics-simulated RGB-D bin-picking dataset (pybullet, CPU renderer).

Writes DIR/annotations.json (COCO, masks as compressed RLE, material tag and object id per
annotation), DIR/rgb/NNNNNN.png and DIR/depth/NNNNNN.png (16-bit, millimetres, 0 = invalid).
Re-running the same command resumes an interrupted run; the same seed gives identical files.
With ``--cell ID`` the scenes are those of one simulated cell (fixed mount, tote, light and
product catalogue drawn from the shifted domain; model_export/sim/cell.py).
"""

from __future__ import annotations

import argparse
import sys

from model_export.sim.pools import DEFAULT_SIZE, MAX_SIZE, POOLS, SPLITS, parse_size


def _size(text: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``mmrnet sim`` options."""
    seen = POOLS["seen"]
    parser.add_argument(
        "--out",
        required=True,
        default=argparse.SUPPRESS,  # no "(default: None)" in --help
        metavar="DIR",
        help="output folder; created if missing, resumed if it holds a partial run",
    )
    parser.add_argument(
        "--split",
        required=True,
        default=argparse.SUPPRESS,  # no "(default: None)" in --help
        choices=SPLITS,
        help=(
            f"which split to generate: train/val/test draw objects "
            f"{seen.start:03d}-{seen.stop - 1:03d} of pybullet_data/random_urdfs and the "
            "training ranges of camera, container and light; val-novel and test-novel draw "
            "disjoint objects and shifted ranges (docs/simulation.md); each split gets "
            "different scenes for the same seed. With --cell: val-novel or test-novel, the "
            "object pool of the cell's catalogue"
        ),
    )
    parser.add_argument(
        "--scenes",
        required=True,
        default=argparse.SUPPRESS,  # no "(default: None)" in --help
        type=int,
        metavar="N",
        help="number of scenes (images) to generate; scene i is the same whatever N is",
    )
    parser.add_argument(
        "--seed",
        required=True,
        default=argparse.SUPPRESS,  # no "(default: None)" in --help
        type=int,
        metavar="S",
        help="base random seed; the same seed, split and size give byte-identical files",
    )
    parser.add_argument(
        "--size",
        type=_size,
        default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}",  # argparse passes it through _size
        metavar="HxW",
        help=f"image height x width in pixels, at most {MAX_SIZE[0]}x{MAX_SIZE[1]}",
    )
    parser.add_argument(
        "--cell",
        type=int,
        default=None,
        metavar="ID",
        help="generate the scenes of simulated cell ID (0 or more): one camera mount, tote, "
        "light, exposure and product catalogue drawn once from the shifted domain for this "
        "seed and ID, the scenes varying which products lie in the bin, how many and how "
        "they fall (docs/simulation.md#cells)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=2,
        metavar="K",
        help="parallel worker processes, each with its own pybullet client",
    )
    parser.add_argument(
        "--preview",
        action="store_true",
        help="also write DIR/preview.png: RGB, colour-mapped depth (invalid pixels magenta) "
        "and instance outlines for the first few scenes",
    )
    parser.add_argument(
        "--no-progress",
        action="store_true",
        help="do not show the progress bar",
    )


def run(args: argparse.Namespace) -> int:
    """Generate the dataset described by ``args``; return the process exit status."""
    from model_export.sim.writer import SimError, generate

    height, width = args.size
    try:
        path = generate(
            args.out,
            args.split,
            args.scenes,
            args.seed,
            height=height,
            width=width,
            workers=args.workers,
            progress=not args.no_progress,
            cell=args.cell,
        )
    except SimError as exc:
        print(f"mmrnet sim: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    if args.preview:
        from model_export.sim.preview import write_preview

        print(f"wrote {write_preview(args.out)}")
    return 0
