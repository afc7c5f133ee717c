"""Fit the pick-risk model: boosted trees, out-of-fold isotonic calibration, a frame guard and an
operating point.

Detections of one image share a scene, so every split of the data is by image (GroupKFold):
the calibration is fitted on out-of-fold predictions, never on what the trees were fitted on.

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


def frame_guard(image_mc: np.ndarray, image_ids: np.ndarray, clean: np.ndarray) -> float:
    """The image mask MC below which only ``FRAME_FALSE_ALARM`` of the clean frames fall."""
    _, first = np.unique(image_ids[clean], return_index=True)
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
    iso = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(oof, y)
    oof_risk = iso.predict(oof)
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
        calibration_x=np.asarray(iso.X_thresholds_, np.float64),
        calibration_y=np.asarray(iso.y_thresholds_, np.float64),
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
