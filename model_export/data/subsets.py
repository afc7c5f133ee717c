"""Subsets of a split in the dataset layout, without copying its images.

``mmrnet subset`` makes one by scene range: a simulated cell's labelled and held-out frames
(docs/cell.md), or any split's first scenes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def scene_of(image: dict[str, Any]) -> str:
    """The scene an image belongs to: its ``split_group`` (``mmrnet label-import`` records
    one), else the image itself."""
    return str(image.get("split_group", image["id"]))


def write_subset(root: Path, images: list[dict[str, Any]], out: Path) -> Path:
    """``images`` of split ``root`` as a split of their own at ``out``: an ``annotations.json``
    of theirs beside links to ``root``'s image folders."""
    coco = json.loads((root / "annotations.json").read_text())
    ids = {im["id"] for im in images}
    out.mkdir(parents=True)
    folders = {Path(im[key]).parts[0] for im in images for key in ("file_name", "depth_file_name")}
    for folder in folders:
        (out / folder).symlink_to((root / folder).resolve(), target_is_directory=True)
    annotations = [a for a in coco["annotations"] if a["image_id"] in ids]
    info = {**coco.get("info", {}), "num_scenes": len(images), "subset_of": str(root)}
    (out / "annotations.json").write_text(
        json.dumps({**coco, "info": info, "images": images, "annotations": annotations})
    )
    return out


def split_scenes(root: Path, out: Path, seed: int) -> tuple[Path, Path]:
    """``root``'s scenes in two halves drawn by ``seed``, ``out/fit`` and ``out/report``;
    frames of one scene stay together."""
    images = json.loads((root / "annotations.json").read_text())["images"]
    scenes = sorted({scene_of(im) for im in images})
    if len(scenes) < 2:
        raise SystemExit(
            f"{root} has {len(scenes)} scene(s): the risk needs two, to fit and report"
        )
    order = np.random.default_rng(seed).permutation(len(scenes))
    fit = {scenes[i] for i in order[: len(scenes) // 2]}
    return (
        write_subset(root, [im for im in images if scene_of(im) in fit], out / "fit"),
        write_subset(root, [im for im in images if scene_of(im) not in fit], out / "report"),
    )


def scene_range(text: str) -> slice:
    """``START:STOP`` (either may be left out, as in Python) -> a slice of a split's scenes."""
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return slice(int(start) if start else None, int(stop) if stop else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not START:STOP (e.g. 200:300)") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="the split to take scenes of")
    parser.add_argument(
        "--scenes",
        type=scene_range,
        required=True,
        help="START:STOP, the scenes in the split's order as a Python slice (200:300: the "
        "201st to the 300th; :200 the first 200)",
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="the subset's folder (must not exist)"
    )


def run(args: argparse.Namespace) -> int:
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: a subset is written to a new folder")
    images = json.loads((args.data / "annotations.json").read_text())["images"]
    chosen = images[args.scenes]
    if not chosen:
        raise SystemExit(f"{args.data} has no scenes in {args.scenes.start}:{args.scenes.stop}")
    write_subset(args.data, chosen, args.out)
    print(f"wrote {args.out}: {len(chosen)} of {len(images)} scenes of {args.data} (linked)")
    return 0
