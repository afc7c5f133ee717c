"""sim -> train -> export -> eval through the real CLI, and ONNX parity with eager torch.

Everything runs on tiny generated scenes on the CPU: this is the path CI exercises.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pybullet")

from model_export.checkpoint.load import load_checkpoint  # noqa: E402
from model_export.checkpoint.meta import read_checkpoint  # noqa: E402
from model_export.data.dataset import BinPickingDataset  # noqa: E402
from model_export.evaluation.metrics import FrameGuard, presence_of  # noqa: E402
from model_export.evaluation.predict import OnnxPredictor, TorchPredictor  # noqa: E402
from model_export.export.graph import export_onnx  # noqa: E402
from service.cli import main  # noqa: E402
from service.contract import CONDITIONS, Condition  # noqa: E402
from service.perception.risk import FEATURES, RiskModel  # noqa: E402

SIZE = "96x128"
PARITY_THRESHOLD = 0.01  # low, so that even the barely trained model's RGB-off pass detects
MARGIN = PARITY_THRESHOLD + 0.005


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("pipeline")
    data = root / "train"
    assert main(["sim", "--out", str(data), "--split", "train", "--scenes", "4", "--seed", "3",
                 "--size", SIZE, "--workers", "1"]) == 0  # fmt: skip
    run = root / "run"
    # 40 steps: enough that objectness scores stop tying, so top-k and NMS are well defined.
    args = ["--data", str(data), "--val", str(data), "--out", str(run), "--profile", "tiny"]
    assert main(["train", *args, "--size", SIZE, "--seed", "0", "--steps", "40"]) == 0
    onnx = root / "model.onnx"
    assert main(["export", "--checkpoint", str(run / "last.pt"), "--out", str(onnx)]) == 0
    return {"data": data, "run": run, "onnx": onnx, "root": root}


def test_training_writes_checkpoint_metrics_and_curves(trained: dict[str, Path]) -> None:
    run = trained["run"]
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert [r["step"] for r in steps] == list(range(1, 41))
    assert all(np.isfinite(r["loss"]) for r in steps)
    # Dynamic ensemble draws every condition.
    assert {r["condition"] for r in steps} == set(CONDITIONS)
    assert any("val" in r for r in records)
    assert (run / "curves.png").stat().st_size > 0
    info = json.loads((run / "run.json").read_text())
    assert info["command"].startswith("mmrnet train")


def test_resume_continues_from_the_checkpoint(trained: dict[str, Path]) -> None:
    run = trained["run"]
    assert main(["train", "--data", str(trained["data"]), "--out", str(run), "--profile", "tiny",
                 "--size", SIZE, "--steps", "42", "--resume"]) == 0  # fmt: skip
    _, meta = load_checkpoint(run / "last.pt")
    assert meta["step"] == 42
    # One segment, resumed with a longer schedule: the card keeps what ran before, and how.
    (segment,) = read_checkpoint(run / "last.pt")["segments"]
    assert segment["steps"] == 42 and "--resume" in segment["command"]
    (resume,) = segment["resumes"]
    assert resume["step"] == 40 and "--steps 40" in resume["command"]


def test_export_writes_card_and_metadata(trained: dict[str, Path]) -> None:
    card = json.loads(trained["onnx"].with_suffix(".json").read_text())
    assert card["variant"] == "gated" and card["passes"] == ["fused", "rgb", "depth"]
    assert card["training"]["command"].startswith("mmrnet train")
    predictor = OnnxPredictor(trained["onnx"])
    meta = predictor.session.get_modelmeta().custom_metadata_map
    assert (meta["input_height"], meta["input_width"]) == ("96", "128")


def test_export_folds_the_pretrained_trunks_norm_and_writes_groupnorm_as_channel_means(
    trained: dict[str, Path], tmp_path: Path
) -> None:
    """The trained (pretrained-trunk) model's graph has no normalisation node at all: its
    frozen BatchNorm is folded and its FPN has none. The ResNet trunks' GroupNorm (models up to
    0.4.2) exports as per-channel means."""
    onnx = pytest.importorskip("onnx")
    from model_export.model import ModelConfig, build_model

    ops = {node.op_type for node in onnx.load(trained["onnx"]).graph.node}
    assert not ops & {"BatchNormalization", "InstanceNormalization", "GlobalAveragePool"}
    path = tmp_path / "resnet.onnx"
    resnet = build_model(ModelConfig(input_height=64, input_width=96)).eval()
    export_onnx(resnet, path, ("fused",), "resnet", "0")
    ops = {node.op_type for node in onnx.load(path).graph.node}
    assert "GlobalAveragePool" in ops and "InstanceNormalization" not in ops


@pytest.fixture(scope="module")
def parity(trained: dict[str, Path]) -> tuple[TorchPredictor, OnnxPredictor, BinPickingDataset]:
    """The trained checkpoint eager and exported, at the parity score threshold."""
    model, _ = load_checkpoint(trained["run"] / "last.pt", {"score_threshold": PARITY_THRESHOLD})
    # The raw weights: after a few steps the EMA is still close to the random initialisation,
    # which amplifies float32 differences far beyond what a trained model shows.
    model.load_state_dict(read_checkpoint(trained["run"] / "last.pt")["model"])
    path = trained["root"] / "parity.onnx"
    export_onnx(model, path, ("fused", "rgb", "depth"), "parity", "0")
    # One thread each: a barely trained model has many scores within float noise of each
    # other, and threaded reductions reorder sums differently in the two runtimes.
    torch.set_num_threads(1)
    return (
        TorchPredictor(model),
        OnnxPredictor(path, threads=1),
        BinPickingDataset(trained["data"], (96, 128)),
    )


@pytest.mark.parametrize("condition", CONDITIONS)
def test_onnx_matches_eager_torch_on_generated_scenes(
    parity: tuple[TorchPredictor, OnnxPredictor, BinPickingDataset], condition: Condition
) -> None:
    eager, onnx, dataset = parity
    presence = presence_of(condition)
    compared = 0
    for i in range(len(dataset)):
        s = dataset[i]
        a, b = eager(s.rgb, s.depth, presence), onnx(s.rgb, s.depth, presence)
        # With one modality the service reads only the fused pass; the graph's other passes
        # then see one or no modality and are never used (nor exactly defined).
        used = a.passes if condition is Condition.FUSED else {Condition.FUSED: None}
        for name in used:
            det, other = a.passes[name], b.passes[name]
            # Scores within float noise of the threshold may fall either side of it.
            x, y = det.scores > MARGIN, other.scores > MARGIN
            assert x.sum() == y.sum()
            # A barely trained tiny model amplifies float32 differences (GroupNorm exports as
            # per-channel means, model_export/model/norm.py) to ~5e-4 relative; the trained
            # default model's checkpoint, exported so, agrees to 3e-6 in score (`mmrnet export
            # --verify`, which records it in the card).
            np.testing.assert_allclose(det.boxes[x], other.boxes[y], atol=0.1)
            np.testing.assert_allclose(det.scores[x], other.scores[y], atol=5e-3)
            np.testing.assert_allclose(det.masks[x], other.masks[y], atol=2e-2)
            compared += int(x.sum())
        np.testing.assert_allclose(a.gate_weights, b.gate_weights, atol=2e-3)
    assert compared > 0


def test_onnx_handles_an_image_without_detections(trained: dict[str, Path]) -> None:
    model, _ = load_checkpoint(trained["run"] / "last.pt")
    model.roi_heads.score_thresh = 1.01  # nothing can pass: every pass returns zero objects
    path = trained["root"] / "empty.onnx"
    export_onnx(model, path, ("fused", "rgb", "depth"), "empty", "0")
    out = OnnxPredictor(path)(
        np.zeros((3, 96, 128), np.float32),
        np.zeros((1, 96, 128), np.float32),
        np.ones(2, np.float32),
    )
    for det in out.passes.values():
        assert det.boxes.shape == (0, 4) and det.masks.shape == (0, 28, 28)
    assert out.gate_weights.shape == (2, 12, 16)


def test_eval_writes_report_and_updates_the_card(trained: dict[str, Path]) -> None:
    out = trained["root"] / "eval"
    card = trained["onnx"].with_suffix(".json")
    args = ["--onnx", str(trained["onnx"]), "--data", str(trained["data"]), "--out", str(out)]
    assert main(["eval", *args, "--card", str(card), "--score-threshold", "0.3"]) == 0
    report = json.loads((out / "eval.json").read_text())
    split = report["splits"]["train"]
    assert set(split["ap"]) == set(CONDITIONS)
    assert 0.0 <= split["ap"]["fused"]["mask_ap"] <= 100.0
    assert (out / "eval.png").stat().st_size > 0
    evaluated = json.loads(card.read_text())
    assert evaluated["evaluation"]["splits"]["train"]["num_scenes"] == 4
    assert evaluated["evaluation"]["model_sha256"] == evaluated["sha256"]
    assert "## Evaluation" in card.with_suffix(".md").read_text()


def test_frame_guard_counts_the_frames_below_its_threshold() -> None:
    guard = FrameGuard.measure(0.5, [0.4, 0.5, 0.6, 0.2])
    assert (guard.frames, guard.guarded) == (4, 0.5)  # 0.5 itself passes, as in the service
    assert FrameGuard.measure(0.5, []).guarded is None  # no frame with detections


@pytest.mark.parametrize(("image_mc_threshold", "guarded"), [(0.0, 0.0), (1.01, 1.0)])
def test_eval_measures_the_frame_guard_of_the_risk_model_beside_the_onnx(
    trained: dict[str, Path], image_mc_threshold: float, guarded: float
) -> None:
    root = trained["root"] / f"guard-{image_mc_threshold}"
    root.mkdir()
    onnx = root / "model.onnx"
    onnx.symlink_to(trained["onnx"])
    # No trees: only the frame guard matters here.
    risk = RiskModel(FEATURES, 0.0, 1.0, (), np.array([0.0, 1.0]), np.array([0.0, 1.0]), 0.5, {},
                     image_mc_threshold=image_mc_threshold)  # fmt: skip
    (root / "model.risk.json").write_text(json.dumps(risk.to_json()))
    args = ["--onnx", str(onnx), "--data", str(trained["data"]), "--out", str(root / "eval")]
    # At the parity threshold the barely trained model detects in every frame.
    assert main(["eval", *args, "--score-threshold", str(PARITY_THRESHOLD)]) == 0
    report = json.loads((root / "eval" / "eval.json").read_text())
    frame_guard = report["splits"]["train"]["frame_guard"]
    assert frame_guard == {"image_mc_threshold": image_mc_threshold, "frames": 4,
                           "guarded": guarded}  # fmt: skip
    assert f"below {image_mc_threshold:.3f}" in (root / "eval" / "eval.md").read_text()
