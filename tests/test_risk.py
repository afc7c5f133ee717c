"""The pick-risk model: sklearn's trees evaluated in numpy, calibration, operating point."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("sklearn")

from sklearn.ensemble import GradientBoostingClassifier

from model_export.risk.fit import (
    FRAME_FALSE_ALARM,
    TREES,
    centred_isotonic,
    export_trees,
    fit_risk,
    frame_guard,
    operating_point,
)
from model_export.risk.metrics import (
    auroc,
    bootstrap_auroc_gain,
    expected_calibration_error,
    flag_rates,
)
from service.perception.consistency import mc_scores
from service.perception.depth_evidence import DepthEvidence, depth_evidence
from service.perception.masks import encode_rle
from service.perception.risk import FEATURES, RiskModel, Tree, risk_features


def _synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features where bad detections have low MC on one modality; 8 detections per image."""
    rng = np.random.default_rng(seed)
    bad = rng.random(n) < 0.3
    x = rng.random((n, len(FEATURES)))
    x[:, FEATURES.index("mc_mask_depth")] = np.where(bad, 0.2, 0.8) + 0.25 * rng.standard_normal(n)
    x[:, FEATURES.index("score")] = np.where(bad, 0.6, 0.8) + 0.2 * rng.standard_normal(n)
    return x, bad, np.arange(n) // 8


def test_numpy_trees_equal_sklearn() -> None:
    x, bad, _ = _synthetic(600, 0)
    clf = GradientBoostingClassifier(random_state=0, **TREES).fit(x, bad.astype(int))
    init, trees = export_trees(clf)
    model = RiskModel(FEATURES, init, clf.learning_rate, trees, np.array([0.0, 1.0]),
                      np.array([0.0, 1.0]), 0.5, {})  # fmt: skip
    assert np.allclose(model.raw(x), clf.predict_proba(x)[:, 1], atol=1e-12)
    # One tree, and none (the prior alone), evaluate too.
    one = RiskModel(FEATURES, init, 1.0, trees[:1], np.array([0.0, 1.0]), np.array([0.0, 1.0]),
                    0.5, {})  # fmt: skip
    assert np.allclose(one.raw(x), 1 / (1 + np.exp(-(init + _leaf(trees[0], x)))))
    none = RiskModel(FEATURES, init, 1.0, (), np.array([0.0, 1.0]), np.array([0.0, 1.0]), 0.5, {})
    assert np.allclose(none.raw(x), 1 / (1 + np.exp(-init)))


def _leaf(tree: Tree, x: np.ndarray) -> np.ndarray:
    """One tree's value for each row, walked row by row (the reference for ``Forest``)."""
    out = np.empty(len(x))
    for i, row in enumerate(x):
        node = 0
        while tree.left[node] >= 0:
            go_left = row[tree.feature[node]] <= tree.threshold[node]
            node = tree.left[node] if go_left else tree.right[node]
        out[i] = tree.value[node]
    return out


def test_fit_calibrates_beats_a_single_feature_and_round_trips_json() -> None:
    x, bad, groups = _synthetic(1600, 1)
    model, oof = fit_risk(x, bad, groups, catch=0.9, seed=0, meta={"data": "synthetic"})
    # With the frame guard, the operating point flags >= 90% of bad detections on the
    # out-of-fold risks it was set on.
    guarded = x[:, FEATURES.index("image_mc_mask")] < model.image_mc_threshold
    assert flag_rates(bad, (oof >= model.threshold) | guarded)["bad_flagged"] >= 0.9
    test_x, test_bad, test_groups = _synthetic(1600, 2)
    risk = RiskModel.from_json(json.loads(json.dumps(model.to_json()))).risk(test_x)
    assert np.array_equal(risk, model.risk(test_x))
    assert risk.min() >= 0.0 and risk.max() <= 1.0
    score = test_x[:, FEATURES.index("score")]
    assert auroc(test_bad, risk) > auroc(test_bad, -score) + 0.05
    gain, lo, hi = bootstrap_auroc_gain(test_bad, risk, -score, test_groups, rounds=200)
    assert lo > 0 and lo <= gain <= hi
    assert expected_calibration_error(test_bad, risk) < 0.08


def test_centred_calibration_keeps_the_order_and_the_isotonic_rates() -> None:
    from sklearn.isotonic import IsotonicRegression

    rng = np.random.default_rng(4)
    raw = rng.random(4000)
    bad = rng.random(4000) < raw**2
    cx, cy = centred_isotonic(raw, bad)
    assert np.all(np.diff(cx) > 0) and np.all(np.diff(cy) > 0)
    risk = np.interp(raw, cx, cy)
    # Strictly increasing between the ends: no two detections tie unless their raw values do
    # (plain isotonic steps put hundreds at one value, where an operating point flags all).
    inside = (raw > cx[0]) & (raw < cx[-1])
    assert len(np.unique(risk[inside])) == inside.sum()
    steps = IsotonicRegression(y_min=0.0, y_max=1.0).fit(raw, bad).predict(raw)
    assert len(np.unique(steps)) < inside.sum() / 20
    # Each flat step becomes one point at its mean: the risks still average to the bad rate.
    assert risk.mean() == pytest.approx(bad.mean(), abs=0.01)
    assert expected_calibration_error(bad, risk) < 0.03


def test_operating_point_flags_the_asked_share_of_bad() -> None:
    risk = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95])
    bad = np.array([0, 0, 1, 0, 1, 1, 1, 1, 1, 1])
    t = operating_point(risk, bad, catch=0.75)
    assert flag_rates(bad, risk >= t)["bad_flagged"] >= 0.75
    # ...and no higher threshold would still do so.
    higher = risk[risk > t].min()
    assert flag_rates(bad, risk >= higher)["bad_flagged"] < 0.75


def test_operating_point_counts_what_the_frame_guard_already_flags() -> None:
    risk = np.linspace(0.05, 0.95, 10)
    bad = np.ones(10, bool)
    guarded = np.zeros(10, bool)
    guarded[:4] = True  # the four lowest-risk bad detections sit in guarded frames
    t = operating_point(risk, bad, catch=0.8, flagged=guarded)
    # 8 of 10 must be flagged, 4 already are: the threshold flags the top 4 of the other 6.
    assert ((risk >= t) | guarded).sum() == 8 and (risk >= t).sum() == 4
    assert operating_point(risk, bad, catch=0.8) == pytest.approx(risk[2])  # no guard: top 8
    # The guard alone meets the rule: the risk flags nothing.
    assert not (risk >= operating_point(risk, bad, 0.3, flagged=guarded)).any()


def test_frame_guard_stops_the_asked_share_of_clean_frames() -> None:
    rng = np.random.default_rng(0)
    frames = 400
    image_mc = rng.uniform(0.5, 0.9, frames)
    ids = np.repeat(np.arange(frames), 3)  # three detections per frame share its image MC
    clean = np.repeat(np.arange(frames) % 2 == 0, 3)
    guard = frame_guard(np.repeat(image_mc, 3), ids, clean)
    clean_frames = image_mc[::2]
    assert (clean_frames < guard).mean() == pytest.approx(FRAME_FALSE_ALARM, abs=0.01)


def test_fit_guards_faulted_frames_and_keeps_the_guard_in_json() -> None:
    x, bad, groups = _synthetic(1600, 3)
    faulted = groups % 4 == 0
    column = FEATURES.index("image_mc_mask")
    x[:, column] = np.where(faulted, 0.3, 0.75) + 0.05 * np.random.default_rng(3).random(len(x))
    bad = bad | faulted  # a silently faulty camera: its frames' detections are bad
    model, oof = fit_risk(x, bad, groups, catch=0.9, seed=0, meta={}, clean=~faulted)
    assert model.image_mc_threshold is not None and 0.3 < model.image_mc_threshold < 0.8
    assert (x[faulted, column] < model.image_mc_threshold).all()
    assert ((oof >= model.threshold) | (x[:, column] < model.image_mc_threshold))[bad].mean() >= 0.9
    loaded = RiskModel.from_json(json.loads(json.dumps(model.to_json())))
    assert loaded.image_mc_threshold == model.image_mc_threshold
    # A risk file from before the guard loads without one.
    legacy = model.to_json()
    del legacy["image_mc_threshold"]
    assert RiskModel.from_json(legacy).image_mc_threshold is None


def test_features_from_mc() -> None:
    boxes = np.array([[0, 0, 10, 10], [20, 20, 40, 30]], np.float64)
    masks = np.zeros((2, 50, 60), bool)
    masks[0, :10, :10] = True
    masks[1, 20:30, 20:40] = True
    mc = mc_scores(boxes, masks, {"rgb": (boxes, masks), "depth": (boxes[:1], masks[:1])})
    depth = DepthEvidence(*(np.array([0.1, 0.2]) * (k + 1) for k in range(4)))
    f = risk_features(
        scores=np.array([0.9, 0.7]),
        boxes=boxes,
        areas=masks.sum((1, 2)),
        mask_confidence=np.array([0.95, 0.6]),
        mask_uncertainty=np.array([0.1, 0.5]),
        rles=encode_rle(masks),
        mc=mc,
        depth=depth,
        width=60,
        height=50,
    )
    col = {name: f[:, i] for i, name in enumerate(FEATURES)}
    assert f.shape == (2, len(FEATURES))
    assert np.allclose(col["mc_mask_rgb"], 1.0) and np.allclose(col["mc_mask_depth"], [1, 0])
    assert np.allclose(col["mc_mask_disagreement"], [0, 1])
    assert np.allclose(col["touches_border"], [1, 0]) and np.allclose(col["compactness"], 1.0)
    assert np.allclose(col["objects_in_image"], 2)
    assert np.allclose(col["mask_confidence"], [0.95, 0.6])
    assert np.allclose(col["overlap_mask_iou"], 0) and np.allclose(col["overlap_box_iou"], 0)
    assert np.allclose(col["depth_invalid_share"], [0.1, 0.2])
    assert np.allclose(col["depth_inside_step"], [0.4, 0.8])


def test_overlap_features_see_a_duplicate_below_a_higher_score() -> None:
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 5], [30, 30, 40, 40]], np.float64)
    masks = np.zeros((3, 50, 60), bool)
    masks[0, :10, :10] = True
    masks[1, :5, :10] = True  # the top half of object 0
    masks[2, 30:40, 30:40] = True
    mc = mc_scores(boxes, masks, {"rgb": (boxes, masks), "depth": (boxes, masks)})
    f = risk_features(
        scores=np.array([0.9, 0.8, 0.7]),
        boxes=boxes,
        areas=masks.sum((1, 2)),
        mask_confidence=np.ones(3),
        mask_uncertainty=np.zeros(3),
        rles=encode_rle(masks),
        mc=mc,
        depth=DepthEvidence(*(np.zeros(3) for _ in range(4))),
        width=60,
        height=50,
    )
    col = {name: f[:, i] for i, name in enumerate(FEATURES)}
    assert np.allclose(col["overlap_mask_iou"], [0.5, 0.5, 0])
    assert np.allclose(col["overlap_mask_iou_higher"], [0, 0.5, 0])  # only the half is below
    assert np.allclose(col["overlap_box_iou"], [0.5, 0.5, 0])


def _tray_with_box() -> tuple[np.ndarray, np.ndarray]:
    """A 1.0 m tray floor with a 0.9 m box top at rows/cols 10-29; the box's mask."""
    depth = np.full((40, 40), 1.0, np.float32)
    depth[10:30, 10:30] = 0.9
    box = np.zeros((40, 40), bool)
    box[10:30, 10:30] = True
    return depth, box


def test_depth_evidence_tells_an_object_from_part_of_one_and_from_two() -> None:
    depth, box = _tray_with_box()
    part = np.zeros_like(box)
    part[14:26, 14:26] = True  # the middle of the box top: its outline follows no step
    spill = box.copy()
    spill[10:30, 30:38] = True  # the box and the floor beside it
    e = depth_evidence([(box, depth), (part, depth), (spill, depth)], 0.1, 5.0)
    assert e.outline_step[0] > 0.01 and e.inside_step[0] == 0.0
    assert e.outline_step[1] == 0.0
    assert e.spread[0] == 0.0 and e.spread[2] > 0.05  # two depths in one mask
    assert np.allclose(e.invalid_share, 0.0)


def test_depth_evidence_counts_holes_and_no_depth() -> None:
    depth, box = _tray_with_box()
    depth[10:20, 10:30] = np.nan  # half of the box top returned nothing
    depth[35:, :] = 0.0  # below the range: invalid too
    floor = np.zeros_like(box)
    floor[35:, :] = True
    empty = np.zeros((0, 0), bool)
    e = depth_evidence(
        [(box, depth), (floor, depth), (empty, np.zeros((0, 3), np.float32))], 0.1, 5.0
    )
    assert np.allclose(e.invalid_share, [0.5, 1.0, 1.0])
    assert np.isfinite(e.outline_step).all() and np.isfinite(e.inside_step).all()
    # A hole is not a depth step: the box's valid half has steps only where the floor is.
    assert e.inside_step[0] == 0.0
    assert (e.spread[1:] == 0).all() and (e.outline_step[1:] == 0).all()


def test_from_json_refuses_other_features() -> None:
    x, bad, groups = _synthetic(400, 3)
    data = fit_risk(x, bad, groups, catch=0.9, seed=0, meta={})[0].to_json()
    data["features"] = data["features"][::-1]
    with pytest.raises(ValueError, match="features"):
        RiskModel.from_json(data)


def test_mask_quality_of_box_frame_probabilities() -> None:
    from service.dataplane.postprocess import mask_quality

    sure = np.zeros((28, 28), np.float32)
    sure[4:20, 4:20] = 0.99
    vague = np.full((28, 28), 0.45, np.float32)
    empty = np.zeros((28, 28), np.float32)
    confidence, uncertainty = mask_quality(np.stack([sure, vague, empty]))
    assert np.allclose(confidence, [0.99, 0.0, 0.0])
    assert np.allclose(uncertainty, [0.0, 1.0, 1.0])
    # A pass without detections (an empty tote) has no masks at all.
    confidence, uncertainty = mask_quality(np.zeros((0, 28, 28), np.float32))
    assert confidence.shape == uncertainty.shape == (0,)
