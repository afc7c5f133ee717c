"""The model card: schedule segments from the checkpoint, totals, and cards written before."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

from model_export.checkpoint.meta import RunInfo, card_segments, is_complete, segments_of
from model_export.export.card import model_card, render_card
from service.contract import CONDITIONS

REPO = Path(__file__).resolve().parent.parent
SEGMENTS = [
    {"command": "mmrnet train --steps 4000", "data": "data/train", "data_seed": 0, "steps": 4000,
     "batch_size": 2, "peak_lr": 3e-4, "wall_time_s": 3600, "hardware": "CPU, 2 threads"},
    {"command": "mmrnet train --init-from a.onnx --steps 3000 --resume", "data": "data/train",
     "data_seed": 1, "steps": 2000, "batch_size": 8, "peak_lr": 6e-4, "wall_time_s": 600,
     "hardware": "H100",
     "resumes": [{"command": "mmrnet train --init-from a.onnx --steps 1500", "step": 1200}]},
]  # fmt: skip


def _model() -> SimpleNamespace:
    config = SimpleNamespace(
        variant="gated",
        to_dict=lambda: {"input_height": 240, "input_width": 320, "backbone_depth": 18},
    )
    return SimpleNamespace(config=config, parameters=lambda: [SimpleNamespace(numel=lambda: 1000)])


def _meta(**extra: object) -> dict:
    settings = {"steps": 2000, "batch_size": 8, "seed": 0, "dynamic_ensemble": True}
    return {"step": 2000, "elapsed_s": 600.4, "hardware": "H100", "settings": settings, **extra}


def test_the_card_records_and_renders_every_segment(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"command": "mmrnet train ...", "data": {}}))
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"not a real graph")
    card = model_card(
        _model(), _meta(segments=SEGMENTS), run / "last.pt", onnx, "m", "1.0", CONDITIONS, 17
    )
    t = card["training"]
    assert t["segments"] == SEGMENTS and t["complete"]
    assert t["steps"] == 6000 and t["wall_time_s"] == 4200  # totals over the segments
    assert card["passes"] == ["fused", "rgb", "depth"]  # the graph's output prefixes
    md = render_card(card)
    segments = md.split("## Training segments")[1].split("##")[0]
    assert "| 1 | 4000 | 2 | 0.0003 | data/train (seed 0) | 1.00 h | CPU, 2 threads |" in segments
    assert "| 2 | 2000 | 8 | 0.0006 | data/train (seed 1) | 0.17 h | H100 |" in segments
    # A segment resumed with a longer schedule names both commands, in order.
    assert (
        "`mmrnet train --init-from a.onnx --steps 1500` (to step 1200), then "
        "`mmrnet train --init-from a.onnx --steps 3000 --resume` |"
    ) in segments
    assert "Total: 6000 steps in 1.17 h." in segments
    assert "Not evaluated yet." in md


def test_a_checkpoint_without_segments_is_one_segment() -> None:
    meta = _meta()
    info = {"train_scenes": 100, "data": {"train": {"path": "data/train", "seed": 3}}}
    (segment,) = segments_of(meta, info)
    assert segment["steps"] == 2000 and segment["wall_time_s"] == 600
    assert segment["data"] == "data/train" and segment["data_seed"] == 3
    assert is_complete(meta) and not is_complete({**meta, "step": 10})
    assert RunInfo.from_meta("last.pt", {**meta, "step": 10}).complete is False


def test_the_bundled_card_from_before_still_renders() -> None:
    # The 0.2.0 card as it was committed, before segments and the condition vocabulary.
    card = json.loads((REPO / "tests" / "data" / "card_0.2.0.json").read_text())
    assert "segments" not in card["training"]  # written before segments were recorded
    assert "both" in card["evaluation"]["splits"]["test"]["ap"]  # and the condition words
    (segment,) = card_segments(card)
    assert segment["steps"] == card["training"]["steps"]
    md = render_card(card)
    test = md.split("### test (200 scenes)")[1].split("###")[0]
    ap = card["evaluation"]["splits"]["test"]["ap"]
    assert f"| fused | {ap['both']['box_ap']:.1f} | {ap['both']['mask_ap']:.1f} |" in test
    rgb_off = ap["rgb_off"]  # the depth-only condition
    assert f"| depth only (RGB off) | {rgb_off['box_ap']:.1f} | {rgb_off['mask_ap']:.1f} |" in test
    assert "| rgb_off |" not in md and "Image MC score: box 0.775, mask 0.747" in md


def test_the_card_names_each_split_in_one_line_not_a_json_dump() -> None:
    card = json.loads((REPO / "models" / "mmrnet_lite0.json").read_text())
    cell = {"id": 1, "catalogue": [{"item": 0, "object_id": 929}], "light": {"ambient": 0.25}}
    card["training"]["data"]["train"] |= {"cell": cell, "subset_of": "data/cell-1"}
    data = next(line for line in render_card(card).splitlines() if line.startswith("- Data:"))
    train = "train `data/train` (3000 scenes, split train, seed 2, 240x320, cell 1, subset of"
    assert train in data
    assert "val `data/val` (100 scenes, split val, seed 1" in data
    assert "catalogue" not in data and "{" not in data  # the cell's definition stays in the JSON


def test_a_re_export_of_the_same_file_keeps_its_measurements() -> None:
    from model_export.export.cli import MEASUREMENTS, with_earlier_measurements

    earlier = {"sha256": "a", "version": "1", **{k: {"measured": k} for k in MEASUREMENTS}}
    fresh = {"sha256": "a", "version": "2"}
    kept = with_earlier_measurements(fresh, earlier)
    assert kept["version"] == "2" and all(kept[k] == {"measured": k} for k in MEASUREMENTS)
    assert with_earlier_measurements({"sha256": "b"}, earlier) == {"sha256": "b"}  # another file


def test_a_card_exported_from_committed_weights_describes_their_last_segment(
    tmp_path: Path,
) -> None:
    # A weights file's metadata: its segments, no run of its own (0.4.3 is 0.4.2's re-exported).
    command = "mmrnet train --data data/train --out runs/seg6 --steps 3400 --seed 4 --threads 2"
    last = {**SEGMENTS[0], "command": command, "data_seed": 2, "train_scenes": 3000}
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"not a real graph")
    meta = {"segments": [SEGMENTS[1], last]}
    card = model_card(_model(), meta, tmp_path / "w.pt", onnx, "m", "1.0", CONDITIONS, 17)
    t = card["training"]
    assert t["command"] == command and t["complete"] and t["hardware"] == "CPU, 2 threads"
    assert (t["batch_size"], t["seed"], t["train_scenes"]) == (2, 4, 3000)
    assert card["dynamic_ensemble"] is True  # train's default: the command does not opt out
    assert t["data"]["train"] == {"path": "data/train", "seed": 2, "generator": None}
    assert "a snapshot" not in render_card(card)
