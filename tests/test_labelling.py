"""The labelling round trip: a capture made by the service's own capture code goes out as a COCO
job CVAT and Label Studio import, and their COCO exports (written here by hand in the fields
those tools write) come back as the dataset layout `mmrnet eval` reads, split by scene; bad
exports are refused, naming the file and the id; the capture is never written."""

from __future__ import annotations

import copy
import json
import re
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from api_helpers import png_bytes
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

from model_export.data.dataset import BinPickingDataset
from model_export.evaluation.metrics import coco_ap, ground_truth
from model_export.labelling.geometry import mask_to_polygons
from model_export.labelling.ingest import heldout_scenes
from model_export.labelling.job import FRAMES, JOB_ANNOTATIONS, LABEL_STUDIO_COCO
from service.cli import main
from service.dataplane.capture import CaptureConfig, CaptureItem, CaptureWorker
from service.dataplane.capture_store import CaptureStore
from service.perception.masks import decode_rle, encode_rle

H, W = 60, 80
SCENES = ("binA-001", "binA-002", "binB-001", "binB-002", "binC-001", "binD-001")
DEEP_UNIT_FRAME = 3  # uploaded with depth_scale 0.0001 (0.1 mm per unit)
INTRINSICS = {"fx": 80.0, "fy": 80.0, "cx": 39.5, "cy": 29.5}


def truth_polygons(k: int) -> list[list[float]]:
    """Frame ``k``'s objects as the labeller draws them (pixel-corner coordinates)."""
    dx = 3 * k
    return [
        [5.0 + dx, 5.0, 25.0 + dx, 5.0, 25.0 + dx, 20.0, 5.0 + dx, 20.0],  # a box
        [40.0, 10.0 + k, 60.0, 14.0 + k, 52.0, 32.0 + k, 36.0, 26.0 + k],  # a quadrilateral
        [15.0, 35.0, 30.0, 38.0, 33.0, 55.0, 12.0, 52.0],
    ]


def rasterise(polygon: list[float]) -> np.ndarray:
    return mask_utils.decode(mask_utils.merge(mask_utils.frPyObjects([polygon], H, W)))


def truth_masks(k: int) -> list[np.ndarray]:
    return [rasterise(p) for p in truth_polygons(k)]


def service_response(k: int) -> dict[str, Any]:
    """What the service answered for frame ``k`` (``SegmentResponse``'s object fields): the
    truth shrunk by a pixel (a draft to correct), one mask with a stray speck, one object that
    is only a speck."""
    masks = [cv2.erode(m, np.ones((3, 3), np.uint8)) for m in truth_masks(k)]
    masks[1][58, 2] = 1  # a stray pixel far from the object
    speck = np.zeros((H, W), np.uint8)
    speck[2, 70:72] = 1
    masks.append(speck)
    objects = []
    for i, (m, rle) in enumerate(zip(masks, encode_rle(np.stack(masks).astype(bool)), strict=True)):
        ys, xs = np.nonzero(m)
        objects.append(
            {
                "id": i,
                "score": 0.9 - 0.1 * i,
                "box": [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)],
                "area": int(m.sum()),
                "mask": rle,
                "mc": None,
                "risk": None,
                "pick_safe": False,
                "reasons": ["low_mc"],
                "verdict": "unsafe",
                "geometry": None,
            }
        )
    return {
        "request_id": SCENES[k],
        "image": {"width": W, "height": H},
        "mode": "fused",
        "objects": objects,
    }


class Counters:
    def stored(self, reason: str) -> None: ...

    def dropped(self, reason: str) -> None:
        raise AssertionError(f"capture dropped: {reason}")

    def evicted(self, n: int) -> None: ...


def make_capture(root: Path) -> None:
    """A capture directory written by the service's capture writer."""
    config = CaptureConfig(root, 0.5, 0.5, 0.0, 100, 64 * 1024 * 1024, 16, 0.001, 4096 * 4096)
    worker = CaptureWorker(CaptureStore(root, 100, 64 * 1024 * 1024), config, Counters())
    worker.store.open()
    for k, request_id in enumerate(SCENES):
        rgb = np.full((H, W, 3), 120, np.uint8)
        depth_mm = np.full((H, W), 900, np.uint16)
        for m in truth_masks(k):
            rgb[m > 0] = (30 * k, 200, 90)
            depth_mm[m > 0] = 850
        depth_mm[0, :5] = 0  # sensor holes
        scale = 0.0001 if k == DEEP_UNIT_FRAME else None
        depth = depth_mm * 10 if scale else depth_mm
        worker.submit(
            CaptureItem(
                request_id=request_id,
                timestamp=1738324800.0 + k,
                reasons=("low_mc",),
                rgb=png_bytes(rgb),
                depth=png_bytes(depth.astype(np.uint16)),
                depth_scale_m=scale,
                mode="fused",
                model={"name": "m", "version": "1.0.0", "variant": "gated"},
                response=lambda k=k: service_response(k),
                intrinsics=INTRINSICS if k % 2 == 0 else None,
            )
        )
    worker.drain()


def snapshot(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("capture")
    make_capture(root)
    return root


@pytest.fixture(scope="module")
def job(capture: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("jobs") / "job"
    assert main(["label-export", str(capture), "--out", str(out)]) == 0
    return out


def job_coco(job: Path) -> dict[str, Any]:
    return json.loads((job / JOB_ANNOTATIONS).read_text())


def frame_index(name: str) -> int:
    return int(Path(name).stem)  # the capture's ids, 0.., are the frame names


# --- the tools' exports, as they write them ---------------------------------------------------


def cvat_export(job: Path, root: Path) -> Path:
    """CVAT "COCO 1.0" export of the job after labelling: licenses, info, image ids from 1
    with CVAT's image fields, polygons with CVAT's ``attributes``, and a mask drawn with the
    brush, which CVAT writes as uncompressed RLE with ``iscrowd`` 1."""
    images, annotations = [], []
    for i, image in enumerate(job_coco(job)["images"], start=1):
        k = frame_index(image["file_name"])
        images.append(
            {
                "id": i,
                "width": W,
                "height": H,
                "file_name": image["file_name"],
                "license": 0,
                "flickr_url": "",
                "coco_url": "",
                "date_captured": 0,
            }
        )
        for j, polygon in enumerate(truth_polygons(k)):
            xs, ys = polygon[0::2], polygon[1::2]
            ann: dict[str, Any] = {
                "id": len(annotations) + 1,
                "image_id": i,
                "category_id": 1,
                "segmentation": [polygon],
                "area": float(rasterise(polygon).sum()),
                "bbox": [min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)],
                "iscrowd": 0,
                "attributes": {"occluded": False},
            }
            if j == 2:  # brushed: uncompressed RLE, column-major runs from a zero run
                flat = rasterise(polygon).flatten(order="F")
                edges = np.flatnonzero(np.diff(np.r_[0, flat, 0]))
                runs = np.diff(np.r_[0, edges, flat.size]).tolist()
                ann["segmentation"] = {"size": [H, W], "counts": [int(r) for r in runs if r]}
                ann["iscrowd"] = 1
            annotations.append(ann)
    coco = {
        "licenses": [{"name": "", "id": 0, "url": ""}],
        "info": {
            "contributor": "",
            "date_created": "",
            "description": "",
            "url": "",
            "version": "",
            "year": "",
        },
        "categories": [{"id": 1, "name": "object", "supercategory": ""}],
        "images": images,
        "annotations": annotations,
    }
    path = root / "annotations" / "instances_default.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(coco))
    return path


def label_studio_export(job: Path, root: Path) -> Path:
    """Label Studio's COCO export (``result.json``): ids from 0 (categories too), file names
    ``images/<name>`` as it renames them (a browser upload, a file downloaded to its cache, one
    downloaded beside a namesake, or as it was), polygons with ``ignore`` and no
    ``area``/``iscrowd`` (older versions write neither)."""
    images, annotations = [], []
    for i, image in enumerate(job_coco(job)["images"]):
        k = frame_index(image["file_name"])
        stem = Path(image["file_name"]).stem
        name = (f"1a2b3c4d-{stem}.png", f"9f8e7d6c__{stem}.png", f"{stem}_3f4e.png")[k % 3]
        name = image["file_name"] if k == len(SCENES) - 1 else name
        images.append({"width": W, "height": H, "id": i, "file_name": f"images/{name}"})
        for polygon in truth_polygons(k):
            xs, ys = polygon[0::2], polygon[1::2]
            annotations.append(
                {
                    "id": len(annotations),
                    "image_id": i,
                    "category_id": 0,
                    "segmentation": [polygon],
                    "bbox": [min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)],
                    "ignore": 0,
                }
            )
    coco = {
        "images": images,
        "categories": [{"id": 0, "name": "object"}],
        "annotations": annotations,
        "info": {
            "year": 2025,
            "version": "1.0",
            "description": "",
            "contributor": "Label Studio",
            "url": "",
            "date_created": "2025-01-31 12:00:00.000000",
        },
    }
    path = root / "result.json"
    root.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(coco))
    return path


def split_images(out: Path) -> dict[str, list[dict[str, Any]]]:
    return {
        split: json.loads((out / split / "annotations.json").read_text())["images"]
        for split in ("train", "heldout")
    }


def assert_matches_truth(out: Path) -> None:
    """Every labelled frame is in one split with exactly the labeller's masks, depth in mm and
    its capture metadata."""
    seen = []
    for split in ("train", "heldout"):
        coco = json.loads((out / split / "annotations.json").read_text())
        assert coco["info"]["split"] == split and coco["info"]["num_scenes"] == len(coco["images"])
        for image in coco["images"]:
            k = image["id"]
            seen.append(k)
            anns = [a for a in coco["annotations"] if a["image_id"] == k]
            masks = decode_rle([a["segmentation"] for a in anns])
            assert np.array_equal(masks, np.stack(truth_masks(k)).astype(bool))
            for a, m in zip(anns, masks, strict=True):
                assert a["area"] == m.sum() and a["iscrowd"] == 0 and a["material"] == "unknown"
                ys, xs = np.nonzero(m)
                assert a["bbox"] == [
                    xs.min(),
                    ys.min(),
                    xs.max() - xs.min() + 1,
                    ys.max() - ys.min() + 1,
                ]
            depth = cv2.imread(str(out / split / image["depth_file_name"]), cv2.IMREAD_UNCHANGED)
            assert depth.dtype == np.uint16 and image["depth_unit_m"] == 0.001
            assert depth[0, 0] == 0 and depth[H // 2, 1] == 900  # mm, also for the 0.1 mm frame
            assert image["capture"]["request_id"] == SCENES[k]
            assert image.get("intrinsics") == (INTRINSICS if k % 2 == 0 else None)
    assert sorted(seen) == list(range(len(SCENES)))


def assert_eval_reads(out: Path) -> None:
    """What `mmrnet eval` does with a split: BinPickingDataset, then pycocotools' ground truth
    and COCOeval (here with the truth as detections: AP 100)."""
    for split in ("train", "heldout"):
        data = BinPickingDataset(out / split)
        results = []
        for index in range(len(data)):
            sample = data[index]
            assert len(sample.masks) == 3 and sample.depth_usable
            image_id = data.images[index]["id"]
            for a in data.annotations[image_id]:
                results.append({**a, "score": 1.0})
        assert ground_truth(data).getImgIds() == [im["id"] for im in data.images]
        ap = coco_ap(data, results)
        assert ap.mask_ap == 100.0 and ap.box_ap == 100.0


# --- export ----------------------------------------------------------------------------------


def test_the_job_is_coco_the_tools_import(job: Path, capture: Path) -> None:
    coco = job_coco(job)
    COCO(str(job / JOB_ANNOTATIONS))  # loads as it is
    assert coco["categories"] == [{"id": 1, "name": "object", "supercategory": ""}]
    index = json.loads((capture / "annotations.json").read_text())
    assert [im["id"] for im in coco["images"]] == list(range(1, len(SCENES) + 1))
    for image, captured in zip(coco["images"], index["images"], strict=True):
        # CVAT matches frames by this name; Label Studio's converter joins it to a root URL.
        assert image["file_name"] == Path(captured["file_name"]).name
        assert (image["width"], image["height"]) == (W, H)
        assert (job / "images" / image["file_name"]).read_bytes() == (
            capture / captured["file_name"]
        ).read_bytes()
    ids = [a["id"] for a in coco["annotations"]]
    assert len(set(ids)) == len(ids) and min(ids) == 1
    # Label Studio's COCO import makes a rectangle region of every bbox: its file has none.
    ls = json.loads((job / LABEL_STUDIO_COCO).read_text())
    assert ls["images"] == coco["images"] and ls["categories"] == coco["categories"]
    assert [a["segmentation"] for a in ls["annotations"]] == [
        a["segmentation"] for a in coco["annotations"]
    ]
    assert not any("bbox" in a for a in ls["annotations"])
    for a in coco["annotations"]:
        # The fields CVAT's COCO importer (datumaro) requires with these types, and what
        # Label Studio's converter reads: polygons only (it cannot take RLE), a score.
        assert all(isinstance(a[k], int) for k in ("id", "image_id", "category_id", "iscrowd"))
        assert a["iscrowd"] == 0 and a["category_id"] == 1 and isinstance(a["score"], float)
        assert isinstance(a["bbox"], list) and len(a["bbox"]) == 4 and a["area"] > 0
        assert isinstance(a["segmentation"], list) and a["segmentation"]
        for polygon in a["segmentation"]:
            assert len(polygon) % 2 == 0 and len(polygon) >= 6


def test_drafts_are_the_service_masks_without_specks(job: Path) -> None:
    coco = job_coco(job)
    for image in coco["images"]:
        k = frame_index(image["file_name"])
        drafts = [a for a in coco["annotations"] if a["image_id"] == image["id"]]
        response = service_response(k)["objects"]
        assert len(drafts) == len(response) - 1  # the speck-only object has none
        for draft, obj in zip(drafts, response, strict=False):
            served = decode_rle([obj["mask"]])[0]
            served[58, 2] = False  # the stray pixel, which must not get a polygon
            drawn = mask_utils.decode(
                mask_utils.merge(mask_utils.frPyObjects(draft["segmentation"], H, W))
            )
            assert (drawn & served).sum() / (drawn | served).sum() >= 0.95
            assert len(draft["segmentation"]) == 1  # the stray pixel is no polygon
            assert draft["score"] == round(obj["score"], 4)


def test_polygons_round_trip_through_pycocotools() -> None:
    """A draft accepted as it is must not shrink the object (a pixel-centre trace would)."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        mask = np.zeros((H, W), np.uint8)
        cx, cy = rng.integers(15, 65), rng.integers(15, 45)
        axes = (int(rng.integers(4, 14)), int(rng.integers(4, 14)))
        cv2.ellipse(mask, (int(cx), int(cy)), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        back = mask_utils.decode(
            mask_utils.merge(mask_utils.frPyObjects(mask_to_polygons(mask), H, W))
        )
        assert (back & mask).sum() / (back | mask).sum() >= 0.95
        assert abs(int(back.sum()) - int(mask.sum())) <= 0.03 * mask.sum()
    assert mask_to_polygons(np.zeros((H, W), np.uint8)) == []


def test_export_refuses_what_is_not_a_capture(
    tmp_path: Path, capture: Path, job: Path, capsys
) -> None:
    sim = tmp_path / "sim"
    sim.mkdir()
    (sim / "annotations.json").write_text(json.dumps({"info": {"generator": "mmrnet sim"}}))
    assert main(["label-export", str(sim), "--out", str(tmp_path / "j")]) == 2
    assert "not a capture index" in capsys.readouterr().err
    assert not (tmp_path / "j").exists()
    assert main(["label-export", str(capture), "--out", str(job)]) == 2  # not over another job
    assert "not an empty directory" in capsys.readouterr().err


# --- import ----------------------------------------------------------------------------------


def test_cvat_export_round_trips_to_what_eval_reads(job: Path, tmp_path: Path) -> None:
    source = cvat_export(job, tmp_path / "cvat")
    out = tmp_path / "dataset"
    assert main(["label-import", str(source), "--job", str(job), "--out", str(out)]) == 0
    assert_matches_truth(out)
    assert_eval_reads(out)
    assert not list(tmp_path.glob(".*partial"))


def test_label_studio_export_round_trips(job: Path, tmp_path: Path) -> None:
    source = label_studio_export(job, tmp_path / "ls")
    out = tmp_path / "dataset"
    args = ["label-import", str(source), "--job", str(job), "--out", str(out), "--seed", "3"]
    assert main(args) == 0
    assert_matches_truth(out)
    assert_eval_reads(out)


def test_accepting_every_draft_imports_the_job_itself(job: Path, tmp_path: Path) -> None:
    """A labeller who changes nothing: the drafts become the labels, the service's masks."""
    out = tmp_path / "dataset"
    source = job / JOB_ANNOTATIONS
    assert main(["label-import", str(source), "--job", str(job), "--out", str(out)]) == 0
    frames = 0
    for split in ("train", "heldout"):
        data = BinPickingDataset(out / split)
        for image in data.images:
            frames += 1
            served = [decode_rle([o["mask"]])[0] for o in service_response(image["id"])["objects"]]
            labels = decode_rle([a["segmentation"] for a in data.annotations[image["id"]]])
            assert len(labels) == 3
            for label, mask in zip(labels, served, strict=False):
                mask[58, 2] = False
                assert (label & mask).sum() / (label | mask).sum() >= 0.95
    assert frames == len(SCENES)


def test_frames_of_one_scene_share_a_split(job: Path, tmp_path: Path) -> None:
    source = cvat_export(job, tmp_path / "cvat")
    by_seed = {}
    for seed in range(6):
        out = tmp_path / f"dataset{seed}"
        args = ["label-import", str(source), "--job", str(job), "--out", str(out)]
        args += ["--seed", str(seed), "--heldout-fraction", "0.3", "--scene-pattern", r"^(bin\w)-"]
        assert main(args) == 0
        splits = split_images(out)
        groups = {s: {im["split_group"] for im in ims} for s, ims in splits.items()}
        assert groups["train"] and groups["heldout"] and not groups["train"] & groups["heldout"]
        for images in splits.values():
            for im in images:
                assert im["split_group"] == SCENES[im["id"]][:4]
        by_seed[seed] = frozenset(groups["heldout"])
    assert len(set(by_seed.values())) > 1  # the seed draws
    again = tmp_path / "again"
    args = ["label-import", str(source), "--job", str(job), "--out", str(again), "--seed", "0"]
    assert main([*args, "--heldout-fraction", "0.3", "--scene-pattern", r"^(bin\w)-"]) == 0
    assert frozenset(im["split_group"] for im in split_images(again)["heldout"]) == by_seed[0]


def test_without_a_pattern_each_frame_is_its_own_scene(job: Path, tmp_path: Path) -> None:
    source = cvat_export(job, tmp_path / "cvat")
    out = tmp_path / "dataset"
    assert main(["label-import", str(source), "--job", str(job), "--out", str(out)]) == 0
    for images in split_images(out).values():
        for im in images:
            assert im["split_group"] == Path(im["file_name"]).name


def test_a_scene_keeps_its_split_as_more_frames_are_labelled() -> None:
    scenes = [f"scene{i}" for i in range(400)]
    held = heldout_scenes(scenes, 0.2, seed=7)
    assert 0.15 < len(held) / len(scenes) < 0.25
    first_batch = scenes[:150]
    assert heldout_scenes(first_batch, 0.2, seed=7) == held & set(first_batch)
    assert heldout_scenes(scenes, 0.2, seed=8) != held
    assert len(heldout_scenes(["a", "b"], 0.2, 0)) == 1  # a tiny set still has both splits
    assert len(heldout_scenes(["a", "b"], 0.99, 0)) == 1
    assert heldout_scenes(scenes, 0.0, 0) == set()


def test_a_request_id_outside_the_pattern_is_refused(job: Path, tmp_path: Path, capsys) -> None:
    source = cvat_export(job, tmp_path / "cvat")
    out = tmp_path / "dataset"
    args = ["label-import", str(source), "--job", str(job), "--out", str(out)]
    assert main([*args, "--scene-pattern", r"^binA-"]) == 2
    err = capsys.readouterr().err
    assert "request id 'binB-001' does not match --scene-pattern" in err and str(FRAMES) in err
    assert not out.exists()


# --- bad exports -----------------------------------------------------------------------------


def _set(path: str, value: Any):
    """An edit of the export: ``path`` like ``images.0.width``."""

    def edit(coco: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = coco
        for key in parents:
            node = node[int(key)] if key.isdigit() else node[key]
        node[int(last) if last.isdigit() else last] = value

    return edit


BAD_EXPORTS = {
    # case: (edit, what the message must say: the ids and the problem)
    "missing image file": (
        _set("images.0.file_name", "000099.png"),
        ["image id 1 (000099.png)", "missing image file"],
    ),
    "another size": (_set("images.1.width", 2 * W), ["image id 2", f"{2 * W}x{H} in the export"]),
    "repeated image id": (_set("images.1.id", 1), ["image id 1 (000001.png)", "id repeated"]),
    "empty image id": (_set("images.2.id", None), ["image id None", "empty or non-integer id"]),
    "blank image id": (_set("images.2.id", ""), ["image id ''", "empty or non-integer id"]),
    "one frame twice": (
        _set("images.1.file_name", "000000.png"),
        ["image id 2 (000000.png)", "also image id 1"],
    ),
    "repeated annotation id": (_set("annotations.1.id", 1), ["annotation id 1", "id repeated"]),
    "empty annotation id": (
        _set("annotations.4.id", None),
        ["annotation id None (image id 2)", "empty or non-integer id"],
    ),
    "unknown image id": (
        _set("annotations.0.image_id", 77),
        ["annotation id 1 (image id 77)", "does not list"],
    ),
    "unknown category": (
        _set("annotations.0.category_id", 5),
        ["annotation id 1", "category_id 5 is not declared"],
    ),
    "two-point polygon": (
        _set("annotations.3.segmentation", [[1.0, 1.0, 9.0, 9.0]]),
        ["annotation id 4 (image id 2)", "needs >= 3 (x, y) points"],
    ),
    "odd coordinates": (
        _set("annotations.3.segmentation", [[1.0, 1.0, 9.0, 9.0, 4.0, 8.0, 3.0]]),
        ["annotation id 4", "7 coordinates"],
    ),
    "zero-area polygon": (
        _set("annotations.3.segmentation", [[1.0, 1.0, 5.0, 5.0, 9.0, 9.0]]),
        ["annotation id 4", "covers no pixel"],
    ),
    "box only": (_set("annotations.3.segmentation", []), ["annotation id 4", "has no mask"]),
    "RLE of another size": (
        _set("annotations.2.segmentation.size", [H, 2 * W]),
        ["annotation id 3 (image id 1)", "RLE size"],
    ),
}


@pytest.mark.parametrize("case", BAD_EXPORTS)
def test_bad_exports_are_refused_naming_file_and_id(
    case: str, job: Path, tmp_path: Path, capsys
) -> None:
    edit, expected = BAD_EXPORTS[case]
    source = cvat_export(job, tmp_path / "cvat")
    coco = json.loads(source.read_text())
    edit(coco)
    source.write_text(json.dumps(coco))
    out = tmp_path / "dataset"
    assert main(["label-import", str(source), "--job", str(job), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert lines and all(str(source) in line for line in lines), err
    assert any(all(e in line for e in expected) for line in lines), err
    assert not out.exists() and not list(tmp_path.glob(".*partial"))


def test_a_job_missing_a_file_and_a_broken_file_are_refused(
    job: Path, tmp_path: Path, capsys
) -> None:
    broken_job = tmp_path / "job"
    shutil.copytree(job, broken_job)
    (broken_job / "mmrnet" / "depth" / "000002.png").unlink()
    source = cvat_export(job, tmp_path / "cvat")
    out = tmp_path / "dataset"
    assert main(["label-import", str(source), "--job", str(broken_job), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "image id 3 (000002.png): missing image file" in err and "000002.png in the job" in err
    source.write_text("{not json")
    assert main(["label-import", str(source), "--job", str(job), "--out", str(out)]) == 2
    assert f"{source}: not readable JSON" in capsys.readouterr().err
    assert main(["label-import", str(source), "--job", str(tmp_path), "--out", str(out)]) == 2
    assert f"{tmp_path / FRAMES}: no such file" in capsys.readouterr().err
    assert not out.exists()


def test_every_problem_is_reported_at_once(job: Path, tmp_path: Path, capsys) -> None:
    source = cvat_export(job, tmp_path / "cvat")
    coco = json.loads(source.read_text())
    for edit in (_set("images.1.width", 1), _set("annotations.0.id", None)):
        edit(coco)
    source.write_text(json.dumps(coco))
    assert main(["label-import", str(source), "--job", str(job), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "image id 2 (000001.png): 1x60" in err and "annotation id None (image id 1)" in err


# --- the capture is only read ----------------------------------------------------------------


def test_the_capture_is_never_written(capture: Path, tmp_path: Path) -> None:
    before = snapshot(capture)
    job = tmp_path / "job"
    assert main(["label-export", str(capture), "--out", str(job)]) == 0
    source = cvat_export(job, tmp_path / "cvat")
    assert main(["label-import", str(source), "--job", str(job), "--out", str(tmp_path / "d")]) == 0
    bad = copy.deepcopy(json.loads(source.read_text()))
    bad["images"][0]["width"] = 1
    source.write_text(json.dumps(bad))
    assert main(["label-import", str(source), "--job", str(job), "--out", str(tmp_path / "e")]) == 2
    assert snapshot(capture) == before
    assert {p.name for p in capture.iterdir()} == {
        "annotations.json",
        "rgb",
        "depth",
        "responses",
        ".lock",
    }


def test_a_scene_evicted_while_exporting_is_skipped(capture: Path, tmp_path: Path, capsys) -> None:
    copy_of = tmp_path / "capture"
    shutil.copytree(capture, copy_of)
    (copy_of / "rgb" / "000004.png").unlink()  # the index still names it, as mid-eviction
    job = tmp_path / "job"
    assert main(["label-export", str(copy_of), "--out", str(job)]) == 0
    assert "1 scenes were evicted" in capsys.readouterr().out
    names = [im["file_name"] for im in job_coco(job)["images"]]
    assert "000004.png" not in names and len(names) == len(SCENES) - 1


# --- the real service ------------------------------------------------------------------------


def test_a_capture_of_the_real_service_exports_its_masks(
    make_client, scene_files, tmp_path: Path
) -> None:
    """The drafts come from what the running service stores (its response JSON)."""
    from api_helpers import files_of
    from test_capture_api import wait_for_images

    root = tmp_path / "capture"
    client = make_client(capture_dir=root, capture_sample_fraction=1.0)
    body = client.post("/v1/segment", files=files_of(**scene_files)).json()
    (image,) = wait_for_images(root, 1)
    client.app.state.mmrnet.capture.stop()
    job = tmp_path / "job"
    assert main(["label-export", str(root), "--out", str(job)]) == 0
    coco = job_coco(job)
    assert coco["images"][0]["file_name"] == Path(image["file_name"]).name
    height, width = image["height"], image["width"]
    served = decode_rle([o["mask"] for o in body["objects"]])
    assert body["objects"] and len(coco["annotations"]) == len(served)
    for draft, mask in zip(coco["annotations"], served, strict=True):
        drawn = mask_utils.decode(
            mask_utils.merge(mask_utils.frPyObjects(draft["segmentation"], height, width))
        )
        assert (drawn & mask).sum() / (drawn | mask).sum() >= 0.9


def test_mmrnet_eval_reads_an_imported_dataset(model_path: Path, job: Path, tmp_path: Path) -> None:
    source = label_studio_export(job, tmp_path / "ls")
    out = tmp_path / "dataset"
    assert main(["label-import", str(source), "--job", str(job), "--out", str(out)]) == 0
    report = tmp_path / "eval"
    args = ["eval", "--onnx", str(model_path), "--data", str(out / "heldout"), "--out", str(report)]
    assert main(args) == 0
    result = json.loads((report / "eval.json").read_text())
    assert result["splits"]["heldout"]["num_scenes"] == len(split_images(out)["heldout"])
    assert re.search(r"heldout", (report / "eval.md").read_text())


def test_the_package_is_torch_free() -> None:
    """Labelling runs where the service runs: no torch, no onnxruntime."""
    import subprocess
    import sys

    code = (
        "import sys, model_export.labelling.cli; "
        "assert not {'torch', 'onnxruntime'} & set(sys.modules), 'heavy import'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
