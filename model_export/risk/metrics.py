"""How well a per-detection score finds bad detections: AUROC with an image bootstrap,
calibration error, reliability bins, and what an operating point flags."""

from __future__ import annotations

import numpy as np
from sklearn.metrics import roc_auc_score


def auroc(bad: np.ndarray, risk: np.ndarray) -> float:
    """Area under the ROC curve of ``risk`` for finding bad detections (0.5 = chance)."""
    return float(roc_auc_score(bad.astype(int), risk))


def bootstrap_auroc_gain(
    bad: np.ndarray,
    risk: np.ndarray,
    baseline: np.ndarray,
    groups: np.ndarray,
    rounds: int = 1000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """AUROC(risk) - AUROC(baseline) and its 95% interval, resampling whole images."""
    rng = np.random.default_rng(seed)
    images = np.unique(groups)
    rows = {g: np.flatnonzero(groups == g) for g in images}
    gains = []
    for _ in range(rounds):
        pick = np.concatenate([rows[g] for g in rng.choice(images, len(images))])
        if bad[pick].min() == bad[pick].max():
            continue  # a resample with one class has no AUROC
        gains.append(auroc(bad[pick], risk[pick]) - auroc(bad[pick], baseline[pick]))
    lo, hi = np.percentile(gains, [2.5, 97.5])
    return auroc(bad, risk) - auroc(bad, baseline), float(lo), float(hi)


def reliability(bad: np.ndarray, risk: np.ndarray, bins: int = 10) -> dict[str, list[float]]:
    """Mean predicted risk, observed bad rate and count per equal-width risk bin."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    index = np.clip(np.digitize(risk, edges[1:-1]), 0, bins - 1)
    out: dict[str, list[float]] = {"predicted": [], "observed": [], "count": []}
    for b in range(bins):
        sel = index == b
        if sel.any():
            out["predicted"].append(float(risk[sel].mean()))
            out["observed"].append(float(bad[sel].mean()))
            out["count"].append(float(sel.sum()))
    return out


def expected_calibration_error(bad: np.ndarray, risk: np.ndarray, bins: int = 10) -> float:
    """Count-weighted mean |predicted - observed| over the reliability bins."""
    r = reliability(bad, risk, bins)
    counts = np.asarray(r["count"])
    gaps = np.abs(np.asarray(r["predicted"]) - np.asarray(r["observed"]))
    return float((gaps * counts).sum() / counts.sum())


def flag_rates(bad: np.ndarray, flagged: np.ndarray) -> dict[str, float]:
    """Share of bad detections flagged unsafe and of good ones flagged (the cost)."""
    bad = bad.astype(bool)
    return {
        "bad_flagged": float(flagged[bad].mean()) if bad.any() else float("nan"),
        "good_flagged": float(flagged[~bad].mean()) if (~bad).any() else float("nan"),
    }
