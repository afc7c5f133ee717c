"""Tests of ``mmrnet sim``: contract layout, masks, depth sensor, determinism, resume, pools,
cells."""

from __future__ import annotations

import colorsys
import hashlib
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet")

from pycocotools.coco import COCO

from model_export.sim import MATERIALS, POOLS, pool_for_split
from model_export.sim.cell import CATALOGUE_SIZE, JITTER, PRODUCTS_PER_SCENE, draw_cell
from model_export.sim.domain import KIND_OBJECT_ID, SEEN, SHIFTED
from model_export.sim.plan import CONTAINER_YAW_RAD, TEXTURE_BANK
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
    for opt in ("--out", "--split", "--scenes", "--seed", "--size", "--workers", "--preview",
                "--cell"):  # fmt: skip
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


# -- cells ---------------------------------------------------------------------------------------

CELL = 3


def _content_digest(root: Path) -> str:
    """annotations.json and the decoded pixels: what a scene is, whatever the PNG encoder."""
    h = hashlib.sha256((root / "annotations.json").read_bytes())
    for p in sorted((root / "rgb").glob("*.png")) + sorted((root / "depth").glob("*.png")):
        h.update(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).tobytes())
    return h.hexdigest()


# Generated before cells existed (generator v3, pybullet 3.2.7): adding them changed no split.
SPLIT_DIGESTS = {
    "train": "70460d9e8c0e1f8aba7702740de376983cbc5658184a4b72d295dc90f0b944e8",
    "test-novel": "fb51cd157db34c28b25ce0aebcb1e219e751e433fe19e10d89830e3bc49d4409",
}


@pytest.mark.parametrize("split", sorted(SPLIT_DIGESTS))
def test_split_scenes_unchanged(split: str, tmp_path: Path) -> None:
    generate(tmp_path, split, 2, 5, height=48, width=64, workers=1, progress=False)
    assert _content_digest(tmp_path) == SPLIT_DIGESTS[split], (
        f"{split} scenes changed: if on purpose, bump writer.FORMAT_VERSION and these digests"
    )


def _in(value: float, bounds: tuple[float, float]) -> bool:
    return bounds[0] - 1e-9 <= value <= bounds[1] + 1e-9


def test_a_cell_is_fixed_by_its_id_and_its_scenes_vary() -> None:
    cell = draw_cell(SEED, "test-novel", CELL)
    assert draw_cell(SEED, "test-novel", CELL) == cell  # the same in every run
    plans = [cell.scene(i)[1] for i in range(8)]
    for plan in plans:
        assert replace(plan.world, yaw_rad=cell.world.yaw_rad) == cell.world  # the same tote
        assert abs(plan.world.yaw_rad - cell.world.yaw_rad) <= JITTER["container_yaw_rad"]
        assert plan.light == cell.light
        assert plan.exposure_gain == (cell.exposure_gain, cell.exposure_gain)
        cam, mount = plan.camera, cell.mount
        for field in ("distance_m", "tilt_deg", "roll_deg", "yaw_deg", "fov_deg"):
            assert abs(getattr(cam, field) - getattr(mount, field)) <= JITTER[field]
        for drop in plan.drops:  # only the cell's own products, each as catalogued
            assert drop.item is not None and drop.design is cell.catalogue[drop.item]
        assert len({d.item for d in plan.drops}) <= PRODUCTS_PER_SCENE[1]
    # Which products, how many, where and how they fall, the exact camera: per scene.
    assert len({tuple(d.item for d in p.drops) for p in plans}) == len(plans)
    assert len({(p.camera.distance_m, p.camera.yaw_deg) for p in plans}) == len(plans)
    assert len({d.item for p in plans for d in p.drops}) > PRODUCTS_PER_SCENE[1]
    assert cell.scene(5)[1] == plans[5]
    # Another id is another cell: mount, tote, light and catalogue all differ.
    other = draw_cell(SEED, "test-novel", CELL + 1)
    assert other.mount != cell.mount and other.light != cell.light
    assert other.world != cell.world and other.catalogue != cell.catalogue
    assert draw_cell(SEED + 1, "test-novel", CELL).mount != cell.mount
    # The same id in the other shifted split: the same cell holding the other pool's meshes.
    val = draw_cell(SEED, "val-novel", CELL)
    assert (val.mount, val.world, val.light) == (cell.mount, cell.world, cell.light)
    meshes = [d["object_id"] for d in val.catalogue if d["kind"] == "mesh"]
    assert set(meshes) <= set(pool_for_split("val-novel"))


def test_cells_lie_in_the_shifted_domain() -> None:
    d = SHIFTED
    for cell_id in range(20):
        cell = draw_cell(SEED, "test-novel", cell_id)
        w = cell.world
        assert w.container in d.containers and w.inner_half_m is not None
        assert all(_in(v, d.container_half_m) for v in w.inner_half_m)
        assert _in(w.wall_height_m, d.wall_height_m[w.container])
        hue, sat, _ = colorsys.rgb_to_hsv(*w.tint_rgb)
        assert sat < 0.02 or _in(hue, d.container_hue)  # a grey tote has no hue to check
        for texture in (w.floor_texture, w.container_texture):
            assert texture is None or texture >= TEXTURE_BANK  # the shifted half of the bank
        light = cell.light
        assert _in(np.degrees(np.arcsin(light["lightDirection"][2])), d.light_elevation_deg)
        assert _in(light["lightAmbientCoeff"], d.light_ambient)
        lowered = min(light["lightColor"])
        assert _in(lowered, (0.9 - d.light_colour_drop[1], 1.0 - d.light_colour_drop[0]))
        assert _in(cell.exposure_gain, d.exposure_gain)
        assert CATALOGUE_SIZE[0] <= len(cell.catalogue) <= CATALOGUE_SIZE[1]
        allowed = object_ids_for_split("test-novel")
        assert all(p["object_id"] in allowed for p in cell.catalogue)
        for i in range(3):  # the jittered scenes stay inside too
            plan = cell.scene(i)[1]
            cam = plan.camera
            assert _in(cam.distance_m, d.camera_distance_m) and _in(cam.fov_deg, d.fov_deg)
            assert _in(cam.tilt_deg, d.camera_tilt_deg)
            assert _in(abs(cam.roll_deg), d.camera_roll_deg)
            assert abs(plan.world.yaw_rad) <= CONTAINER_YAW_RAD
            assert d.objects_per_scene[0] <= len(plan.drops) <= d.objects_per_scene[1]


def test_a_cell_needs_a_shifted_split_and_an_id_of_zero_or_more(tmp_path: Path) -> None:
    with pytest.raises(SimError, match=r"shifted domain.*val-novel or test-novel"):
        generate(tmp_path, "train", 1, SEED, height=H, width=W, progress=False, cell=0)
    with pytest.raises(SimError, match="--cell must be 0 or more"):
        generate(tmp_path, "test-novel", 1, SEED, height=H, width=W, progress=False, cell=-1)


@pytest.fixture(scope="module")
def cell_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three scenes of cell CELL of test-novel."""
    out = tmp_path_factory.mktemp("sim_cell")
    generate(out, "test-novel", 3, SEED, height=H, width=W, workers=1, progress=False, cell=CELL)
    return out


def test_cell_dataset_records_its_cell(cell_dataset: Path, tmp_path: Path) -> None:
    coco = COCO(str(cell_dataset / "annotations.json"))
    cell = draw_cell(SEED, "test-novel", CELL)
    info = coco.dataset["info"]
    assert info["cell"] == json.loads(json.dumps(cell.record()))
    assert info["cell"]["id"] == CELL and info["split"] == "test-novel"
    anns = coco.dataset["annotations"]
    assert anns and all(0 <= a["catalogue_item"] < len(cell.catalogue) for a in anns)
    for a in anns:
        product = cell.catalogue[a["catalogue_item"]]
        assert (a["object_id"], a["kind"], a["material"]) == (
            product["object_id"], product["kind"], product["material"]
        )  # fmt: skip
    rgbs = {(cell_dataset / img["file_name"]).read_bytes() for img in coco.dataset["images"]}
    assert len(rgbs) == 3
    # Another run, with two workers: the same files.
    generate(tmp_path, "test-novel", 3, SEED, height=H, width=W, workers=2, progress=False,
             cell=CELL)  # fmt: skip
    assert _digest(tmp_path) == _digest(cell_dataset)


def test_resume_refuses_another_cell(cell_dataset: Path, tmp_path: Path) -> None:
    args = {"height": H, "width": W, "progress": False}
    with pytest.raises(SimError, match=f"cell: {CELL} -> {CELL + 1}"):
        generate(cell_dataset, "test-novel", 3, SEED, cell=CELL + 1, **args)
    with pytest.raises(SimError, match=f"cell: {CELL} -> None"):
        generate(cell_dataset, "test-novel", 3, SEED, **args)
    generate(tmp_path, "test-novel", 3, SEED, limit=0, **args)  # a split's folder, no scene yet
    with pytest.raises(SimError, match="cell: None -> 0"):
        generate(tmp_path, "test-novel", 3, SEED, cell=0, **args)


def test_sim_cli_cell(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "service.cli", "sim", "--out", str(tmp_path), "--scenes", "1",
           "--seed", "0", "--size", "48x64", "--cell", "2", "--no-progress"]  # fmt: skip
    res = subprocess.run([*cmd, "--split", "val"], capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "val-novel or test-novel" in res.stderr
    res = subprocess.run([*cmd, "--split", "val-novel", "--workers", "1"], capture_output=True,
                         text=True, check=False)  # fmt: skip
    assert res.returncode == 0, res.stderr
    info = json.loads((tmp_path / "annotations.json").read_text())["info"]
    assert info["cell"]["id"] == 2 and info["split"] == "val-novel"
