"""The sample scene's served masks, pick-risk features and 3D, pinned.

``tests/data/sample_replay.npz`` holds the bundled model's three passes on
``tests/data/sample`` (the rows at the default score threshold, float32 as onnxruntime gave
them) and what the dataplane made of them at commit b32ba80, before mask pasting became one
implementation (``masks.paste_mask``, also at a grid step): each object's RLE, the
pick-risk features (``service/perception/risk.py``, with the depth evidence read on the 3D
grid) and the 3D centroid and pick point, for the upload as it is (320x240) and twice its size
(640x480, where the 3D grid samples every 2nd or 3rd pixel). Replaying the passes instead of
running the model keeps the check exact on every CPU.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from api_helpers import png_bytes

from service.contract import Condition
from service.dataplane.result import SegmentParams, SegmentResult
from service.dataplane.segment import run_segment
from service.inference.session import ModelInfo, ModelOutput, PassOutput
from service.perception.calibration import parse_intrinsics
from service.settings import Settings

DATA = Path(__file__).resolve().parent / "data"
SAMPLE = DATA / "sample"
REPLAY = DATA / "sample_replay.npz"
SCALES = (1, 2)


@dataclass
class ReplayModel:
    """The bundled model's recorded passes on the sample scene, whatever the input."""

    passes: dict[Condition, PassOutput]
    info: ModelInfo = field(
        default_factory=lambda: ModelInfo("mmrnet_default", "", "0.4.2", "gated", 240, 320, 28, 0.3)
    )

    def run(self, *_: object) -> ModelOutput:
        return ModelOutput(self.passes, None)


def replayed(recorded: dict[str, np.ndarray], scale: int) -> SegmentResult:
    """The dataplane on the sample scene, ``scale`` times its size, with the recorded passes."""
    passes = {
        c: PassOutput(*(recorded[f"{c.value}_{k}"] for k in ("boxes", "scores", "masks")))
        for c in Condition
    }
    rgb = cv2.imread(str(SAMPLE / "rgb.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
    depth = cv2.imread(str(SAMPLE / "depth.png"), cv2.IMREAD_UNCHANGED)
    rgb, depth = (np.repeat(np.repeat(a, scale, 0), scale, 1) for a in (rgb, depth))
    camera = json.loads((SAMPLE / "annotations.json").read_text())["images"][0]["intrinsics"]
    settings = Settings(safety_policy="mc", api_key=None)  # the features need no risk file
    params = replace(
        SegmentParams.defaults(settings, 0.3),
        intrinsics=parse_intrinsics(json.dumps({**camera, "width": 320, "height": 240})),
    )
    model = ReplayModel(passes)
    return run_segment(model, settings, params, png_bytes(rgb), png_bytes(depth), "replay")


def observed(result: SegmentResult) -> dict[str, np.ndarray]:
    """What the pin compares: RLEs, risk features, 3D centroids and pick points (NaN: none)."""

    def point(v: np.ndarray | None) -> np.ndarray:
        return np.full(3, np.nan) if v is None else np.asarray(v, np.float64)

    geometry = [o.geometry for o in result.objects]
    assert result.risk_features is not None and all(g is not None for g in geometry)
    return {
        "rles": np.array([o.rle["counts"] for o in result.objects]),
        "features": result.risk_features,
        "centroids": np.array([point(g.centroid) for g in geometry]),
        "picks": np.array([point(g.pick.point if g.pick else None) for g in geometry]),
    }


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray]:
    with np.load(REPLAY) as f:
        return dict(f)


@pytest.mark.parametrize("scale", SCALES)
def test_masks_risk_features_and_3d_of_the_sample_scene_are_unchanged(recorded, scale) -> None:
    got = observed(replayed(recorded, scale))
    assert len(got["rles"]) == 14  # the sample's detections at the default threshold
    np.testing.assert_array_equal(got.pop("rles"), recorded[f"rles@{scale}"])
    for name, value in got.items():
        # The depth steps' float32 OpenCV filters differ by an ulp from run to run.
        np.testing.assert_allclose(value, recorded[f"{name}@{scale}"], rtol=1e-6, err_msg=name)
