"""Weights recovered from the bundled ONNX export, and the compact weights file format."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from model_export.checkpoint.meta import RunInfo  # noqa: E402
from model_export.checkpoint.weights import (  # noqa: E402
    FORMAT,
    load_init_weights,
    load_weights,
    save_weights,
)
from service.perception.preprocess import METADATA_KEY, PreprocessParams  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
BUNDLED = REPO / "models" / "mmrnet_default.onnx"
WEIGHTS = REPO / "models" / "mmrnet_default.weights.pt"
SAMPLE = REPO / "tests" / "data" / "sample"
PRESENCES = ([1, 1], [1, 0], [0, 1])
# Max abs differences allowed: >10x those measured (boxes in pixels of the 320x240 input).
TOLERANCE = {"boxes": 1e-3, "scores": 1e-4, "masks": 1e-4, "gates": 1e-5}


@pytest.fixture
def one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def assert_outputs_close(a, b, boxes: float, scores: float, masks: float, gates: float) -> None:
    for name, det in a.passes.items():
        other = b.passes[name]
        assert len(det.scores) == len(other.scores), name
        np.testing.assert_allclose(det.boxes, other.boxes, rtol=0, atol=boxes)
        np.testing.assert_allclose(det.scores, other.scores, rtol=0, atol=scores)
        np.testing.assert_allclose(det.masks, other.masks, rtol=0, atol=masks)
    np.testing.assert_allclose(a.gate_weights, b.gate_weights, rtol=0, atol=gates)


def metadata_of(path: Path) -> dict[str, str]:
    import onnx

    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


@pytest.mark.slow
def test_weights_recovered_from_the_bundled_onnx_reproduce_it(one_thread, tmp_path: Path) -> None:
    if not BUNDLED.is_file():
        pytest.skip(f"bundled model {BUNDLED} not exported yet")
    import onnx
    from onnx import numpy_helper

    from model_export.data.dataset import BinPickingDataset
    from model_export.evaluation.predict import OnnxPredictor, TorchPredictor
    from model_export.export.graph import export_onnx
    from model_export.model import ModelConfig, build_model

    state, config, metadata = load_init_weights(BUNDLED)
    card = json.loads(BUNDLED.with_suffix(".json").read_text())
    assert config == ModelConfig(**card["model"]).to_dict()
    assert "recovered" in metadata["source"]
    assert sum(seg["steps"] for seg in metadata["segments"]) == card["training"]["steps"]
    # The initializers that kept their torch names come back bit for bit.
    named = [i for i in onnx.load(str(BUNDLED)).graph.initializer if i.name.startswith("model.")]
    assert named
    for init in named:
        name = init.name.removeprefix("model.")
        assert np.array_equal(state[name].numpy(), numpy_helper.to_array(init)), name
    model = build_model(ModelConfig(**config)).eval()
    model.load_state_dict(state)
    path = tmp_path / "recovered.onnx"
    export_onnx(model, path, ("fused", "rgb", "depth"), "recovered", "0")
    bundled, exported, eager = (
        OnnxPredictor(BUNDLED, 1),
        OnnxPredictor(path, 1),
        TorchPredictor(model),
    )
    sample = BinPickingDataset(SAMPLE, (model.config.input_height, model.config.input_width))[0]
    detections = 0
    for presence in PRESENCES:
        p = np.array(presence, np.float32)
        reference = bundled(sample.rgb, sample.depth, p)
        detections += len(reference.passes["fused"].scores)
        # Measured on the sample scene: boxes 7.6e-5 px, scores 2.7e-6, masks 1.9e-5, gate
        # weights 5.1e-7 (the re-export writes GroupNorm as per-channel means, model/norm.py,
        # the bundled file as InstanceNormalization: float32 rounding differs slightly).
        assert_outputs_close(exported(sample.rgb, sample.depth, p), reference, **TOLERANCE)
        # Eager torch, measured: boxes 3.1e-5 px, scores 4.2e-7, masks 1.1e-5, gates 2.4e-7.
        assert_outputs_close(eager(sample.rgb, sample.depth, p), reference, **TOLERANCE)
    assert detections > 0


def test_save_weights_round_trip_in_float16(tmp_path: Path) -> None:
    generator = torch.Generator().manual_seed(0)
    state = {
        "conv.weight": torch.randn(8, 4, 3, 3, generator=generator),
        "conv.bias": torch.randn(8, generator=generator) * 1e-3,
        "counter": torch.tensor([3], dtype=torch.int64),
    }
    path = tmp_path / "w.pt"
    save_weights(state, path, {"source": "test", "steps": 7}, {"variant": "gated"})
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FORMAT
    assert payload["state_dict"]["conv.weight"].dtype == torch.float16
    loaded, config, metadata = load_weights(path)
    assert config == {"variant": "gated"} and metadata == {"source": "test", "steps": 7}
    assert loaded["counter"].dtype == torch.int64 and loaded["counter"].item() == 3
    for k in ("conv.weight", "conv.bias"):
        assert loaded[k].dtype == torch.float32
        # float16 keeps 11 significant bits: relative error <= 2^-11 (normal numbers).
        torch.testing.assert_close(loaded[k], state[k], rtol=2**-11, atol=1e-7)
    assert load_init_weights(path)[0].keys() == loaded.keys()
    with pytest.raises(ValueError, match="not finite"):
        save_weights({"big": torch.tensor([1e6])}, tmp_path / "big.pt", {}, {})


@pytest.mark.slow
def test_committed_weights_reproduce_the_bundled_model(tmp_path: Path) -> None:
    """Provenance: the committed weights, exported now, give the bundled ONNX's outputs bit for
    bit, and both name the same training segments."""
    from arch_fixture import run_onnx

    from model_export.export.graph import export_onnx
    from model_export.model import ModelConfig, build_model
    from service.contract import CONDITIONS

    assert WEIGHTS.stat().st_size <= 30 * 2**20
    state, config, metadata = load_weights(WEIGHTS)
    card = json.loads(BUNDLED.with_suffix(".json").read_text())
    # Fields added since (the trunk, ...) mean, by their defaults, what the file was trained as.
    assert ModelConfig(**config).to_dict() == ModelConfig(**card["model"]).to_dict()
    assert metadata["onnx_sha256"] == hashlib.sha256(BUNDLED.read_bytes()).hexdigest()
    assert metadata["segments"] == card["training"]["segments"]
    assert sum(s["steps"] for s in metadata["segments"]) == card["training"]["steps"]
    model = build_model(ModelConfig(**config)).eval()
    model.load_state_dict(state)  # strict: every key, every shape
    path = tmp_path / "reexported.onnx"
    export_onnx(model, path, CONDITIONS, card["name"], card["version"])
    ours, bundled = run_onnx(path), run_onnx(BUNDLED)
    assert sum(len(v) for k, v in bundled.items() if k.endswith("_scores")) > 10
    for key, value in bundled.items():
        assert np.array_equal(ours[key], value), key
    # And the metadata. A bundled file exported before the preprocessing metadata lacks that
    # key: the service then applies the defaults, which the re-export must record.
    ours_meta, bundled_meta = metadata_of(path), metadata_of(BUNDLED)
    defaults = PreprocessParams().to_json()
    assert ours_meta.pop(METADATA_KEY) == bundled_meta.pop(METADATA_KEY, defaults)
    assert ours_meta == bundled_meta


def test_load_init_weights_reads_a_trainer_checkpoint(tmp_path: Path) -> None:
    # The dict of training.py's Trainer._save, with a small stand-in model.
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.GroupNorm(2, 4))
    optimizer = torch.optim.AdamW(model.parameters())
    model(torch.ones(1, 3, 5, 5)).sum().backward()
    optimizer.step()
    path = tmp_path / "last.pt"
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "step": 42,
            "elapsed_s": 12.5,
            "config": {"variant": "gated", "anchor_sizes": (16, 32)},
            "settings": {"out": str(tmp_path), "steps": 100, "time_budget_s": None},
            "condition_rng": np.random.default_rng(0).bit_generator.state,
            "hardware": "CPU",
        },
        path,
    )
    state, config, metadata = load_init_weights(path)
    assert config["variant"] == "gated" and "step 42" in metadata["source"]
    assert state.keys() == model.state_dict().keys()
    for k, v in model.state_dict().items():
        assert torch.equal(state[k], v)
    # With EMA weights and segments (what the trainer saves now): those are taken.
    ema = {k: v + 1 for k, v in model.state_dict().items()}
    segments = [{"command": "mmrnet train ...", "steps": 42}]
    payload = torch.load(path, weights_only=True) | {"ema": ema, "segments": segments}
    torch.save(payload, path)
    state, _, metadata = load_init_weights(path)
    assert all(torch.equal(state[k], v) for k, v in ema.items())
    assert metadata["segments"] == segments


def test_a_weights_file_reports_its_whole_schedule(tmp_path: Path) -> None:
    """The study's runs table names the bundled weights' schedule, not a run of 0 steps."""
    segments = [
        {"steps": 6000, "wall_time_s": 6000, "hardware": "CPU A", "command": "mmrnet train a"},
        {"steps": 3066, "wall_time_s": 5280, "hardware": "CPU B", "command": "mmrnet train b"},
    ]
    path = tmp_path / "w.pt"
    save_weights({"w": torch.zeros(1)}, path, {"segments": segments}, {"variant": "gated"})
    payload = torch.load(path, weights_only=True)
    info = RunInfo.from_meta(path, {"config": payload["config"], **payload["metadata"]})
    assert (info.step, info.steps, info.elapsed_s) == (9066, 9066, 11280.0)
    assert info.complete and info.hardware == "CPU B" and info.command == "mmrnet train b"
