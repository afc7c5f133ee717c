"""Convert MetaGraspNet's simulated layout into this project's dataset layout.

MetaGraspNet scenes look like ``ROOT/scene*/<vp>_rgb.png`` beside ``<vp>.npz``; the
npz holds ``depth`` in centimetres (NaN where invalid) and ``instances_objects``,
an instance-id map (0 = background). The output is docs/contracts.md, section 1:
depth becomes 16-bit millimetres with 0 = invalid, instances become COCO RLE.
MetaGraspNet carries no material tags, so every object is tagged ``unknown``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from service.perception.masks import encode_rle

MIN_AREA = 50  # pixels; smaller visible fragments are dropped, as in `mmrnet sim`


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--src", required=True, type=Path, help="MetaGraspNet root (scene* folders)"
    )
    parser.add_argument("--out", required=True, type=Path, help="output dataset directory")
    parser.add_argument("--min-area", type=int, default=MIN_AREA, help="drop smaller instances")


def run(args: argparse.Namespace) -> int:
    n = convert(args.src, args.out, args.min_area)
    print(f"converted {n} views into {args.out}")
    return 0


def find_views(src: Path) -> list[tuple[Path, Path]]:
    """(rgb png, npz) pairs under ``src/scene*/``, in a stable order."""
    views = []
    for rgb in sorted(src.glob("scene*/*_rgb.png")):
        npz = rgb.with_name(rgb.name.removesuffix("_rgb.png") + ".npz")
        if npz.is_file():
            views.append((rgb, npz))
    if not views:
        raise FileNotFoundError(f"no scene*/<vp>_rgb.png with a matching <vp>.npz under {src}")
    return views


def depth_cm_to_png(depth_cm: np.ndarray) -> np.ndarray:
    """float centimetres (NaN/<=0 invalid) -> uint16 millimetres with 0 = invalid."""
    with np.errstate(invalid="ignore"):
        mm = np.where(np.isfinite(depth_cm) & (depth_cm > 0), np.round(depth_cm * 10.0), 0)
    return np.clip(mm, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def convert(src: Path, out: Path, min_area: int = MIN_AREA) -> int:
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    images, annotations = [], []
    for image_id, (rgb_path, npz_path) in enumerate(find_views(src)):
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"cannot read {rgb_path}")
        with np.load(npz_path) as data:
            depth_cm = data["depth"].astype(np.float32)
            ids = data["instances_objects"]
        h, w = bgr.shape[:2]
        if depth_cm.shape != (h, w) or ids.shape != (h, w):
            raise ValueError(f"{npz_path}: depth/instances shape differs from the RGB {h}x{w}")
        name = f"{image_id:06d}.png"
        cv2.imwrite(str(out / "rgb" / name), bgr)
        cv2.imwrite(str(out / "depth" / name), depth_cm_to_png(depth_cm))
        images.append(
            {
                "id": image_id,
                "file_name": f"rgb/{name}",
                "depth_file_name": f"depth/{name}",
                "width": w,
                "height": h,
                "depth_unit_m": 0.001,
                "source": str(rgb_path.relative_to(src)),
            }
        )
        instance_ids = [int(i) for i in np.unique(ids) if i != 0]
        masks = (
            np.stack([ids == i for i in instance_ids])
            if instance_ids
            else np.zeros((0, h, w), bool)
        )
        for instance, mask, rle in zip(instance_ids, masks, encode_rle(masks), strict=True):
            area = int(mask.sum())
            if area < min_area:
                continue
            ys, xs = np.nonzero(mask)
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": image_id,
                    "category_id": 1,
                    "segmentation": rle,
                    "bbox": [
                        int(xs.min()),
                        int(ys.min()),
                        int(np.ptp(xs)) + 1,
                        int(np.ptp(ys)) + 1,
                    ],
                    "area": area,
                    "iscrowd": 0,
                    "material": "unknown",
                    "object_id": instance,
                }
            )
    coco = {
        "info": {"split": "metagraspnet", "source": str(src), "num_scenes": len(images)},
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "object"}],
    }
    (out / "annotations.json").write_text(json.dumps(coco))
    return len(images)
