"""``mmrnet label-export``: a capture directory as a labelling job CVAT and Label Studio import
as it is.

```
JOB/
  images/000042.png                    the captured RGB, byte for byte (what the labeller sees)
  annotations/instances_default.json   COCO instances: those images and the service's masks
                                       as polygon drafts (category "object"); CVAT's
                                       "COCO 1.0" import reads this layout as it is
  label_studio/coco.json               the same drafts without boxes, for Label Studio's COCO
                                       import (its converter makes every bbox a second region)
  mmrnet/frames.json                   what label-import joins back by file name: depth file,
                                       depth unit, intrinsics, the capture's request metadata
  mmrnet/depth/000042.png              the captured depth, byte for byte
```

Why copies, not references to the capture: the service keeps evicting its oldest scenes, and
labelling takes days; the job must hold everything the import needs. The capture directory is
only read: no lock taken (a lock file is a write), no index rewritten. A scene the service
evicts while the export reads it is skipped and reported.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import Any

from pycocotools import mask as mask_utils

from model_export.labelling.geometry import (
    MIN_POLYGON_AREA,
    TOLERANCE,
    mask_to_polygons,
    polygons_rle,
)
from service.dataplane import capture_store
from service.perception.masks import rle_for_pycocotools

JOB_ANNOTATIONS = PurePosixPath("annotations/instances_default.json")
LABEL_STUDIO_COCO = PurePosixPath("label_studio/coco.json")
LABEL_STUDIO_FIELDS = ("id", "image_id", "category_id", "segmentation", "iscrowd")
IMAGES = "images"
FRAMES = PurePosixPath("mmrnet/frames.json")
DEPTH = "mmrnet/depth"
JOB_GENERATOR = "mmrnet label-export"
# One class: the model is class-agnostic. Id 1, as COCO counts; CVAT's importer reads a
# category id 0 as "no label".
CATEGORIES = [{"id": 1, "name": "object", "supercategory": ""}]


class LabellingError(Exception):
    """What is wrong with an input, one line per problem, each naming the file and the id."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass
class ExportSummary:
    frames: int = 0
    drafts: int = 0
    specks_dropped: int = 0  # draft masks with nothing left but specks
    evicted: list[str] = field(default_factory=list)  # gone from the capture while exporting


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LabellingError([f"{path}: no such file"]) from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise LabellingError([f"{path}: not readable JSON ({exc})"]) from None


def fresh_output(out: Path) -> Path:
    """A temporary sibling of ``out`` to write into (renamed to ``out`` when complete, so a
    failed run leaves no half-written job or dataset). ``out`` must not exist or be empty."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise LabellingError([f"{out}: exists and is not an empty directory; choose another"])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.partial")
    tmp.mkdir()
    return tmp


def publish(tmp: Path, out: Path) -> None:
    if out.exists():  # the empty directory fresh_output accepted
        out.rmdir()
    os.replace(tmp, out)


def draft_annotations(
    response: dict[str, Any],
    size: tuple[int, int],
    source: Path,
    min_area: float,
    tolerance: float,
) -> tuple[list[dict[str, Any]], int]:
    """The response's objects as COCO polygon annotations (no ids yet) and how many were only
    specks. Raises ``LabellingError`` for a mask of another size than the frame."""
    height, width = size
    drafts, specks = [], 0
    for obj in response.get("objects", []):
        rle = obj["mask"]
        if list(rle["size"]) != [height, width]:
            problem = f"{source}: object {obj.get('id')} has a mask of size {rle['size']}"
            raise LabellingError([f"{problem}, the frame is {[height, width]}"])
        mask = mask_utils.decode(rle_for_pycocotools(rle))
        polygons = mask_to_polygons(mask, min_area, tolerance)
        if not polygons:
            specks += 1
            continue
        merged = polygons_rle(polygons, height, width)
        drafts.append(
            {
                "category_id": 1,
                "segmentation": polygons,
                "area": float(mask_utils.area(merged)),
                "bbox": [round(float(v), 2) for v in mask_utils.toBbox(merged)],
                "iscrowd": 0,
                # The service's confidence, a hint for the labeller; CVAT drops it (its importer
                # reads it as an attribute, and keeps only those its labels declare).
                "score": round(float(obj.get("score", 1.0)), 4),
                "attributes": {"occluded": False},
            }
        )
    return drafts, specks


def export_job(
    capture: Path,
    out: Path,
    min_area: float = MIN_POLYGON_AREA,
    tolerance: float = TOLERANCE,
) -> ExportSummary:
    """Write the labelling job of ``capture`` to ``out`` (module docstring). Raises
    ``LabellingError`` for a directory that is not a capture, or a non-empty ``out``."""
    index_path = capture / capture_store.ANNOTATIONS
    index = read_json(index_path)
    if not isinstance(index, dict) or index.get("info", {}).get("generator") != (
        capture_store.GENERATOR
    ):
        raise LabellingError(
            [
                f"{index_path}: not a capture index (info.generator is not "
                f"{capture_store.GENERATOR!r}); label-export reads MMRNET_CAPTURE_DIR's layout"
            ]
        )
    tmp = fresh_output(out)
    try:
        summary = _write_job(capture, index["images"], tmp, min_area, tolerance)
        publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _write_job(
    capture: Path,
    captured: list[dict[str, Any]],
    tmp: Path,
    min_area: float,
    tolerance: float,
) -> ExportSummary:
    from tqdm import tqdm  # the train extra's: `mmrnet --help` loads without it

    (tmp / IMAGES).mkdir()
    (tmp / DEPTH).mkdir(parents=True)
    summary = ExportSummary()
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    frames: dict[str, dict[str, Any]] = {}
    for entry in tqdm(sorted(captured, key=lambda im: int(im["id"])), desc="label-export"):
        meta = entry.get("capture", {})
        name = PurePosixPath(entry["file_name"]).name
        response_file = capture / meta["response_file"]
        try:
            rgb = (capture / entry["file_name"]).read_bytes()
            depth = (capture / entry["depth_file_name"]).read_bytes()
            response = json.loads(response_file.read_text(encoding="utf-8"))
        except FileNotFoundError:
            summary.evicted.append(name)
            continue
        size = (int(entry["height"]), int(entry["width"]))
        drafts, specks = draft_annotations(response, size, response_file, min_area, tolerance)
        (tmp / IMAGES / name).write_bytes(rgb)
        (tmp / DEPTH / name).write_bytes(depth)
        image_id = len(images) + 1
        images.append(
            {
                "id": image_id,
                "file_name": name,
                "width": size[1],
                "height": size[0],
                "license": 0,
                "date_captured": meta.get("time", ""),
            }
        )
        for draft in drafts:
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, **draft})
        frames[name] = {
            "capture_id": int(entry["id"]),
            "rgb": f"{IMAGES}/{name}",
            "depth": f"{DEPTH}/{name}",
            "width": size[1],
            "height": size[0],
            "depth_unit_m": float(entry.get("depth_unit_m", 0.001)),
            "intrinsics": entry.get("intrinsics"),
            "capture": {k: v for k, v in meta.items() if k not in ("response_file", "bytes")},
        }
        summary.frames += 1
        summary.drafts += len(drafts)
        summary.specks_dropped += specks
    now = datetime.now(UTC)
    coco = {
        "licenses": [{"id": 0, "name": "", "url": ""}],
        "info": {
            "description": f"mmrnet capture {capture.resolve()}: the service's masks as drafts",
            "contributor": JOB_GENERATOR,
            "version": "1.0",
            "year": now.year,
            "url": "",
            "date_created": now.isoformat(timespec="seconds"),
        },
        "categories": CATEGORIES,
        "images": images,
        "annotations": annotations,
    }
    (tmp / JOB_ANNOTATIONS).parent.mkdir()
    (tmp / JOB_ANNOTATIONS).write_text(json.dumps(coco, indent=1), encoding="utf-8")
    # CVAT's importer requires bbox on every annotation; Label Studio's adds a rectangle region
    # for each one it sees, which would come back as a box-only annotation per object.
    polygons_only = [{k: a[k] for k in LABEL_STUDIO_FIELDS} for a in annotations]
    (tmp / LABEL_STUDIO_COCO).parent.mkdir()
    (tmp / LABEL_STUDIO_COCO).write_text(
        json.dumps({**coco, "annotations": polygons_only}, indent=1), encoding="utf-8"
    )
    sidecar = {"generator": JOB_GENERATOR, "capture_dir": str(capture.resolve()), "frames": frames}
    (tmp / FRAMES).write_text(json.dumps(sidecar, indent=1), encoding="utf-8")
    return summary
