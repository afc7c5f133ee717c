"""The served 3D against the simulator's ground truth, through the service's dataplane and the
bundled model (``mmrnet geometry-eval`` on a few fresh scenes).

Floors, not exact figures: the bundled model may be retrained, and a few scenes are noisy
estimates. The full measurement (60 scenes, docs/api.md) is ``mmrnet geometry-eval``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model_export.geometry.cli import (
    angle_deg,
    evaluate,
    in_process,
    load_dataset,
    match,
    summarise,
)

REPO = Path(__file__).resolve().parent.parent
SCENES, SEED = 4, 1


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("pybullet")
    from model_export.sim.writer import generate

    out = tmp_path_factory.mktemp("sim_3d")
    generate(out, "test", SCENES, SEED, height=240, width=320, workers=1, progress=False)
    return out


def test_ground_truth_normal_is_recorded(dataset: Path) -> None:
    anns = json.loads((dataset / "annotations.json").read_text())["annotations"]
    normals = [a["visible_normal"] for a in anns if a["visible_normal"] is not None]
    assert len(normals) >= 0.9 * len(anns)
    for n, a in zip(normals, anns, strict=False):
        assert abs(sum(v * v for v in n) - 1) < 1e-4  # unit
        assert (
            sum(v * c for v, c in zip(n, a["visible_centroid_m"], strict=True)) < 0
        )  # toward camera


def test_centroid_and_normal_errors_on_matched_detections(dataset: Path, model_path: Path) -> None:
    report = evaluate(in_process(model_path, threads=2), [dataset], None)
    o = report["overall"]
    assert o["matched"] >= 10, o  # bundled model 0.2.0: 25 of the 35 objects; 0.3.0: 30
    assert o["with_centroid"] >= 0.9 * o["matched"]
    assert o["with_pick_point"] >= 0.7 * o["matched"]
    # Measured on these 4 scenes: 5.8 mm and 7.4 degrees (bundled model 0.2.0), 5.1 mm and
    # 5.1 degrees (0.3.0); the goal, on a 60-scene split (mmrnet geometry-eval), is
    # <= 10 mm and <= 10 degrees.
    assert o["centroid_mm"]["median"] <= 12.0, o
    assert o["normal_deg"]["median"] <= 12.0, o


def test_matching_and_statistics() -> None:
    square = {"size": [4, 4], "counts": [4, 2, 2, 2, 6]}  # uncompressed RLE, 2x2 block
    other = {"size": [4, 4], "counts": [0, 2, 14]}
    truth = [{"segmentation": other}, {"segmentation": square}]
    assert match([square], truth) == [(0, 1)]
    assert match([other, square], truth) == [(0, 0), (1, 1)]
    assert match([], truth) == []
    assert angle_deg([0, 0, -1], [0, 0, -1]) == 0.0
    assert abs(angle_deg([1, 0, 0], [0, 1, 0]) - 90) < 1e-9
    rows = [
        {"centroid_mm": c, "normal_deg": n, "pick_to_centroid_mm": 5.0, "pick_unavailable": None}
        for c, n in ((1.0, 2.0), (3.0, 4.0), (5.0, 6.0))
    ]
    s = summarise(rows)
    assert s["centroid_mm"]["median"] == 3.0 and s["normal_deg"]["median"] == 4.0


def test_a_dataset_without_3d_ground_truth_is_refused() -> None:
    old = REPO / "tests" / "data" / "sample"  # simulated before the 3D ground truth
    if not (old / "annotations.json").is_file():
        pytest.skip("tests/data/sample missing")
    with pytest.raises(SystemExit, match="no 3D ground truth"):
        load_dataset(old, 1)
