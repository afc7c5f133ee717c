"""Dataset reader and the MetaGraspNet converter, on fixtures the tests build."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools.coco import COCO

from model_export.data.dataset import BinPickingDataset
from model_export.data.metagraspnet import convert, depth_cm_to_png
from service.cli import main

SAMPLE = Path(__file__).parent / "data" / "sample"


def metagraspnet_fixture(root: Path) -> dict[str, np.ndarray]:
    """Two MetaGraspNet-style views: ``scene*/<vp>_rgb.png`` + ``<vp>.npz`` (depth cm, ids)."""
    ids = np.zeros((40, 60), np.int32)
    ids[5:15, 5:25] = 3  # a 10x20 object
    ids[20:35, 30:50] = 7  # a 15x20 object
    ids[0:2, 58:60] = 9  # 4 pixels: below the minimum area, dropped
    depth = np.full((40, 60), 80.0, np.float32)  # 80 cm to the bin floor
    depth[ids == 3] = 70.0
    depth[ids == 7] = 65.5
    depth[0, 0] = np.nan  # an invalid reading
    for scene, vp in (("scene0", "0"), ("scene1", "3")):
        (root / scene).mkdir(parents=True)
        rgb = np.full((40, 60, 3), 120, np.uint8)
        cv2.imwrite(str(root / scene / f"{vp}_rgb.png"), rgb)
        np.savez(root / scene / f"{vp}.npz", depth=depth, instances_objects=ids)
    return {"ids": ids, "depth": depth}


def test_metagraspnet_converts_to_the_project_layout(tmp_path: Path) -> None:
    src, out = tmp_path / "mgn", tmp_path / "out"
    fixture = metagraspnet_fixture(src)
    assert convert(src, out) == 2

    coco = COCO(str(out / "annotations.json"))  # loads with pycocotools unchanged
    anns = coco.loadAnns(coco.getAnnIds(imgIds=[0]))
    assert sorted(a["object_id"] for a in anns) == [3, 7]  # the 4-pixel instance is dropped
    for ann in anns:
        mask = coco.annToMask(ann).astype(bool)
        assert np.array_equal(mask, fixture["ids"] == ann["object_id"])
        assert ann["area"] == mask.sum() and ann["material"] == "unknown"
    by_id = {a["object_id"]: a for a in anns}
    assert by_id[3]["bbox"] == [5, 5, 20, 10]

    depth = cv2.imread(str(out / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    assert depth[0, 0] == 0  # NaN -> invalid
    assert depth[10, 10] == 700 and depth[25, 40] == 655 and depth[39, 0] == 800  # cm -> mm


def test_converted_data_reads_back_with_the_dataset_reader(tmp_path: Path) -> None:
    src, out = tmp_path / "mgn", tmp_path / "out"
    fixture = metagraspnet_fixture(src)
    assert main(["convert-metagraspnet", "--src", str(src), "--out", str(out)]) == 0
    sample = BinPickingDataset(out)[1]
    assert sample.masks.shape == (2, 40, 60)
    assert np.array_equal(sample.masks[0].astype(bool), fixture["ids"] == 3)
    assert sample.boxes[0].tolist() == [5, 5, 25, 15]
    # Preprocessed depth: nearer objects are brighter, the floor is 0.
    assert sample.depth[0, 25, 40] == pytest.approx(1.0)
    assert sample.depth[0, 39, 0] == pytest.approx(0.0)
    assert 0 < sample.depth[0, 10, 10] < 1


def test_converter_refuses_a_folder_without_scenes(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="scene"):
        convert(tmp_path, tmp_path / "out")


def test_depth_cm_to_png_marks_invalid_as_zero() -> None:
    out = depth_cm_to_png(np.array([[np.nan, -1.0, 0.0, 12.34]], np.float32))
    assert out.tolist() == [[0, 0, 0, 123]]


def test_reader_masks_match_the_annotations(tmp_path: Path) -> None:
    dataset = BinPickingDataset(SAMPLE)
    sample = dataset[0]
    anns = json.loads((SAMPLE / "annotations.json").read_text())["annotations"]
    assert len(sample.masks) == len(anns)
    for mask, box, ann in zip(sample.masks, sample.boxes, anns, strict=True):
        assert mask.sum() == ann["area"]
        x, y, w, h = ann["bbox"]
        assert box.tolist() == pytest.approx([x, y, x + w, y + h], abs=1)
    assert sample.rgb.shape == (3, 240, 320) and sample.depth.shape == (1, 240, 320)


def test_reader_resizes_to_the_model_size() -> None:
    sample = BinPickingDataset(SAMPLE, size=(120, 160))[0]
    assert sample.rgb.shape == (3, 120, 160) and sample.masks.shape[1:] == (120, 160)
    assert sample.depth.min() >= 0.0 and sample.depth.max() <= 1.0


def test_a_scene_without_objects_is_a_sample_with_no_targets(tmp_path: Path) -> None:
    """An empty tote (every object out of view) is a valid training scene, not a crash."""
    src, out = tmp_path / "mgn", tmp_path / "out"
    metagraspnet_fixture(src)
    assert main(["convert-metagraspnet", "--src", str(src), "--out", str(out)]) == 0
    coco = json.loads((out / "annotations.json").read_text())
    first = coco["images"][0]["id"]
    coco["annotations"] = [a for a in coco["annotations"] if a["image_id"] != first]
    (out / "annotations.json").write_text(json.dumps(coco))
    sample = BinPickingDataset(out, (40, 60))[0]
    assert sample.image_id == first
    assert sample.boxes.shape == (0, 4) and sample.masks.shape == (0, 40, 60)
