"""``mmrnet release-cell``: a candidate that is not better than the model serving the cell is
refused with its figures and leaves nothing behind; the risk's halves never share a scene."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from model_export.data.subsets import scene_of, split_scenes, write_subset

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "tests" / "data" / "sample"


def cell_split(tmp: Path, name: str, copies: int) -> Path:
    """The sample scene ``copies`` times over as a split (image i its own scene, or scene
    "s{i // 2}" for pairs), as ``mmrnet label-import`` lays one out."""
    image = json.loads((SAMPLE / "annotations.json").read_text())["images"][0]
    images = [{**image, "id": i, "split_group": f"s{i // 2}"} for i in range(copies)]
    out = write_subset(SAMPLE, images, tmp / name)
    coco = json.loads((SAMPLE / "annotations.json").read_text())
    annotations = [
        {**a, "id": i * 1000 + a["id"], "image_id": i}
        for i in range(copies)
        for a in coco["annotations"]
    ]
    (out / "annotations.json").write_text(
        json.dumps({**coco, "images": images, "annotations": annotations})
    )
    return out


def test_the_risks_halves_split_by_scene(tmp_path: Path) -> None:
    heldout = cell_split(tmp_path, "heldout", 8)
    fit, report = split_scenes(heldout, tmp_path / "halves", seed=0)
    scenes = [
        {scene_of(im) for im in json.loads((d / "annotations.json").read_text())["images"]}
        for d in (fit, report)
    ]
    assert scenes[0] and scenes[1] and not scenes[0] & scenes[1]
    assert len(scenes[0] | scenes[1]) == 4
    assert (fit / "rgb.png").exists() or any((fit / p).exists() for p in ("rgb", "depth"))


def test_subset_takes_a_scene_range_of_a_split(tmp_path: Path) -> None:
    from model_export.data.dataset import BinPickingDataset
    from service.cli import main

    cell = cell_split(tmp_path, "cell", 6)
    out = tmp_path / "heldout"
    assert main(["subset", "--data", str(cell), "--scenes", "2:5", "--out", str(out)]) == 0
    coco = json.loads((out / "annotations.json").read_text())
    assert [im["id"] for im in coco["images"]] == [2, 3, 4]
    assert {a["image_id"] for a in coco["annotations"]} == {2, 3, 4}
    assert coco["info"]["num_scenes"] == 3
    assert len(BinPickingDataset(out, (240, 320))) == 3  # its images resolve through the links
    with pytest.raises(SystemExit, match="exists"):
        main(["subset", "--data", str(cell), "--scenes", ":2", "--out", str(out)])
    with pytest.raises(SystemExit, match="no scenes"):
        main(["subset", "--data", str(cell), "--scenes", "6:", "--out", str(tmp_path / "none")])
    with pytest.raises(SystemExit):  # argparse: exit status 2, the error names the range
        main(["subset", "--data", str(cell), "--scenes", "200", "--out", str(tmp_path / "x")])


@pytest.mark.slow
def test_a_candidate_no_better_than_the_baseline_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    cell = tmp_path / "cell"
    cell_split(cell, "train", 2)
    cell_split(cell, "heldout", 2)

    def mmrnet(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "service.cli", *args],
            cwd=tmp_path, capture_output=True, text=True, timeout=600,
        )  # fmt: skip

    trained = mmrnet(
        "train", "--data", str(SAMPLE), "--out", "run", "--profile", "tiny", "--threads", "1"
    )
    assert trained.returncode == 0, trained.stderr[-2000:]
    release = mmrnet(
        "release-cell", "--checkpoint", "run/last.pt", "--cell", str(cell),
        "--baseline", str(REPO / "models" / "mmrnet_default.onnx"), "--out", "released",
    )  # fmt: skip
    assert release.returncode == 3, release.stdout[-2000:] + release.stderr[-2000:]
    assert "REFUSED" in release.stdout and "against the baseline's" in release.stdout
    figures = json.loads(release.stdout.strip().splitlines()[-1])
    assert figures["passed"] is False and figures["baseline"] > figures["candidate"]
    assert not (tmp_path / "released").exists() and not (tmp_path / "released.partial").exists()
