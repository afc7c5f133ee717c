"""Tests of ``mmrnet sim``: contract layout, masks, depth sensor, determinism, resume, pools."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet")

from pycocotools.coco import COCO

from model_export.sim import MATERIALS, POOLS, pool_for_split
from model_export.sim.domain import KIND_OBJECT_ID, SEEN, SHIFTED
from model_export.sim.pools import object_ids_for_split, parse_size
from model_export.sim.sensor import ObjectLayer, linearize_depth, sensor_depth
from model_export.sim.writer import PARTS_DIR, SimError, generate

H, W = 96, 128
SCENES = 6
SEED = 11


def _digest(root: Path) -> dict[str, str]:
    """sha256 of every dataset file (the hidden resume sidecars excluded)."""
    files = sorted(p for p in root.rglob("*") if p.is_file() and PARTS_DIR not in p.parts)
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny train split rendered by two worker processes."""
    out = tmp_path_factory.mktemp("sim_train")
    generate(out, "train", SCENES, SEED, height=H, width=W, workers=2, progress=False)
    return out


@pytest.fixture(scope="module")
def coco(dataset: Path) -> COCO:
    return COCO(str(dataset / "annotations.json"))


def _load_depth(root: Path, img: dict) -> np.ndarray:
    return cv2.imread(str(root / img["depth_file_name"]), cv2.IMREAD_UNCHANGED)


def test_contract_layout_loads_with_pycocotools(dataset: Path, coco: COCO) -> None:
    info = coco.dataset["info"]
    assert info["split"] == "train" and info["seed"] == SEED and info["num_scenes"] == SCENES
    assert (info["height"], info["width"]) == (H, W)
    assert "000-799" in info["object_pool"] and info["generator"].startswith("mmrnet sim")
    assert coco.dataset["categories"] == [{"id": 1, "name": "object"}]
    assert len(coco.imgs) == SCENES
    for i, img in enumerate(coco.dataset["images"]):
        assert img["file_name"] == f"rgb/{i:06d}.png"
        assert img["depth_file_name"] == f"depth/{i:06d}.png"
        assert (img["height"], img["width"]) == (H, W)
        assert img["depth_unit_m"] == 0.001
        k = img["intrinsics"]
        assert set(k) == {"fx", "fy", "cx", "cy"} and k["fx"] > 0 and k["fy"] > 0
        assert 0 < k["cx"] < W and 0 < k["cy"] < H
        rgb = cv2.imread(str(dataset / img["file_name"]), cv2.IMREAD_UNCHANGED)
        assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    ann_ids = [a["id"] for a in coco.dataset["annotations"]]
    assert ann_ids == list(range(1, len(ann_ids) + 1))  # unique, and none is 0
    assert len(ann_ids) >= SCENES * 2


def test_masks_decode_to_annotated_area_and_bbox(coco: COCO) -> None:
    for ann in coco.dataset["annotations"]:
        assert ann["category_id"] == 1 and ann["iscrowd"] == 0
        seg = ann["segmentation"]
        assert seg["size"] == [H, W] and isinstance(seg["counts"], str)
        m = coco.annToMask(ann).astype(bool)
        assert int(m.sum()) == ann["area"] >= 50
        ys, xs = np.nonzero(m)
        x0, y0 = xs.min(), ys.min()
        assert ann["bbox"] == [x0, y0, xs.max() - x0 + 1, ys.max() - y0 + 1]


def test_depth_png_is_uint16_millimetres_with_zero_invalid(dataset: Path, coco: COCO) -> None:
    for img in coco.dataset["images"]:
        d = _load_depth(dataset, img)
        assert d.dtype == np.uint16 and d.shape == (H, W)
        invalid = d == 0
        assert 0.0 < invalid.mean() < 0.5  # the sensor model drops some pixels, not most
        valid = d[~invalid]
        # Camera 0.6-0.85 m above the tray: the scene lies between ~0.3 m and ~1.5 m.
        assert valid.min() >= 300 and valid.max() <= 1500
        assert 500 <= np.median(valid) <= 1100


def test_materials_tagged_and_object_ids_in_seen_pool(coco: COCO) -> None:
    mats = {a["material"] for a in coco.dataset["annotations"]}
    assert mats <= set(MATERIALS) and len(mats) >= 4
    seen = object_ids_for_split("train")
    assert all(a["object_id"] in seen for a in coco.dataset["annotations"])
    kinds = {a["kind"] for a in coco.dataset["annotations"]}
    assert "mesh" in kinds and kinds - {"mesh"}, "procedural kinds are drawn too"
    for a in coco.dataset["annotations"]:
        assert (a["kind"] == "mesh") == (a["object_id"] in pool_for_split("train"))


def _per_material(root: Path, coco: COCO) -> dict[str, dict[str, list[float]]]:
    stats: dict[str, dict[str, list[float]]] = {}
    for img in coco.dataset["images"]:
        d = _load_depth(root, img)
        rgb = cv2.imread(str(root / img["file_name"]))
        for ann in coco.imgToAnns[img["id"]]:
            m = coco.annToMask(ann).astype(bool)
            s = stats.setdefault(ann["material"], {"invalid": [], "brightness": []})
            s["invalid"].append(float((d[m] == 0).mean()))
            s["brightness"].append(float(rgb[m].mean()))
    return stats


def test_materials_affect_the_modalities(dataset: Path, coco: COCO) -> None:
    stats = _per_material(dataset, coco)
    mean = {k: {q: float(np.mean(v)) for q, v in s.items()} for k, s in stats.items()}
    # Dark objects: near-black in RGB but depth as good as plain objects.
    assert mean["dark"]["brightness"] < 0.5 * mean["plain"]["brightness"]
    assert mean["dark"]["invalid"] < 0.3
    # Transparent / specular objects lose much more depth than plain ones.
    hard = [v for k in ("transparent", "specular") if k in stats for v in stats[k]["invalid"]]
    assert hard and np.mean(hard) > 2 * mean["plain"]["invalid"] + 0.05


def test_same_seed_is_byte_identical(dataset: Path, tmp_path: Path) -> None:
    # One worker instead of two: which process renders a scene must not matter.
    generate(tmp_path, "train", SCENES, SEED, height=H, width=W, workers=1, progress=False)
    assert _digest(tmp_path) == _digest(dataset)


def test_resume_equals_one_shot(dataset: Path, tmp_path: Path) -> None:
    generate(tmp_path, "train", SCENES, SEED, height=H, width=W, workers=1, progress=False, limit=2)
    assert not (tmp_path / "annotations.json").exists()
    assert len(list((tmp_path / PARTS_DIR).glob("0*.json"))) == 2
    # A scene interrupted after its RGB but before its sidecar is redone, not trusted.
    (tmp_path / "rgb" / "000003.png").write_bytes(b"half-written")
    done: list[int] = []
    generate(
        tmp_path,
        "train",
        SCENES,
        SEED,
        height=H,
        width=W,
        workers=2,
        progress=False,
        on_scene=lambda i, _t: done.append(i),
    )
    assert sorted(done) == list(range(2, SCENES))  # finished scenes were not redone
    assert _digest(tmp_path) == _digest(dataset)


def test_resume_refuses_other_settings(dataset: Path) -> None:
    with pytest.raises(SimError, match="other settings"):
        generate(dataset, "train", SCENES, SEED + 1, height=H, width=W, progress=False)


def test_pools_disjoint_and_novel_splits_use_novel_objects(tmp_path: Path, coco: COCO) -> None:
    pools = [set(POOLS[k]) for k in ("seen", "novel-val", "novel-test")]
    assert sum(map(len, pools)) == len(set.union(*pools)) == 1000
    for split in ("train", "val", "test"):
        assert pool_for_split(split) == POOLS["seen"]
    flat = KIND_OBJECT_ID["flat"]  # thin items are a material, drawn in every split
    seen_ids = object_ids_for_split("train") - {flat}
    for split in ("val-novel", "test-novel"):
        assert not (object_ids_for_split(split) - {flat}) & seen_ids
    # The two shifted splits share procedural kinds (drawn anew per scene), never meshes.
    assert not set(pool_for_split("val-novel")) & set(pool_for_split("test-novel"))
    generate(tmp_path, "test-novel", 3, SEED, height=H, width=W, workers=1, progress=False)
    novel = COCO(str(tmp_path / "annotations.json"))
    novel_ids = {a["object_id"] for a in novel.dataset["annotations"]}
    train_ids = {a["object_id"] for a in coco.dataset["annotations"]}
    assert novel_ids and novel_ids <= object_ids_for_split("test-novel")
    assert not (novel_ids - {flat}) & train_ids


def test_shifted_domain_lies_outside_the_training_ranges() -> None:
    """test-novel is a shift of camera, container, light and objects, not just other meshes."""
    for field in ("camera_distance_m", "camera_tilt_deg", "camera_roll_deg", "container_hue",
                  "container_half_m", "light_elevation_deg", "light_colour_drop", "light_ambient",
                  "exposure_gain", "object_scale"):  # fmt: skip
        (a, b), (c, d) = getattr(SEEN, field), getattr(SHIFTED, field)
        assert b <= c or d <= a, f"{field}: {SEEN.name} {a}-{b} overlaps {SHIFTED.name} {c}-{d}"
    (a, b), (c, d) = SEEN.fov_deg, SHIFTED.fov_deg
    assert d <= a or b <= c
    assert not (set(SEEN.kinds) - {"mesh"}) & set(SHIFTED.kinds)


def test_ground_truth_geometry_is_consistent(dataset: Path, coco: COCO) -> None:
    """The visible centroid, taken to the world by camera_to_world, sits on its object."""
    for img in coco.dataset["images"]:
        cam_to_world = np.asarray(img["camera_to_world"])
        assert np.allclose(cam_to_world[:3, :3] @ cam_to_world[:3, :3].T, np.eye(3), atol=1e-6)
        assert cam_to_world[2, 2] < -0.8, "the camera looks down"
        for ann in coco.imgToAnns[img["id"]]:
            world = cam_to_world @ np.array([*ann["visible_centroid_m"], 1.0])
            # Objects are < ~15 cm across: the visible surface's centre is near the body's.
            assert np.linalg.norm(world[:3] - ann["pose"]["position"]) < 0.12
            assert world[2] > -0.02, "visible surfaces are above the container floor"


def test_splits_get_different_scenes(dataset: Path, tmp_path: Path) -> None:
    generate(tmp_path, "val", 1, SEED, height=H, width=W, workers=1, progress=False)
    a = (tmp_path / "rgb" / "000000.png").read_bytes()
    assert a != (dataset / "rgb" / "000000.png").read_bytes()


def test_bad_size_gives_clear_error(tmp_path: Path) -> None:
    assert parse_size("240x320") == (240, 320)
    assert parse_size("720X1280") == (720, 1280)
    with pytest.raises(ValueError, match=r"out of range.*720x1280"):
        parse_size("721x1280")
    with pytest.raises(ValueError, match="HEIGHTxWIDTH"):
        parse_size("big")
    with pytest.raises(SimError, match="out of range"):
        generate(tmp_path, "train", 1, 0, height=96, width=2000, progress=False)
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "sim",
        "--out",
        str(tmp_path),
        "--split",
        "train",
        "--scenes",
        "1",
        "--seed",
        "0",
        "--size",
        "100x5000",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "--size" in res.stderr and "out of range" in res.stderr


def test_help_lists_every_option_without_importing_pybullet() -> None:
    code = (
        "import sys, argparse\n"
        "from model_export.sim import cli\n"
        "p = argparse.ArgumentParser(); cli.add_arguments(p); print(p.format_help())\n"
        "assert 'pybullet' not in sys.modules\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    for opt in ("--out", "--split", "--scenes", "--seed", "--size", "--workers", "--preview"):
        assert opt in res.stdout


def test_preview_contact_sheet(dataset: Path) -> None:
    from model_export.sim.preview import write_preview

    path = write_preview(dataset, num_scenes=3)
    sheet = cv2.imread(str(path))
    assert sheet.shape == (3 * H, 3 * W, 3)
    depth_panel = sheet[:H, W : 2 * W]
    magenta = np.all(depth_panel == (255, 0, 255), axis=2)
    d = _load_depth(dataset, json.loads((dataset / "annotations.json").read_text())["images"][0])
    # Invalid pixels, and only those, are marked (below the caption line).
    assert np.array_equal(magenta[16:], d[16:] == 0)
    path.unlink()  # keep the dataset folder as the other tests expect it


def test_linearize_depth_inverts_the_projection() -> None:
    near, far = 0.05, 3.0
    z = np.array([0.1, 0.5, 1.0, 2.5])
    zbuf = (far * near / z - far) / (near - far)  # OpenGL depth of those distances
    got = linearize_depth(zbuf.reshape(1, -1), near, far)[0]
    assert np.allclose(got, z, rtol=1e-5)
    assert np.isinf(linearize_depth(np.ones((1, 1)), near, far)[0, 0])


def test_sensor_noise_grows_with_distance_and_edges_drop() -> None:
    rng = np.random.default_rng(0)
    params = {"noise_k": 2e-3, "edge_jump_m": 0.01, "edge_drop": 1.0, "speckle": 0.0, "fx": 300.0}
    near_plane = np.full((64, 64), 0.5, np.float32)
    far_plane = np.full((64, 64), 1.5, np.float32)
    dn = sensor_depth(rng, near_plane, None, [], {}, params).astype(float)
    df = sensor_depth(rng, far_plane, None, [], {}, params).astype(float)
    assert abs(dn.mean() - 500) < 1 and abs(df.mean() - 1500) < 2
    assert df.std() > 4 * dn.std()  # sigma ~ z^2: 9x further... at least 4x noisier
    step = np.full((32, 32), 0.8, np.float32)
    step[:, 16:] = 0.6
    d = sensor_depth(rng, step, None, [], {}, params)
    assert (d[:, 15:17] == 0).all() and (d[:, :14] > 0).all()  # the jump is dropped
    # A transparent object over a far floor reads the floor (see-through) or nothing.
    scene = np.full((32, 32), 0.7, np.float32)
    behind = np.full((32, 32), 0.9, np.float32)
    mask = np.zeros((32, 32), bool)
    mask[8:24, 8:24] = True
    layer = ObjectLayer(mask, "transparent", {"hole_frac": 0.3, "see_through_frac": 1.0})
    params["edge_drop"] = 0.0
    d = sensor_depth(rng, scene, behind, [layer], {}, params)
    inside = d[mask]
    assert ((inside == 0) | (np.abs(inside.astype(int) - 900) < 10)).all()
    assert (inside == 0).any() and (inside > 0).any()


def test_no_scratch_left_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tempfile

    scratch_root = tmp_path / "tmp"
    scratch_root.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch_root))  # forked workers inherit it
    generate(tmp_path / "out", "train", 2, SEED, height=H, width=W, workers=2, progress=False)
    assert list(scratch_root.iterdir()) == []
