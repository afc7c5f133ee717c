"""`mmrnet study`: reliability statistics, simulated sensor faults and the end-to-end report.

The end-to-end tests run on 3 tiny generated scenes and a model trained for a few steps, so the
numbers are meaningless; what is checked is that the study runs, reports missing variants as
"not trained", trains a missing one with the schedule of a comparison run (never the bundled
default's, which it never trains) and keeps the bundled default out of the method comparison.
"""

from __future__ import annotations

import json
from itertools import product
from pathlib import Path

import numpy as np
import pytest

from model_export.data.augment import SceneArrays
from model_export.evaluation.metrics import DetectionRecord
from model_export.study.faults import FAULTS, apply_fault, valid_depth
from model_export.study.result import StudyResult
from model_export.study.statistics import (
    auroc,
    choose_threshold,
    flag_stats,
    reliability_bins,
    risk_coverage,
)
from model_export.study.variants import VARIANTS
from service.contract import Condition
from service.perception.sensor_health import check_depth, check_rgb

REPO = Path(__file__).resolve().parent.parent


# -- statistics ------------------------------------------------------------------------------------
def _pairwise_auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    pos, neg = scores[positive], scores[~positive]
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in product(pos, neg))
    return wins / (len(pos) * len(neg))


def test_auroc_known_cases() -> None:
    positive = np.array([True, True, False, False, False])
    assert auroc(np.array([0.9, 0.8, 0.3, 0.2, 0.1]), positive) == 1.0
    assert auroc(np.array([0.1, 0.2, 0.7, 0.8, 0.9]), positive) == 0.0
    assert auroc(np.full(5, 0.4), positive) == 0.5
    assert auroc(np.array([0.5, 0.2, 0.5, 0.1, 0.3]), positive) == pytest.approx(
        _pairwise_auroc(np.array([0.5, 0.2, 0.5, 0.1, 0.3]), positive)
    )
    assert auroc(np.array([0.1, 0.2]), np.array([True, True])) is None


def test_auroc_matches_pairwise_definition_with_ties() -> None:
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 6, 60).astype(float)  # many ties
    positive = rng.random(60) < 0.3
    assert auroc(scores, positive) == pytest.approx(_pairwise_auroc(scores, positive))


def test_risk_coverage_is_monotone_and_ends_at_the_overall_error() -> None:
    rng = np.random.default_rng(1)
    trust = np.round(rng.random(200), 2)  # ties on purpose
    bad = rng.random(200) < 0.4
    curve = risk_coverage(trust, bad)
    cov = np.array(curve["coverage"])
    assert np.all(np.diff(cov) > 0) and cov[-1] == pytest.approx(1.0)
    assert np.all(np.diff(curve["threshold"]) < 0)  # lower thresholds keep more
    assert curve["risk"][-1] == pytest.approx(bad.mean())
    # each point: the bad share among detections with trust >= its threshold
    for c, r, t in zip(cov, curve["risk"], curve["threshold"], strict=True):
        kept = trust >= t
        assert c == pytest.approx(kept.mean()) and r == pytest.approx(bad[kept].mean())
    perfect = risk_coverage(np.array([0.9, 0.8, 0.2, 0.1]), np.array([0, 0, 1, 1], bool))
    assert perfect["risk"] == [0.0, 0.0, 1 / 3, 0.5]


def test_threshold_rule_picks_the_lowest_threshold_flagging_80_percent() -> None:
    mc = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.35, 0.9, 0.95])
    bad = np.array([1, 1, 1, 1, 1, 0, 0, 0], bool)
    # 4 of 5 bad (80%) must satisfy mc < t: the 4th lowest bad MC is 0.4 -> t = 0.41
    assert choose_threshold(mc, bad, target=0.8) == pytest.approx(0.41)
    assert choose_threshold(mc, bad, target=1.0) == pytest.approx(0.51)
    stats = flag_stats(mc, bad, 0.41)
    assert stats["bad_caught"] == pytest.approx(0.8)
    assert stats["good_lost"] == pytest.approx(1 / 3)  # 0.35 is flagged
    assert choose_threshold(mc, bad) == pytest.approx(0.51)  # the default catch: 90%, 5 of 5
    assert choose_threshold(mc, np.zeros(8, bool)) is None
    assert choose_threshold(np.ones(5), np.ones(5, bool)) is None  # MC 1.0 cannot be flagged


def _records(mc_mask: list[float], bad: list[bool]) -> list[DetectionRecord]:
    return [
        DetectionRecord(0, 0.9, m, m, m, m, m, m, 0.2 if b else 0.9, None)
        for m, b in zip(mc_mask, bad, strict=True)
    ]


def test_thresholds_are_chosen_on_the_shifted_validation_split() -> None:
    from model_export.study.evaluation import reliability_section

    bad = [True] * 10 + [False] * 10
    records = {
        "val": _records([0.1] * 10 + [0.9] * 10, bad),  # in-distribution: would give 0.11
        "val-novel": _records([0.5] * 10 + [0.9] * 10, bad),
        "test": _records([0.4] * 10 + [0.55] * 5 + [0.95] * 5, bad),
        "test-novel": _records([0.6] * 10 + [0.3] * 10, bad),
    }
    rel = reliability_section(records)
    assert rel.threshold.mc_mask == pytest.approx(0.51)  # val-novel's, at the 90% catch
    assert rel.chosen_on is not None and (rel.chosen_on.detections, rel.chosen_on.bad) == (20, 10)
    assert "val-novel" in rel.rule and "90%" in rel.rule
    assert rel.flags["test"]["mc_mask"]["bad_caught"] == 1.0
    assert rel.flags["test"]["mc_mask"]["good_lost"] == 0.0
    assert rel.flags["test-novel"]["mc_mask"]["bad_caught"] == 0.0  # 0.6 is not below 0.51
    assert rel.flags["test-novel"]["mc_mask"]["good_lost"] == 1.0


def test_reliability_bins_count_and_rate() -> None:
    signal = np.array([0.05, 0.15, 0.15, 0.95, 1.0])
    good = np.array([0, 1, 0, 1, 1], bool)
    bins = reliability_bins(signal, good)
    assert [b["count"] for b in bins] == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert bins[1]["good_rate"] == 0.5 and bins[9]["good_rate"] == 1.0
    assert bins[2]["good_rate"] is None


# -- faults ---------------------------------------------------------------------------------------
@pytest.fixture
def scene() -> SceneArrays:
    rng = np.random.default_rng(2)
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) % 256], -1).astype(np.uint8)
    rgb = np.clip(rgb.astype(int) + rng.integers(-10, 10, rgb.shape), 0, 255).astype(np.uint8)
    depth = (0.7 + 0.1 * np.sin(xx / 9.0) * np.cos(yy / 7.0)).astype(np.float32)
    depth[rng.random((h, w)) < 0.06] = np.nan  # the sensor's own holes
    masks = np.zeros((1, h, w), np.uint8)
    masks[0, 30:60, 40:90] = 1
    return SceneArrays(rgb=rgb, depth_m=depth, masks=masks, materials=("plain",))


def _fault(scene: SceneArrays, name: str, seed: int = 0) -> SceneArrays:
    return apply_fault(scene, name, np.random.default_rng(seed))


def test_clean_scene_passes_the_health_check(scene: SceneArrays) -> None:
    assert check_rgb(scene.rgb).ok and check_depth(scene.depth_m).ok
    assert _fault(scene, "none") is scene


def test_rgb_faults(scene: SceneArrays) -> None:
    black = _fault(scene, "rgb_black")
    assert black.rgb.dtype == np.uint8 and black.rgb.max() == 0
    assert check_rgb(black.rgb).reason == "rgb_black"
    sat = _fault(scene, "rgb_saturated")
    assert sat.rgb.dtype == np.uint8 and np.all(sat.rgb >= scene.rgb)
    assert (sat.rgb == 255).mean() > 0.5 and (scene.rgb == 255).mean() < 0.05
    blurred = _fault(scene, "rgb_blurred")

    # blur removes the pixel noise: neighbouring pixels differ far less
    def roughness(a: np.ndarray) -> float:
        return float(np.abs(np.diff(a.astype(float), axis=1)).mean())

    assert roughness(blurred.rgb) < 0.3 * roughness(scene.rgb)
    assert abs(float(blurred.rgb.mean()) - float(scene.rgb.mean())) < 3
    for f in (black, sat, blurred):  # RGB faults leave depth and ground truth alone
        np.testing.assert_array_equal(f.depth_m, scene.depth_m)
        np.testing.assert_array_equal(f.masks, scene.masks)


def test_depth_zeroed_is_flagged(scene: SceneArrays) -> None:
    zeroed = _fault(scene, "depth_zeroed")
    assert np.all(zeroed.depth_m == 0) and not valid_depth(zeroed.depth_m).any()
    health = check_depth(zeroed.depth_m)
    assert not health.ok and health.reason == "depth_empty"
    np.testing.assert_array_equal(zeroed.rgb, scene.rgb)


@pytest.mark.parametrize("percent", [30, 60, 90])
def test_depth_dropout_invalidates_that_share_of_valid_depth(
    scene: SceneArrays, percent: int
) -> None:
    before = valid_depth(scene.depth_m)
    out = _fault(scene, f"depth_dropout_{percent}")
    after = valid_depth(out.depth_m)
    assert not np.any(after & ~before)  # no pixel becomes valid
    lost = 1 - after[before].mean()
    assert lost == pytest.approx(percent / 100, abs=0.01)
    np.testing.assert_array_equal(out.depth_m[after], scene.depth_m[after])  # the rest untouched
    # dropout comes in blobs: a dropped pixel's right neighbour is dropped far more often
    # than chance
    dropped = before & ~after
    both = dropped[:, :-1] & before[:, 1:]
    assert (dropped[:, 1:][both]).mean() > percent / 100 + 0.5 * (1 - percent / 100)
    # the 90% case is what the health check is for: more than its 90% limit is invalid
    if percent == 90:
        assert check_depth(out.depth_m).reason == "depth_mostly_invalid"


def test_depth_noise_x3_adds_twice_root_two_sensor_sigma(scene: SceneArrays) -> None:
    from model_export.study.faults import SENSOR_NOISE_K

    out = _fault(scene, "depth_noise_x3")
    valid = valid_depth(scene.depth_m)
    np.testing.assert_array_equal(valid, valid_depth(out.depth_m))
    z = scene.depth_m[valid]
    residual = (out.depth_m[valid] - z) / (SENSOR_NOISE_K * z**2)
    # total sigma 3x the sensor's: the added part is sqrt(9 - 1) = 2.83 sensor sigmas
    assert residual.std() == pytest.approx(np.sqrt(8), rel=0.05)
    assert abs(residual.mean()) < 0.1


def test_unknown_fault_is_refused(scene: SceneArrays) -> None:
    with pytest.raises(KeyError):
        _fault(scene, "lens_flare")
    assert set(FAULTS) == {
        "rgb_black", "rgb_saturated", "rgb_blurred", "depth_zeroed", "depth_dropout_30",
        "depth_dropout_60", "depth_dropout_90", "depth_noise_x3",
    }  # fmt: skip


# -- end to end -----------------------------------------------------------------------------------
SIZE = "96x128"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    from service.cli import main

    root = tmp_path_factory.mktemp("study")
    scenes = root / "scenes"
    assert main(["sim", "--out", str(scenes), "--split", "test", "--scenes", "3", "--seed", "5",
                 "--size", SIZE, "--workers", "1"]) == 0  # fmt: skip
    data = root / "data"
    data.mkdir()
    for split in ("train", "val", "val-novel", "test", "test-novel"):
        (data / split).symlink_to(scenes, target_is_directory=True)
    run = root / "default"
    assert main(["train", "--data", str(scenes), "--out", str(run), "--profile", "tiny",
                 "--size", SIZE, "--seed", "0", "--threads", "1"]) == 0  # fmt: skip
    return {"root": root, "data": data, "default": run / "last.pt"}


def _study(tiny: dict[str, Path], out: Path, *extra: str) -> dict:
    from service.cli import main

    argv = ["study", "--data-root", str(tiny["data"]), "--out", str(out), "--limit", "3",
            "--fault-scenes", "2", "--gate-scenes", "1", "--threads", "1", *extra]  # fmt: skip
    rc = main(argv)
    assert (out / "report.md").is_file()
    study = json.loads((out / "study.json").read_text())
    chosen = (study.get("reliability") or {}).get("threshold", {}).get("mc_mask")
    # --require-service-default: the release stops unless the service serves the chosen value.
    matches = chosen == study["service_default_mc_mask"]
    assert rc == (3 if "--require-service-default" in extra and not matches else 0)
    return study


def _table(report: str, name: str) -> list[str]:
    """The lines of one report section, e.g. "Table A"."""
    return report.split(f"## {name}")[1].split("\n## ")[0].splitlines()


def _row(lines: list[str], label: str) -> str:
    return next(line for line in lines if line.startswith(f"| {label}"))


def test_study_reports_missing_variants_as_not_trained(tiny: dict[str, Path]) -> None:
    out = tiny["root"] / "out"
    study = _study(tiny, out, "--runs", str(tiny["root"] / "no-runs"),
                   "--checkpoint", f"default={tiny['default']}",
                   "--require-service-default")  # fmt: skip
    assert list(study["variants"]) == ["default"]
    default = study["variants"]["default"]
    assert set(default["splits"]) == {"train", "val", "val-novel", "test", "test-novel"}
    assert default["checkpoint"]["step"] == 6 and default["checkpoint"]["hardware"]
    assert set(study["faults"]) == {"none", *FAULTS}
    assert study["faults"]["rgb_black"]["on"]["health_failures"] == {"rgb:rgb_black": 2}
    assert study["faults"]["rgb_black"]["on"]["modes"] == {"depth_only": 2}
    assert study["faults"]["rgb_black"]["off"]["modes"] == {"fused": 2}
    assert study["faults"]["depth_zeroed"]["on"]["modes"] == {"rgb_only": 2}
    verdicts = {c["id"]: c["verdict"] for c in study["claims"]}
    # method claims need the same-schedule runs: the bundled default does not stand in
    assert {verdicts[k] for k in ("A1", "B3", "B4", "B5", "B6")} == {"not measurable"}
    report = (out / "report.md").read_text()
    table_a, table_b = _table(report, "Table A"), _table(report, "Table B")
    for label in ("RGB only", "depth only", "concat fusion", "gated (MSG) fusion",
                  "gated + dynamic ensemble"):  # fmt: skip
        assert _row(table_a, label).count("not trained") == 4, label
    for label in ("concat fusion", "gated (MSG) fusion", "gated + dynamic ensemble"):
        assert _row(table_b, label).count("not trained") == 8, label
    for table in (table_a, table_b):  # the bundled model: an extra row, labelled with its steps
        row = _row(table, "default (bundled, 6 steps)")
        assert "not trained" not in row and "n/a" not in row.split("|")[2]
    for figure in ("gates.png", "faults.png", "table_a.png", *study["figures"]):
        assert (out / figure).stat().st_size > 0


def test_study_trains_a_missing_variant_with_the_reference_schedule(
    tiny: dict[str, Path],
) -> None:
    from model_export.checkpoint.meta import read_meta

    runs = tiny["root"] / "runs"
    # the tiny run stands in for a finished same-schedule run; the bundled default is missing
    study = _study(tiny, tiny["root"] / "out-train", "--runs", str(runs), "--train",
                   "--checkpoint", f"gated={tiny['default']}",
                   "--variants", "rgb", "gated", "default", "--fault-scenes", "0")  # fmt: skip
    assert (runs / "rgb" / "last.pt").is_file() and not (runs / "default").exists()
    meta, ref = read_meta(runs / "rgb" / "last.pt"), read_meta(tiny["default"])
    assert meta["config"]["variant"] == "rgb"
    for key in ("steps", "size", "seed", "batch_size", "lr", "profile"):
        assert meta["settings"][key] == ref["settings"][key], key
    assert list(study["trained_now"]) == ["rgb"]
    assert study["trained_now"]["rgb"][:1] == ["train"]
    assert set(study["variants"]) == {"rgb", "gated"}
    assert set(study["variants"]["rgb"]["splits"]) == {"test", "test-novel"}
    assert "faults" not in study
    report = (tiny["root"] / "out-train" / "report.md").read_text()
    runs_row = _row(_table(report, "Runs"), "default")
    assert "no checkpoint" in runs_row and "models/mmrnet_default.json" in runs_row
    assert "no checkpoint" in _row(_table(report, "Table A"), "default (bundled)")


def test_train_skips_default_and_takes_the_schedule_of_a_comparison_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import argparse
    import os

    pytest.importorskip("torch")
    from model_export.study import cli
    from model_export.study import runs as study_runs
    from model_export.study.options import StudyOptions

    runs = tmp_path / "runs"
    settings = {  # the bundled default's long schedule and a same-schedule run's short one
        "default": {"steps": 6000, "profile": "cpu", "size": (240, 320), "seed": 0},
        "gated_nodel": {"steps": 1000, "profile": "cpu", "size": (240, 320), "seed": 0},
    }
    metas = {k: {"step": 10, "elapsed_s": 1.0, "settings": v} for k, v in settings.items()}
    for key in metas:  # unfinished and not written recently: --train would resume them
        path = runs / key / "last.pt"
        path.parent.mkdir(parents=True)
        path.touch()
        old = path.stat().st_mtime - 2 * study_runs.BUSY_RUN_S
        os.utime(path, (old, old))
    monkeypatch.setattr(study_runs, "read_meta", lambda path: metas[path.parent.name])
    calls: list[object] = []

    class Trainer:  # records what would be trained
        def __init__(self, settings: object) -> None:
            self.settings = settings

        def fit(self) -> None:
            calls.append(self.settings)

    monkeypatch.setattr(study_runs, "Trainer", Trainer)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)

    def train(*present: str) -> dict[str, list[str]]:
        args = parser.parse_args(["--runs", str(runs), "--data-root", str(tmp_path / "data")])
        checkpoints = {k: runs / k / "last.pt" if k in present else None for k in VARIANTS}
        return study_runs.train_missing(StudyOptions.from_args(args), checkpoints)

    commands = train("default", "gated_nodel")
    assert "gated" in VARIANTS and set(commands) == set(VARIANTS) - {"default"}
    for key, argv in commands.items():
        assert argv[argv.index("--steps") + 1] == "1000", key  # gated_nodel's, not default's
        assert argv[-len(VARIANTS[key].train_args) :] == list(VARIANTS[key].train_args)
    assert commands["gated"][-2:] == ["--variant", "gated"]
    calls.clear()
    commands = train("default")  # no comparison run: the --train-* options and defaults
    assert set(commands) == set(VARIANTS) - {"default"} and len(calls) == len(commands)
    assert all("--steps" not in argv for argv in commands.values())


# -- claims and exact passes ----------------------------------------------------------------------
def _variant(ap: dict[str, float], mc_mask: float, step: int = 1000) -> dict:
    split = {
        "num_scenes": 10,
        "ap": {c: {"box_ap": v, "mask_ap": v} for c, v in ap.items()},
        "mc": {"image_box": mc_mask, "image_mask": mc_mask, "mask": mc_mask, "by_material": {}},
    }
    checkpoint = {"path": "last.pt", "step": step, "steps": step, "elapsed_s": 60.0,
                  "hardware": "CPU", "command": "mmrnet train", "complete": True}  # fmt: skip
    return {"splits": {"test": split}, "checkpoint": checkpoint, "warnings": []}


def _method_study() -> dict:
    """gated_nodel and gated on one schedule; the bundled default contradicts every B claim."""
    return {
        "variants": {
            "gated_nodel": _variant({"fused": 50.0, "depth_only": 1.0, "rgb_only": 40.0}, 0.4),
            "gated": _variant({"fused": 49.0, "depth_only": 40.0, "rgb_only": 30.0}, 0.8),
            "default": _variant({"fused": 10.0, "depth_only": 0.0, "rgb_only": 10.0}, 0.1, 6000),
        }
    }


def _claims(study: dict) -> list:
    from model_export.study.claims import claims

    return claims(StudyResult.from_json(study))


def test_claims_are_generated_from_the_numbers() -> None:
    study = _method_study()
    verdicts = {c.id: c for c in _claims(study)}
    assert verdicts["B1"].verdict == "matches" and "(2%)" in verdicts["B1"].ours
    assert verdicts["B3"].verdict == "matches" and "(82%)" in verdicts["B3"].ours
    assert verdicts["B4"].verdict == "differs"  # depth off keeps 61% < 80%
    assert verdicts["B5"].verdict == "matches" and verdicts["B6"].verdict == "matches"
    assert verdicts["B5"].ours == "mask MC 80.0 vs 40.0"  # gated vs gated_nodel
    assert verdicts["B2"].verdict == "not measurable"  # concat not trained
    study["variants"]["gated_nodel"]["splits"]["test"]["ap"]["depth_only"]["mask_ap"] = 45.0
    assert {c.id: c.verdict for c in _claims(study)}["B1"] == "differs"
    del study["variants"]["gated"]  # the bundled default never stands in for the method
    verdicts = {c.id: c.verdict for c in _claims(study)}
    assert {verdicts[k] for k in ("B3", "B4", "B5", "B6")} == {"not measurable"}


def test_tables_compare_gated_and_show_default_as_an_extra_row() -> None:
    from model_export.study.claims import claims
    from model_export.study.report import render_report

    study = _method_study()
    study.update(generated="now", command="mmrnet study", hardware="CPU", wall_s=1.0,
                 score_threshold=0.5, service_default_mc_mask=0.7, requested=list(VARIANTS),
                 scenes={"test": 10})  # fmt: skip
    result = StudyResult.from_json(study)
    result.claims = claims(result)
    report = render_report(result)
    table_a, table_b = _table(report, "Table A"), _table(report, "Table B")
    rows = [line.split(" | ")[0] for line in table_a if line.startswith("| ")][1:]  # no header
    comparison = ("rgb", "depth", "concat", "gated_nodel", "gated")
    assert rows == [f"| {VARIANTS[k].label}" for k in comparison] + [
        "| default (bundled, 6000 steps)"
    ]
    assert _row(table_a, "gated + dynamic ensemble").split(" | ")[1:3] == ["49.0", "49.0"]
    assert _row(table_b, "gated + dynamic ensemble").split(" | ")[1:5] == ["49.0", "80.0"] * 2
    # the paper's MSG Fusion + dynamic ensemble values belong to gated; default has none
    paper = [i for i, line in enumerate(table_b) if "paper: MSG Fusion + dynamic" in line]
    assert len(paper) == 1 and table_b[paper[0] - 1].startswith("| gated + dynamic ensemble")
    assert "80.2" in table_b[paper[0]]
    default = _row(table_b, "default (bundled, 6000 steps)")
    assert default.split(" | ")[1:3] == ["10.0", "10.0"]
    note = "*default (bundled, 6000 steps)*: the bundled service model on its own schedule"
    assert note in "\n".join(table_b) and "share one schedule (step 1000)" in "\n".join(table_b)


def test_concat_passes_are_truly_unimodal() -> None:
    torch = pytest.importorskip("torch")
    from model_export.evaluation.predict import TorchPredictor
    from model_export.model import ModelConfig, build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig(variant="concat", input_height=64, input_width=96)).eval()
    model.config.score_threshold = 0.0
    rng = np.random.default_rng(0)
    rgb = rng.standard_normal((3, 64, 96)).astype(np.float32)
    depth = rng.random((1, 64, 96)).astype(np.float32)
    both = TorchPredictor(model)(rgb, depth, np.array([1, 1], np.float32))
    fused_only = TorchPredictor(model, conditions=(Condition.FUSED,))
    for name, presence in ((Condition.DEPTH_ONLY, [0, 1]), (Condition.RGB_ONLY, [1, 0])):
        direct = fused_only(rgb, depth, np.array(presence, np.float32)).passes[Condition.FUSED]
        np.testing.assert_allclose(both.passes[name].scores, direct.scores, rtol=1e-5)


def test_the_collapse_is_read_with_our_stronger_modality_off() -> None:
    from model_export.study.report import retention

    def retention_text(study: dict) -> str:
        """The retention paragraph: a line per Table B row, then the stronger-modality one."""
        return "\n".join(retention(StudyResult.from_json(study)))

    study = _method_study()
    assert "stronger" not in retention_text(study)  # no single-modality baselines yet
    study["variants"]["rgb"] = _variant({"fused": 20.0, "depth_only": 0.0, "rgb_only": 20.0}, 0.5)
    study["variants"]["depth"] = _variant({"fused": 30.0, "depth_only": 30.0, "rgb_only": 0.0}, 0.5)
    study["variants"]["concat"] = _variant(
        {"fused": 40.0, "depth_only": 35.0, "rgb_only": 8.0}, 0.5
    )
    text = retention_text(study)
    assert "depth is the stronger single modality" in text and "depth-only 30.0" in text
    # depth off: concat keeps 8/40, gated_nodel 40/50, gated 30/49
    assert "keep 20% (concat) and 80% (gated)" in text and "against 61% with dynamic" in text
    study["variants"]["rgb"]["splits"]["test"]["ap"]["fused"]["mask_ap"] = 35.0
    text = retention_text(study)
    assert "RGB is the stronger" in text and "keep 88% (concat) and 2% (gated)" in text


# -- the committed study ----------------------------------------------------------------------
# The condition words of the report before and after the one vocabulary (service.contract):
# the only text a re-render of the committed study.json may change.
CONDITION_WORDS = sorted(
    {*(c.label for c in Condition), *(c.value for c in Condition), "both", "rgb_off",
     "depth_off", "RGB off", "depth off", "RGB-off", "depth-off", "RGB-only", "depth-only"},
    key=len,
    reverse=True,
)  # fmt: skip
NUMBER = r"-?\d+(?:\.\d+)?"


def _without_condition_words(line: str) -> str:
    for word in CONDITION_WORDS:
        line = line.replace(word, "")
    return " ".join(line.split())


def test_the_committed_study_json_renders_the_committed_report() -> None:
    import re

    from model_export.study.claims import claims
    from model_export.study.report import render_report

    saved = json.loads((REPO / "docs" / "study" / "study.json").read_text())
    study = StudyResult.from_json(saved)  # the file still has the old condition keys
    assert claims(study) == study.claims  # the same verdicts from the same numbers
    rendered = render_report(study).splitlines()
    committed = (REPO / "docs" / "study" / "report.md").read_text().splitlines()
    assert len(rendered) == len(committed)
    for new, old in zip(rendered, committed, strict=True):
        assert re.findall(NUMBER, new) == re.findall(NUMBER, old), old
        assert _without_condition_words(new) == _without_condition_words(old), old
    # and the result survives its own JSON round trip
    assert StudyResult.from_json(json.loads(json.dumps(study.to_json()))) == study
