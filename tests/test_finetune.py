"""Fine-tuning on a cell's frames: a warm start that replays the scenes the model knew."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from model_export.checkpoint.weights import load_init_weights  # noqa: E402
from model_export.training.loop import replay_mix  # noqa: E402
from model_export.training.schedule import TrainSettings, train_settings  # noqa: E402

SAMPLE = Path(__file__).parent / "data" / "sample"


def test_replay_mix_draws_the_replayed_share() -> None:
    cell, replay = list(range(10)), list(range(100, 400))  # a few cell frames, many replayed
    data, sampler = replay_mix(cell, replay, 0.3)
    torch.manual_seed(0)
    draws = [data[i] for _, i in zip(range(4000), iter(sampler), strict=False)]
    replayed = sum(d >= 100 for d in draws) / len(draws)
    assert abs(replayed - 0.3) < 0.03
    # Each set's scenes uniformly within it: every cell frame is drawn.
    assert {d for d in draws if d < 100} == set(cell)


def test_finetune_profile_ema_forgets_the_warm_start() -> None:
    def settings(**kwargs: Any) -> TrainSettings:
        return train_settings(data=Path("cell"), out=Path("run"), command="mmrnet train", **kwargs)

    finetune = settings(profile="finetune").schedule
    # What is left of the warm start in the EMA when the schedule ends.
    assert finetune.ema_decay**finetune.steps < 0.05
    assert settings(profile="cpu").schedule.ema_decay == 0.999
    assert settings(profile="finetune", ema_decay=0.9).schedule.ema_decay == 0.9
    assert settings(profile="finetune").record()["ema_decay"] == finetune.ema_decay
    # The cell recipe's input is the profile's; a given one wins.
    assert settings(profile="finetune").size == (360, 480)
    assert settings(profile="cpu").size == (240, 320)
    assert settings(profile="finetune", size=(240, 320)).size == (240, 320)


@pytest.mark.slow
def test_finetune_warm_starts_replays_and_records_its_segment(tmp_path: Path) -> None:
    def mmrnet(*args: str) -> None:
        subprocess.run([sys.executable, "-m", "service.cli", *args], check=True, cwd=tmp_path)

    mmrnet("train", "--data", str(SAMPLE), "--out", "base", "--profile", "tiny", "--threads", "1")
    mmrnet(
        "train", "--data", str(SAMPLE), "--out", "cell", "--profile", "tiny", "--threads", "1",
        "--init-from", "base/last.pt", "--replay", str(SAMPLE), "--replay-fraction", "0.5",
        "--freeze", "depth_trunk",
    )  # fmt: skip
    base, _, _ = load_init_weights(tmp_path / "base" / "last.pt")  # the warm start
    state = torch.load(tmp_path / "cell" / "last.pt", weights_only=False)
    # The frozen part kept its warm start's weights to the bit; the RGB trunk trained on.
    tuned = state["model"]
    depth = [k for k in tuned if k.startswith("backbones.depth.")]
    rgb = [k for k in tuned if k.startswith("backbones.rgb.") and tuned[k].is_floating_point()]
    assert depth and all(torch.equal(tuned[k], base[k]) for k in depth)
    assert any(not torch.equal(tuned[k], base[k]) for k in rgb)
    first, second = state["segments"]
    assert first["replay"] is None and second["replay"] == {"data": str(SAMPLE), "fraction": 0.5}
    assert first["frozen"] == [] and second["frozen"] == ["depth_trunk"]
    assert second["init_from"] == "base/last.pt" and second["steps"] == 6
    run = json.loads((tmp_path / "cell" / "run.json").read_text())
    assert run["settings"]["replay"] == str(SAMPLE)


def test_a_warm_start_trains_at_its_trunks_input_whatever_its_export(tmp_path: Path) -> None:
    """A dynamic input is an export's choice (0.4.3 is 0.4.2's weights exported with one): the
    ResNet weights fine-tune at a fixed input as they were trained, a pretrained trunk's at a
    dynamic one."""
    from model_export.checkpoint.weights import save_weights
    from model_export.model import build_model, model_config
    from model_export.training.loop import Trainer

    for trunk, dynamic in (("resnet", False), ("efficientnet_lite0", True)):
        config = model_config("gated", trunk, (240, 320))
        config.dynamic_input = True  # as exported
        path = tmp_path / f"{trunk}.weights.pt"
        save_weights(build_model(config).state_dict(), path, {}, config.to_dict())
        settings = train_settings(
            data=SAMPLE, out=tmp_path / trunk, command="test", profile="tiny", init_from=path,
            size=(360, 480), threads=1,
        )  # fmt: skip
        trainer = Trainer(settings)
        assert trainer.config.dynamic_input is dynamic
        assert (trainer.config.input_height, trainer.config.input_width) == (360, 480)
