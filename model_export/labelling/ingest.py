"""``mmrnet label-import``: a labelling tool's COCO export, joined back to its job, as the
dataset layout ``mmrnet train`` and ``mmrnet eval`` read (docs/contracts.md section 1).

```
OUT/
  train/    annotations.json, rgb/000042.png, depth/000042.png (16-bit mm)
  heldout/  the same layout: frames of scenes that never appear in train
```

The export is joined to the job by file *basename*: CVAT writes ``file_name`` as the task's
frame name (``000042.png``, or with the folders it was uploaded in), Label Studio as
``images/<name>``, and Label Studio renames some files on the way (a browser upload
``1a2b3c4d-000042.png``, a download into its cache ``1a2b3c4d__000042.png``, a download next to
a namesake ``000042_3f4e.png``): those marks are stripped when the plain name is a job frame.

Everything is checked before anything is written, and every problem is reported at once, each
naming the file and the id: an image that is not a job frame, one of another size than captured
(its polygons would not fit the depth), empty or repeated image and annotation ids, two images
naming one frame, annotations of an unknown image or category, masks that are missing (a box
only), malformed or cover no pixel. The job and the capture are only read.

Split by scene: the capture has no notion of a scene (each request is one frame; a client may
photograph one bin arrangement several times, and nothing in the request says so), so by default
one frame is one scene. ``--scene-pattern`` names scenes from the request id (``X-Request-Id``),
for clients that encode the bin or the arrangement in it; frames of one scene always share a
split. A scene is held out when a hash of the seed and its name falls below the held-out
fraction: a scene keeps its split when more frames are labelled and imported again, so a model
fine-tuned on one import is never evaluated on its own training scenes in the next.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import unquote

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from model_export.labelling.geometry import segmentation_mask
from model_export.labelling.job import (
    FRAMES,
    JOB_GENERATOR,
    LabellingError,
    fresh_output,
    publish,
    read_json,
)
from service.perception.masks import encode_rle, rle_for_pycocotools
from service.perception.preprocess import depth_png_to_metres

GENERATOR = "mmrnet label-import"
SPLITS = ("train", "heldout")
DEPTH_UNIT_M = 0.001  # the layout's depth unit: 16-bit millimetres
MATERIAL = "unknown"  # docs/contracts.md: imported data without material tags
# How Label Studio renames a file on its way to an export: a browser upload, a file it
# downloads into its cache, one it downloads next to a file of the same name.
LABEL_STUDIO_RENAMES = (  # (renamed, the original name)
    (re.compile(r"[0-9a-f]{8}-(.+)"), r"\1"),
    (re.compile(r"[0-9a-f]{8}__(.+)"), r"\1"),
    (re.compile(r"(.+)_[0-9a-f]{4}(\.\w+)"), r"\1\2"),
)
MAX_PROBLEMS = 50  # reported before "... and N more": a wrong file gives one per image


@dataclass(frozen=True)
class Frame:
    """One frame of the job (``mmrnet/frames.json``)."""

    name: str
    rgb: Path
    depth: Path
    width: int
    height: int
    depth_unit_m: float
    intrinsics: dict[str, float] | None
    capture: dict[str, Any]
    capture_id: int


@dataclass
class Labelled:
    """A frame with the labeller's masks (compressed RLE: a thousand frames of full-size masks
    would not fit in memory)."""

    frame: Frame
    tool_image_id: int
    rles: list[dict[str, Any]] = field(default_factory=list)
    tool_ids: list[int] = field(default_factory=list)


@dataclass
class ImportedSplit:
    """What label-import wrote to one side (train or held-out)."""

    frames: int = 0
    scenes: int = 0
    objects: int = 0


@dataclass
class ImportSummary:
    splits: dict[str, ImportedSplit]
    unlabelled: int  # job frames the export does not list
    empty: int  # frames the labeller left without objects (kept: an empty bin is a scene)


def read_job(job: Path) -> dict[str, Frame]:
    path = job / FRAMES
    data = read_json(path)
    if not isinstance(data, dict) or data.get("generator") != JOB_GENERATOR:
        raise LabellingError([f"{path}: not a label-export job (generator {JOB_GENERATOR!r})"])
    return {
        name: Frame(
            name=name,
            rgb=job / f["rgb"],
            depth=job / f["depth"],
            width=int(f["width"]),
            height=int(f["height"]),
            depth_unit_m=float(f["depth_unit_m"]),
            intrinsics=f.get("intrinsics"),
            capture=f.get("capture", {}),
            capture_id=int(f["capture_id"]),
        )
        for name, f in data["frames"].items()
    }


def frame_name(file_name: str, frames: dict[str, Frame]) -> str | None:
    """The job frame an export's ``file_name`` names, by basename (module docstring)."""
    base = unquote(file_name).replace("\\", "/").rsplit("/", 1)[-1]
    if base in frames:
        return base
    for renamed, original in LABEL_STUDIO_RENAMES:
        match = renamed.fullmatch(base)
        if match and match.expand(original) in frames:
            return match.expand(original)
    return None


def is_id(value: Any) -> bool:
    """A COCO id: an integer (JSON ``true`` is not one), so ``null``, ``""`` and ``"3"`` fail."""
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def check_segmentation(segmentation: Any, height: int, width: int) -> str | None:
    """Why ``segmentation`` is not a mask of a ``height`` x ``width`` image, or None."""
    if segmentation in (None, [], [[]], {}):
        return "has no mask (a box only? draw a polygon or a mask)"
    if isinstance(segmentation, list):
        for k, polygon in enumerate(segmentation):
            if not isinstance(polygon, list) or not all(_is_number(v) for v in polygon):
                return f"polygon {k} is not a list of finite numbers"
            if len(polygon) % 2 or len(polygon) < 6:
                return f"polygon {k} has {len(polygon)} coordinates: it needs >= 3 (x, y) points"
        return None
    if isinstance(segmentation, dict):
        size, counts = segmentation.get("size"), segmentation.get("counts")
        if size != [height, width]:
            return f"RLE size {size} is not the image's [height, width] {[height, width]}"
        if isinstance(counts, list) and all(is_id(c) and c >= 0 for c in counts):
            return None if sum(counts) == height * width else "RLE counts do not cover the image"
        return None if isinstance(counts, str) and counts else "RLE counts are malformed"
    return "segmentation is neither polygons nor RLE"


def _join_images(
    coco: dict[str, Any], source: Path, job: Path, frames: dict[str, Frame]
) -> tuple[dict[int, Labelled], set[int], list[str]]:
    """Export images joined to job frames, the ids of listed images that failed, problems."""
    problems: list[str] = []
    joined: dict[int, Labelled] = {}
    failed: set[int] = set()
    seen_ids: dict[int, int] = {}
    seen_frames: dict[str, int] = {}
    for i, image in enumerate(coco["images"]):
        if not isinstance(image, dict):
            problems.append(f"{source}: images[{i}] is not an object")
            continue
        image_id, file_name = image.get("id"), image.get("file_name")
        where = f"{source}: image id {image_id!r} ({file_name})"
        if not is_id(image_id):
            problems.append(f"{where}: images[{i}] has an empty or non-integer id")
            continue
        if image_id in seen_ids:
            problems.append(f"{where}: id repeated (images[{seen_ids[image_id]}] and [{i}])")
            continue
        seen_ids[image_id] = i
        failed.add(image_id)  # until it passes every check
        name = frame_name(file_name, frames) if isinstance(file_name, str) else None
        if name is None:
            problems.append(f"{where}: missing image file: no frame of that name in job {job}")
            continue
        if name in seen_frames:
            problems.append(f"{where}: frame {name} is also image id {seen_frames[name]}")
            continue
        seen_frames[name] = image_id
        frame = frames[name]
        size = (image.get("width"), image.get("height"))
        if size != (frame.width, frame.height):
            problems.append(
                f"{where}: {size[0]}x{size[1]} in the export, {frame.width}x{frame.height} as "
                "captured (resized in the tool? its masks would not fit the depth)"
            )
            continue
        missing = [p for p in (frame.rgb, frame.depth) if not p.is_file()]
        if missing:
            problems.append(f"{where}: missing image file {missing[0]} in the job")
            continue
        failed.discard(image_id)
        joined[image_id] = Labelled(frame, image_id)
    return joined, failed, problems


def parse_export(source: Path, job: Path, frames: dict[str, Frame]) -> dict[int, Labelled]:
    """The export's frames with their masks, by tool image id. Raises ``LabellingError`` with
    every problem found (module docstring)."""
    from tqdm import tqdm  # the train extra's: `mmrnet --help` loads without it

    coco = read_json(source)
    if not isinstance(coco, dict) or not all(
        isinstance(coco.get(k), list) for k in ("images", "annotations", "categories")
    ):
        raise LabellingError([f"{source}: not COCO (needs lists images, annotations, categories)"])
    # Class-agnostic: every declared category is an object.
    categories = {c.get("id") for c in coco["categories"] if isinstance(c, dict)}
    joined, failed, problems = _join_images(coco, source, job, frames)
    seen: set[int] = set()
    for i, ann in enumerate(tqdm(coco["annotations"], desc="label-import: masks", leave=False)):
        if not isinstance(ann, dict):
            problems.append(f"{source}: annotations[{i}] is not an object")
            continue
        ann_id, image_id = ann.get("id"), ann.get("image_id")
        where = f"{source}: annotation id {ann_id!r} (image id {image_id!r})"
        if not is_id(ann_id):
            problems.append(f"{where}: annotations[{i}] has an empty or non-integer id")
            continue
        if ann_id in seen:
            problems.append(f"{where}: id repeated")
            continue
        seen.add(ann_id)
        if image_id in failed:
            continue  # its image's problem is reported once
        if image_id not in joined:
            problems.append(f"{where}: points to an image id the export does not list")
            continue
        if ann.get("category_id") not in categories:
            problems.append(f"{where}: category_id {ann.get('category_id')!r} is not declared")
            continue
        labelled = joined[image_id]
        h, w = labelled.frame.height, labelled.frame.width
        segmentation = ann.get("segmentation")
        problem = check_segmentation(segmentation, h, w)
        if problem is not None:
            problems.append(f"{where}: {problem}")
            continue
        try:
            mask = segmentation_mask(segmentation, h, w)
        except ValueError as exc:  # pycocotools on a compressed RLE string that is not one
            problems.append(f"{where}: RLE counts are malformed ({exc})")
            continue
        if not mask.any():
            problems.append(f"{where}: degenerate: its mask covers no pixel")
            continue
        labelled.rles.append(encode_rle(mask[None].astype(bool))[0])
        labelled.tool_ids.append(ann_id)
    if problems:
        more = (
            [f"... and {len(problems) - MAX_PROBLEMS} more"] if len(problems) > MAX_PROBLEMS else []
        )
        raise LabellingError(problems[:MAX_PROBLEMS] + more)
    return joined


def scene_of(frame: Frame, pattern: re.Pattern[str] | None) -> str | None:
    """The scene ``frame`` belongs to: its own (the frame name) without a pattern, else the
    pattern's first group (or whole match) in the request id; None where it does not match."""
    if pattern is None:
        return frame.name
    match = pattern.search(str(frame.capture.get("request_id", "")))
    if match is None:
        return None
    return match.group(1) if pattern.groups else match.group(0)


def heldout_scenes(scenes: Iterable[str], fraction: float, seed: int) -> set[str]:
    """The scenes held out: those whose hash draw falls below ``fraction`` (module
    docstring). With two scenes or more and a positive fraction, at least one is held out and
    at least one is trained on, whatever the draws of a small set."""
    draw = {
        s: int.from_bytes(hashlib.sha256(f"{seed}:{s}".encode()).digest()[:8], "big") / 2**64
        for s in scenes
    }
    held = {s for s, u in draw.items() if u < fraction}
    if fraction > 0 and len(draw) >= 2:
        ordered = sorted(draw, key=draw.__getitem__)
        if not held:
            held = {ordered[0]}
        elif len(held) == len(draw):
            held.discard(ordered[-1])
    return held


def depth_png_mm(frame: Frame) -> bytes:
    """The frame's depth as the layout stores it (16-bit millimetres, 0 invalid): the captured
    bytes where they are millimetres already, else converted from the capture's unit."""
    data = frame.depth.read_bytes()
    if math.isclose(frame.depth_unit_m, DEPTH_UNIT_M, rel_tol=1e-9):
        return data
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    mm = np.nan_to_num(depth_png_to_metres(raw, frame.depth_unit_m) / DEPTH_UNIT_M, nan=0.0)
    mm = np.where(mm > np.iinfo(np.uint16).max, 0, np.rint(mm))  # past 65.5 m: invalid
    ok, buf = cv2.imencode(".png", mm.astype(np.uint16))
    if not ok:
        raise OSError(f"{frame.depth}: PNG encoding failed")
    return buf.tobytes()


def write_split(
    root: Path, items: list[tuple[Labelled, str]], info: dict[str, Any], source: Path
) -> ImportedSplit:
    from tqdm import tqdm  # the train extra's: `mmrnet --help` loads without it

    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True)
    images, annotations = [], []
    for labelled, scene in tqdm(items, desc=f"label-import: {info['split']}", leave=False):
        frame = labelled.frame
        stem = PurePosixPath(frame.name).stem
        shutil.copyfile(frame.rgb, root / "rgb" / f"{stem}.png")
        (root / "depth" / f"{stem}.png").write_bytes(depth_png_mm(frame))
        image: dict[str, Any] = {
            "id": frame.capture_id,
            "file_name": f"rgb/{stem}.png",
            "depth_file_name": f"depth/{stem}.png",
            "width": frame.width,
            "height": frame.height,
            "depth_unit_m": DEPTH_UNIT_M,
            "split_group": scene,  # the scene the split kept together
            "capture": frame.capture,
            "labels": {"file": source.name, "image_id": labelled.tool_image_id},
        }
        if frame.intrinsics is not None:
            image["intrinsics"] = frame.intrinsics
        images.append(image)
        for rle, tool_id in zip(labelled.rles, labelled.tool_ids, strict=True):
            coco_rle = rle_for_pycocotools(rle)
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": frame.capture_id,
                    "category_id": 1,
                    "segmentation": rle,
                    "bbox": [float(v) for v in mask_utils.toBbox(coco_rle)],
                    "area": int(mask_utils.area(coco_rle)),
                    "iscrowd": 0,  # a CVAT brush mask comes as iscrowd 1; here it is an object
                    "material": MATERIAL,
                    "labels_annotation_id": tool_id,
                }
            )
    info = {**info, "num_scenes": len(images)}
    if images:
        info.update(height=images[0]["height"], width=images[0]["width"])
    coco = {
        "info": info,
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "object"}],
    }
    (root / "annotations.json").write_text(json.dumps(coco, indent=1), encoding="utf-8")
    return ImportedSplit(
        frames=len(images), scenes=len({s for _, s in items}), objects=len(annotations)
    )


def import_labels(
    source: Path,
    job: Path,
    out: Path,
    heldout_fraction: float,
    seed: int,
    scene_pattern: str | None = None,
) -> ImportSummary:
    """Write ``out``/train and ``out``/heldout from the export ``source`` of ``job``. Raises
    ``LabellingError`` (nothing written) for any problem of the export or the job."""
    if not 0.0 <= heldout_fraction < 1.0:
        raise LabellingError([f"--heldout-fraction {heldout_fraction}: must be in [0, 1)"])
    pattern = re.compile(scene_pattern) if scene_pattern else None
    frames = read_job(job)
    joined = parse_export(source, job, frames)
    scenes = {image_id: scene_of(lab.frame, pattern) for image_id, lab in joined.items()}
    unmatched = [joined[i].frame for i, s in scenes.items() if s is None]
    if unmatched:
        raise LabellingError(
            [
                f"{job / FRAMES}: frame {f.name}: request id {f.capture.get('request_id')!r} "
                f"does not match --scene-pattern {scene_pattern!r}"
                for f in unmatched[:MAX_PROBLEMS]
            ]
        )
    held = heldout_scenes({s for s in scenes.values() if s}, heldout_fraction, seed)
    by_split: dict[str, list[tuple[Labelled, str]]] = {split: [] for split in SPLITS}
    for image_id in sorted(joined, key=lambda i: joined[i].frame.capture_id):
        scene = scenes[image_id] or ""
        by_split["heldout" if scene in held else "train"].append((joined[image_id], scene))
    tmp = fresh_output(out)
    try:
        summaries = {
            split: write_split(
                tmp / split,
                items,
                {
                    "split": split,
                    "seed": seed,
                    "heldout_fraction": heldout_fraction,
                    "scene_pattern": scene_pattern,
                    "object_pool": "real: labelled captures",
                    "generator": GENERATOR,
                    "source": str(source.resolve()),
                    "job": str(job.resolve()),
                },
                source,
            )
            for split, items in by_split.items()
        }
        publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ImportSummary(
        splits=summaries,
        unlabelled=len(frames) - len(joined),
        empty=sum(not lab.rles for lab in joined.values()),
    )
