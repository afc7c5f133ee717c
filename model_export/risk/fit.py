"""Fit the pick-risk model: boosted trees, out-of-fold isotonic calibration, an operating point.

Detections of one image share a scene, so every split of the data is by image (GroupKFold):
the calibration is fitted on out-of-fold predictions, never on what the trees were fitted on.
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


def _trees(x: np.ndarray, y: np.ndarray, seed: int) -> GradientBoostingClassifier:
    return GradientBoostingClassifier(random_state=seed, **TREES).fit(x, y)


def out_of_fold(x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int) -> np.ndarray:
    """P(bad) of every row from trees that never saw its image."""
    oof = np.zeros(len(y))
    folds = min(FOLDS, len(np.unique(groups)))
    for fit_rows, held_rows in GroupKFold(n_splits=folds).split(x, y, groups):
        oof[held_rows] = _trees(x[fit_rows], y[fit_rows], seed).predict_proba(x[held_rows])[:, 1]
    return oof


def operating_point(risk: np.ndarray, bad: np.ndarray, catch: float) -> float:
    """The highest risk threshold that still flags at least ``catch`` of the bad detections.

    The rule: flag at least ``catch`` of bad detections, then as few good ones as possible
    (flagging is ``risk >= threshold``, so a higher threshold flags fewer).
    """
    bad_risk = np.sort(risk[bad.astype(bool)])
    if not len(bad_risk):
        raise ValueError("no bad detections to choose an operating point on")
    # Flag the top `catch` fraction of bad risks: the threshold is the bad risk at 1 - catch.
    k = int(np.floor((1.0 - catch) * len(bad_risk)))
    return float(bad_risk[k])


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
) -> tuple[RiskModel, np.ndarray]:
    """(the risk model fitted on all rows, its out-of-fold calibrated risk per row).

    The calibration and the operating point come from out-of-fold predictions, so both are
    what the model does on images it was not fitted on.
    """
    if x.shape[1] != len(FEATURES):
        raise ValueError(f"expected {len(FEATURES)} features, got {x.shape[1]}")
    y = bad.astype(int)
    oof = out_of_fold(x, y, groups, seed)
    iso = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(oof, y)
    oof_risk = iso.predict(oof)
    threshold = operating_point(oof_risk, y, catch)
    init, trees = export_trees(_trees(x, y, seed))
    model = RiskModel(
        features=FEATURES,
        init=init,
        learning_rate=TREES["learning_rate"],
        trees=trees,
        calibration_x=np.asarray(iso.X_thresholds_, np.float64),
        calibration_y=np.asarray(iso.y_thresholds_, np.float64),
        threshold=threshold,
        meta={**meta, "catch": catch, "trees": TREES, "folds": FOLDS, "seed": seed},
    )
    return model, oof_risk
