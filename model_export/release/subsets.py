"""Subsets of a split in the dataset layout, without copying its images."""

from __future__ import annotations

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
    (out / "annotations.json").write_text(
        json.dumps({**coco, "images": images, "annotations": annotations})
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
