"""Fit the pick-risk model: boosted trees, out-of-fold isotonic calibration, a frame guard and an
operating point.

Detections of one image share a scene, so every split of the data is by image (GroupKFold):
the calibration is fitted on out-of-fold predictions, never on what the trees were fitted on.
The calibration is centred (each flat step of the isotonic fit collapsed to one point, straight
lines between them), so it keeps the trees' order: plain isotonic steps tie hundreds of
detections at one risk, and an operating point inside a tie flags all of them (on model 0.4.2's
test-novel, 29% of good detections flagged at 85% of bad, against 25% for the trees' own order).

Tried on model 0.4.2 and not kept (fitted on val-novel, AUROC on test-novel; these trees 0.884,
confidence 0.862): eleven more features (the unimodal passes' best overlapping scores below the
request threshold, rival fused detections, mask fragments) 0.884; HistGradientBoosting (600
iterations) 0.887, with those features 0.889, with mask IoU as a regression target 0.877, fitted
on clean frames only 0.883; a bag of seeds 0.884; twice the fit data (3,000 val-novel scenes)
0.885, with 300 trees of depth 4 0.887 (a quarter of it gave 0.876, half 0.880: the curve has
flattened); RGB edge and contrast along the mask, single-feature AUROC 0.43-0.54.

The frame guard catches what one object's risk cannot: a camera silently wrong over the whole
frame (measured on model 0.4.2 with depth 12 px off RGB, the risk alone still passed 19% of bad
detections). Its threshold is the image mask MC that only ``FRAME_FALSE_ALARM`` of the clean fit
frames fall below; the operating point then flags what the guard leaves, up to the rule.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from sklearn.ensemble import GradientBoostingClassifier
from sklearn.isotonic import IsotonicRegression
from sklearn.model_selection import GroupKFold

from service.perception.risk import FEATURES, RiskModel, Tree

# Shallow trees and a slow rate: a few thousand detections, features that are noisy near 0.5.
TREES = dict(n_estimators=150, max_depth=3, learning_rate=0.05, subsample=0.8, min_samples_leaf=20)
FOLDS = 5
# Share of clean frames the frame guard may stop: on val-novel of model 0.4.2 (400 scenes, half
# faulted), 5% caught 43% of the frames with depth 12 px off RGB and all with flying pixels.
FRAME_FALSE_ALARM = 0.05


def _trees(x: np.ndarray, y: np.ndarray, seed: int) -> GradientBoostingClassifier:
    return GradientBoostingClassifier(random_state=seed, **TREES).fit(x, y)


def out_of_fold(x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int) -> np.ndarray:
    """P(bad) of every row from trees that never saw its image."""
    oof = np.zeros(len(y))
    folds = min(FOLDS, len(np.unique(groups)))
    for fit_rows, held_rows in GroupKFold(n_splits=folds).split(x, y, groups):
        oof[held_rows] = _trees(x[fit_rows], y[fit_rows], seed).predict_proba(x[held_rows])[:, 1]
    return oof


def operating_point(
    risk: np.ndarray, bad: np.ndarray, catch: float, flagged: np.ndarray | None = None
) -> float:
    """The highest risk threshold that still flags at least ``catch`` of the bad detections.

    The rule: flag at least ``catch`` of bad detections, then as few good ones as possible
    (flagging is ``risk >= threshold``, so a higher threshold flags fewer). ``flagged``: rows
    already flagged otherwise (the frame guard), which count towards ``catch``.
    """
    bad = bad.astype(bool)
    if not bad.any():
        raise ValueError("no bad detections to choose an operating point on")
    already = np.zeros(len(bad), bool) if flagged is None else flagged.astype(bool)
    left = np.sort(risk[bad & ~already])
    # Bad detections the threshold itself must flag: the top `need` of those the guard left.
    need = int(np.ceil(catch * bad.sum() - 1e-9)) - int((bad & already).sum())
    if need <= 0 or not len(left):
        return float(np.nextafter(1.0, 2.0))  # the guard alone meets the rule: no risk flags
    return float(left[len(left) - min(need, len(left))])


def centred_isotonic(raw: np.ndarray, bad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of a strictly increasing calibration of ``raw`` to P(bad): the isotonic fit with
    each of its flat steps replaced by one point at the mean ``raw`` of the step (centred
    isotonic regression, Oron and Flournoy 2017); ``np.interp`` joins them and holds the ends."""
    order = np.argsort(raw, kind="stable")
    x = np.asarray(raw, np.float64)[order]
    fitted = IsotonicRegression(y_min=0.0, y_max=1.0).fit_transform(x, bad[order].astype(float))
    starts = np.flatnonzero(np.r_[True, np.diff(fitted) > 0])
    sums = np.add.reduceat(x, starts)
    counts = np.diff(np.r_[starts, len(x)])
    return sums / counts, fitted[starts]


def one_row_per_frame(image_ids: np.ndarray) -> np.ndarray:
    """The index of each frame's first detection: frame-level values (image MC) are repeated on
    every detection of the frame, and each frame counts once."""
    return np.unique(image_ids, return_index=True)[1]


def frame_guard(image_mc: np.ndarray, image_ids: np.ndarray, clean: np.ndarray) -> float:
    """The image mask MC below which only ``FRAME_FALSE_ALARM`` of the clean frames fall."""
    first = one_row_per_frame(image_ids[clean])
    if not len(first):
        raise ValueError("no clean frames to choose the frame guard on")
    return float(np.quantile(image_mc[clean][first], FRAME_FALSE_ALARM))


def export_trees(model: GradientBoostingClassifier) -> tuple[float, tuple[Tree, ...]]:
    """(initial log-odds, trees) of a fitted binary GradientBoostingClassifier."""
    prior = float(np.clip(model.init_.class_prior_[1], 1e-6, 1 - 1e-6))
    trees = tuple(
        Tree(
            feature=t.tree_.feature.astype(np.int64),
            threshold=t.tree_.threshold.astype(np.float64),
            left=t.tree_.children_left.astype(np.int64),
            right=t.tree_.children_right.astype(np.int64),
            value=t.tree_.value[:, 0, 0].astype(np.float64),
        )
        for t in model.estimators_[:, 0]
    )
    return float(np.log(prior / (1 - prior))), trees


def fit_risk(
    x: np.ndarray,
    bad: np.ndarray,
    groups: np.ndarray,
    catch: float,
    seed: int,
    meta: Mapping[str, Any],
    clean: np.ndarray | None = None,
) -> tuple[RiskModel, np.ndarray]:
    """(the risk model fitted on all rows, its out-of-fold calibrated risk per row).

    The calibration and the operating point come from out-of-fold predictions, so both are
    what the model does on images it was not fitted on. ``clean``: rows from frames sent
    without a fault (default: all), on which the frame guard is chosen.
    """
    if x.shape[1] != len(FEATURES):
        raise ValueError(f"expected {len(FEATURES)} features, got {x.shape[1]}")
    y = bad.astype(int)
    oof = out_of_fold(x, y, groups, seed)
    calibration_x, calibration_y = centred_isotonic(oof, y)
    oof_risk = np.interp(oof, calibration_x, calibration_y)
    image_mc = x[:, FEATURES.index("image_mc_mask")]
    clean = np.ones(len(y), bool) if clean is None else clean.astype(bool)
    guard = frame_guard(image_mc, groups, clean)
    threshold = operating_point(oof_risk, y, catch, flagged=image_mc < guard)
    init, trees = export_trees(_trees(x, y, seed))
    model = RiskModel(
        features=FEATURES,
        init=init,
        learning_rate=TREES["learning_rate"],
        trees=trees,
        calibration_x=calibration_x,
        calibration_y=calibration_y,
        threshold=threshold,
        meta={
            **meta,
            "catch": catch,
            "frame_false_alarm": FRAME_FALSE_ALARM,
            "trees": TREES,
            "folds": FOLDS,
            "seed": seed,
        },
        image_mc_threshold=guard,
    )
    return model, oof_risk
