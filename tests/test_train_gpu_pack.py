"""The CPU side of scripts/train_gpu.sh: packing training scenes to fit the device transfer,
and unpacking them back to a dataset that training reads as it reads the original."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from model_export.data.dataset import BinPickingDataset
from model_export.training.pack import (
    ANNOTATIONS,
    TRANSFER_LIMIT,
    TRANSFER_MARGIN,
    PackError,
    pack_scenes,
    tar_size,
    transfer_room,
    unpack_scenes,
)

SAMPLE = Path(__file__).parent / "data" / "sample"
SCENES = 4
MIB = 2**20


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """SCENES scenes in the sim's layout: the sample scene, each copy's RGB shifted in colour."""
    root = tmp_path_factory.mktemp("split")
    coco = json.loads((SAMPLE / "annotations.json").read_text())
    (image,) = coco["images"]
    bgr = cv2.imread(str(SAMPLE / image["file_name"]), cv2.IMREAD_COLOR)
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    images, anns = [], []
    for i in range(SCENES):
        name = f"{i:06d}.png"
        cv2.imwrite(
            str(root / "rgb" / name), np.clip(bgr.astype(int) + 10 * i, 0, 255).astype(np.uint8)
        )
        shutil.copy(SAMPLE / image["depth_file_name"], root / "depth" / name)
        images.append(
            {**image, "id": i, "file_name": f"rgb/{name}", "depth_file_name": f"depth/{name}"}
        )
        for a in coco["annotations"]:
            anns.append({**a, "id": len(anns) + 1, "image_id": i})
    out = {**coco, "images": images, "annotations": anns}
    (root / "annotations.json").write_text(json.dumps(out))
    return root


def test_unpacked_pack_reads_as_the_original(split: Path, tmp_path: Path) -> None:
    report = pack_scenes(split, tmp_path / "pack.tar", 60 * MIB, progress=False)
    assert report.scenes == report.available == SCENES
    assert report.size == (tmp_path / "pack.tar").stat().st_size <= 60 * MIB
    unpack_scenes(tmp_path / "pack.tar", tmp_path / "data", workers=2, progress=False)
    original, unpacked = BinPickingDataset(split), BinPickingDataset(tmp_path / "data")
    assert len(unpacked) == SCENES
    for i in range(SCENES):
        a, b = original.load_raw(i), unpacked.load_raw(i)
        assert np.array_equal(a.masks, b.masks) and a.materials == b.materials
        assert np.array_equal(a.depth_m, b.depth_m, equal_nan=True)  # depth is lossless
        # JPEG 4:4:4 at quality 90: about the simulated camera noise, a little more at edges.
        diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int))
        assert diff.mean() < 4 and np.percentile(diff, 99) < 25
        sa, sb = original[i], unpacked[i]
        assert np.array_equal(sa.boxes, sb.boxes) and np.array_equal(sa.masks, sb.masks)
        assert np.array_equal(sa.depth, sb.depth) and sa.depth_usable == sb.depth_usable
        assert np.abs(sa.rgb - sb.rgb).mean() < 0.1  # normalised units
    src = json.loads((split / "annotations.json").read_text())
    got = json.loads((tmp_path / "data" / "annotations.json").read_text())
    assert got["images"] == src["images"] and got["annotations"] == src["annotations"]
    assert got["info"]["packed"]["scenes"] == SCENES
    for img in got["images"]:  # the dataset layout: PNGs under the scenes' own names
        depth = cv2.imread(str(tmp_path / "data" / img["depth_file_name"]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        assert (tmp_path / "data" / img["file_name"]).suffix == ".png"


def test_pack_is_deterministic_and_its_size_is_known(split: Path, tmp_path: Path) -> None:
    pack_scenes(split, tmp_path / "a.tar", 60 * MIB, scenes=2, progress=False)
    pack_scenes(split, tmp_path / "b.tar", 60 * MIB, scenes=2, progress=False)
    assert (tmp_path / "a.tar").read_bytes() == (tmp_path / "b.tar").read_bytes()
    with tarfile.open(tmp_path / "a.tar") as tar:
        members = tar.getmembers()
        assert [m.name for m in members][:2] == ["pack.json", ANNOTATIONS]
    assert tar_size(m.size for m in members) == (tmp_path / "a.tar").stat().st_size


def test_size_limit(split: Path, tmp_path: Path) -> None:
    one = pack_scenes(split, tmp_path / "one.tar", 60 * MIB, scenes=1, progress=False).size
    # A limit that holds two scenes but not three: as many as fit, and never over it.
    limit = one + (one - 20 * 1024) + 10 * 1024
    report = pack_scenes(split, tmp_path / "fit.tar", limit, progress=False)
    assert 1 <= report.scenes < SCENES and report.size <= limit
    with pytest.raises(PackError, match=rf"the first {SCENES} scenes .* do not fit .*: \d do"):
        pack_scenes(split, tmp_path / "all.tar", limit, scenes=SCENES, progress=False)
    with pytest.raises(PackError, match="not even one scene"):
        pack_scenes(split, tmp_path / "none.tar", 20 * 1024, progress=False)
    assert not (tmp_path / "all.tar").exists() and not (tmp_path / "none.tar").exists()
    with pytest.raises(PackError, match=r"--scenes must be 1\.\.4"):
        pack_scenes(split, tmp_path / "x.tar", limit, scenes=9, progress=False)


def test_commands_refuse_with_a_clear_error(split: Path, tmp_path: Path) -> None:
    def mmrnet(*args: str) -> subprocess.CompletedProcess[str]:
        cmd = [sys.executable, "-m", "service.cli", *args, "--no-progress"]
        return subprocess.run(cmd, capture_output=True, text=True, check=False)

    res = mmrnet("pack-scenes", "--data", str(split), "--out", str(tmp_path / "p.tar"),
                 "--max-mib", "0.01")  # fmt: skip
    assert res.returncode == 2 and "not even one scene" in res.stderr
    res = mmrnet("pack-scenes", "--data", str(split), "--out", str(tmp_path / "p.tar"))
    assert res.returncode == 0 and f"{SCENES} of {SCENES} scenes" in res.stdout
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("")
    res = mmrnet("unpack-scenes", "--archive", str(tmp_path / "p.tar"), "--out",
                 str(tmp_path / "busy"))  # fmt: skip
    assert res.returncode == 2 and "not an empty folder" in res.stderr
    (tmp_path / "bad.tar").write_bytes(b"not a tar")
    with pytest.raises(PackError, match="damaged or not a scene pack"):
        unpack_scenes(tmp_path / "bad.tar", tmp_path / "bad", progress=False)


def test_transfer_room_counts_what_the_device_tool_sends(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / ".gitignore").write_text("/.gpu/\n")
    (repo / "model.onnx").write_bytes(b"\0" * MIB)
    (repo / ".gpu" / "wheels").mkdir(parents=True)
    (repo / ".gpu" / "wheels" / "a.whl").write_bytes(b"\0" * 1000)
    pack = repo / ".gpu" / "pack.tar"
    tree = sum(p.stat().st_size for p in (repo / ".gitignore", repo / "model.onnx"))
    expected = TRANSFER_LIMIT - TRANSFER_MARGIN - tree - 1000
    assert transfer_room(repo, [repo / ".gpu" / "wheels"], pack) == expected
    with open(repo / "big.onnx", "wb") as f:  # sparse: 63 MiB on paper
        f.truncate(63 * MIB)
    with pytest.raises(PackError, match=r"no room for a pack.*largest: big\.onnx 63\.0 MiB"):
        transfer_room(repo, [], pack)
