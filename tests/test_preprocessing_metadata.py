"""Preprocessing parameters travel in the ONNX metadata: export writes them (deterministically),
the service reads and applies them, and refuses a setting that contradicts them."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from api_helpers import png_bytes

from service.contract import Modality
from service.dataplane.result import SegmentParams
from service.dataplane.segment import run_segment
from service.inference.session import ModelLoadError, OnnxModel
from service.perception.preprocess import (
    DEPTH_NORMALIZATION,
    METADATA_KEY,
    DepthRange,
    PreprocessParams,
)
from service.settings import Settings

# The sample scene's depth lies within 0.54-0.77 m: with this range none of it is valid.
FAR_ONLY = PreprocessParams(depth_range=DepthRange(0.8, 5.0))


def with_metadata(model_path: Path, out: Path, value: str) -> Path:
    """A copy of ``model_path`` whose ``preprocessing`` metadata is ``value`` (no card beside
    it: the card names the original's sha256)."""
    onnx = pytest.importorskip("onnx")
    proto = onnx.load(str(model_path))
    kept = [(p.key, p.value) for p in proto.metadata_props if p.key != METADATA_KEY]
    del proto.metadata_props[:]
    for key, v in [*kept, (METADATA_KEY, value)]:
        proto.metadata_props.add(key=key, value=v)
    onnx.save(proto, str(out))
    return out


@pytest.fixture(scope="module")
def far_only_model(model_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return with_metadata(model_path, tmp_path_factory.mktemp("far") / "m.onnx", FAR_ONLY.to_json())


def test_params_round_trip_through_their_metadata_value() -> None:
    for params in (PreprocessParams(), FAR_ONLY):
        assert PreprocessParams.from_json(params.to_json()) == params
    text = PreprocessParams().to_json()
    assert json.loads(text) == {
        "depth_min_m": 0.05,
        "depth_max_m": 5.0,
        "depth_max_invalid_fraction": 0.9,
        "rgb_mean": [0.485, 0.456, 0.406],
        "rgb_std": [0.229, 0.224, 0.225],
        "depth_normalization": DEPTH_NORMALIZATION,
        "letterbox_rgb_pad": 0,
    }
    assert text == json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"depth_normalization": "log"}, "implements"),
        ({"unknown": 1}, "keys"),
        ({"depth_min_m": None}, "malformed"),
        ({"rgb_std": [0.2, 0.0, 0.2]}, "out of range"),
        ({"depth_min_m": 6.0}, "out of range"),
        ({"rgb_mean": [0.5, 0.5]}, "malformed"),
    ],
)
def test_metadata_that_cannot_be_applied_is_refused(change: dict[str, Any], message: str) -> None:
    data = json.loads(PreprocessParams().to_json()) | change
    with pytest.raises(ValueError, match=message):
        PreprocessParams.from_json(json.dumps(data))
    with pytest.raises(ValueError, match="keys"):
        PreprocessParams.from_json(json.dumps({"depth_min_m": 0.05}))


@pytest.mark.slow
def test_export_records_the_preprocessing_and_stays_bit_reproducible(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from arch_fixture import seeded_state_dict

    from model_export.export.graph import export_onnx
    from model_export.model import ModelConfig, build_model

    model = build_model(ModelConfig(input_height=64, input_width=96)).eval()
    # Seeded weights, as test_export_identity's (a freshly initialised model does not export).
    state = seeded_state_dict({k: tuple(v.shape) for k, v in model.state_dict().items()})
    model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    paths = [tmp_path / "a.onnx", tmp_path / "b.onnx"]
    for path in paths:
        export_onnx(model, path, ("fused", "rgb", "depth"), "small", "0")
    assert paths[0].read_bytes() == paths[1].read_bytes()
    loaded = OnnxModel(paths[0], intra_op_threads=1)
    meta = loaded.session.get_modelmeta().custom_metadata_map
    assert meta[METADATA_KEY] == PreprocessParams().to_json()
    assert loaded.info.preprocessing == PreprocessParams()


def test_a_model_without_the_metadata_gets_the_defaults_it_was_trained_with(
    model_path: Path,
) -> None:
    # The bundled 0.3.0 predates the metadata (models/ is re-exported at the next release).
    info = OnnxModel(model_path, intra_op_threads=1).info
    assert info.preprocessing == PreprocessParams()


def test_the_service_preprocesses_with_the_models_parameters(
    far_only_model: Path, scene_files: dict[str, bytes]
) -> None:
    model = OnnxModel(far_only_model, intra_op_threads=1)
    assert model.info.preprocessing == FAR_ONLY
    params = SegmentParams(0.5, 0.72, 0.5, None, False)
    result = run_segment(model, Settings(), params, scene_files["rgb"], scene_files["depth"], "r")
    # The settings say 0.05-5 m (their defaults); the model's range makes the depth invalid.
    assert result.health[Modality.DEPTH].reason == "depth_empty"
    assert result.mode == "rgb_only"


def test_malformed_metadata_refuses_the_model(model_path: Path, tmp_path: Path) -> None:
    bad = with_metadata(model_path, tmp_path / "bad.onnx", '{"depth_min_m": 0.05}')
    with pytest.raises(ModelLoadError, match="metadata preprocessing has keys"):
        OnnxModel(bad, intra_op_threads=1)


def test_a_setting_that_contradicts_the_model_refuses_the_start(
    make_client: Callable[..., Any], far_only_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MMRNET_DEPTH_MIN_M", "0.05")
    # The re-exported file has no risk model of its own: the MC policy, which needs none.
    client = make_client(model_path=far_only_model, safety_policy="mc")
    assert client.get("/healthz").status_code == 200
    ready = client.get("/readyz")
    assert ready.status_code == 503 and "MMRNET_DEPTH_MIN_M=0.05" in ready.text
    # Restating the model's value is fine; so is leaving it unset (the model's is used).
    monkeypatch.setenv("MMRNET_DEPTH_MIN_M", "0.8")
    ready = make_client(model_path=far_only_model, safety_policy="mc").get("/readyz")
    assert ready.status_code == 200
    monkeypatch.delenv("MMRNET_DEPTH_MIN_M")
    client = make_client(model_path=far_only_model, safety_policy="mc")
    assert client.get("/readyz").status_code == 200
    assert client.get("/v1/model").json()["preprocessing"] == FAR_ONLY.to_dict()


def test_a_setting_that_contradicts_the_defaults_refuses_a_model_without_metadata(
    make_client: Callable[..., Any],
) -> None:
    ready = make_client(depth_max_invalid_fraction=0.5, depth_max_m=4.0).get("/readyz")
    assert ready.status_code == 503
    assert "MMRNET_DEPTH_MAX_M=4.0" in ready.text
    assert "MMRNET_DEPTH_MAX_INVALID_FRACTION=0.5" in ready.text
    assert make_client(depth_max_m=5.0).get("/readyz").status_code == 200


def test_depth_health_follows_the_models_invalid_limit(model_path: Path, tmp_path: Path) -> None:
    """depth_max_invalid_fraction from the metadata is the health check's limit too."""
    strict = PreprocessParams(depth_max_invalid_fraction=0.2)
    model = OnnxModel(with_metadata(model_path, tmp_path / "s.onnx", strict.to_json()), 1)
    depth = np.full((240, 320), 700, np.uint16)
    depth[:, :100] = 0  # 31% invalid
    depth[100:140, 150:200] = 650
    rgb = np.random.default_rng(0).integers(30, 220, (240, 320, 3), dtype=np.uint8)
    params = SegmentParams(0.5, 0.72, 0.5, None, False)
    result = run_segment(model, Settings(), params, png_bytes(rgb), png_bytes(depth), "r")
    assert result.health[Modality.DEPTH].reason == "depth_mostly_invalid"
