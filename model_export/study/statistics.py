"""Reliability statistics (numpy only): AUROC, risk-coverage, reliability bins, thresholds.

Signals are scored by how well they find *bad* fused detections (best mask IoU with ground
truth below ``GOOD_IOU``): ``mc_mask``, ``mc_box`` (1 - MC) and ``confidence`` (1 - score).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from model_export.evaluation.metrics import CATCH, DetectionRecord
from model_export.study.result import Bin, Curve, FlagStats, SplitReliability

THRESHOLD_STEP = 0.01


def average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``values``, ties sharing their average rank."""
    values = np.asarray(values, dtype=np.float64)
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + 1 + ends) / 2.0)[inverse]


def auroc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for finding ``positive`` (Mann-Whitney U).

    Ties count one half. None when either class is empty.
    """
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = average_ranks(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def bootstrap_auroc_diff(
    a: np.ndarray, b: np.ndarray, positive: np.ndarray, n: int = 500, seed: int = 0
) -> tuple[float, float] | None:
    """95% bootstrap interval of auroc(a) - auroc(b) over resampled detections."""
    rng = np.random.default_rng(seed)
    positive = np.asarray(positive, dtype=bool)
    diffs = []
    for _ in range(n):
        idx = rng.integers(0, len(positive), len(positive))
        ra, rb = auroc(a[idx], positive[idx]), auroc(b[idx], positive[idx])
        if ra is not None and rb is not None:
            diffs.append(ra - rb)
    if len(diffs) < n // 2:
        return None
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return float(lo), float(hi)


def risk_coverage(trust: np.ndarray, bad: np.ndarray) -> Curve:
    """Keep detections with ``trust >= t`` for every distinct t (most trusted first).

    Returns ascending ``coverage`` (kept fraction), ``risk`` (bad share of the kept ones) and
    the ``threshold`` giving each point.
    """
    trust = np.asarray(trust, dtype=np.float64)
    bad = np.asarray(bad, dtype=bool)
    if len(trust) == 0:
        return {"coverage": [], "risk": [], "threshold": []}
    order = np.argsort(-trust, kind="stable")
    s, b = trust[order], bad[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]
    kept = last + 1
    return {
        "coverage": (kept / len(s)).tolist(),
        "risk": (np.cumsum(b)[last] / kept).tolist(),
        "threshold": s[last].tolist(),
    }


def area_under_risk_coverage(curve: Curve) -> float | None:
    """Step integral of risk over coverage (lower is better)."""
    if not curve["coverage"]:
        return None
    cov = np.r_[0.0, curve["coverage"]]
    return float(np.sum(np.diff(cov) * np.asarray(curve["risk"])))


def reliability_bins(signal: np.ndarray, good: np.ndarray, bins: int = 10) -> list[Bin]:
    """Per bin of ``signal`` in [0, 1]: count, mean signal and observed share of good ones."""
    signal = np.clip(np.asarray(signal, dtype=np.float64), 0.0, 1.0)
    good = np.asarray(good, dtype=bool)
    index = np.minimum((signal * bins).astype(int), bins - 1)
    out = []
    for i in range(bins):
        sel = index == i
        out.append(
            {
                "lo": i / bins,
                "hi": (i + 1) / bins,
                "count": int(sel.sum()),
                "mean_signal": float(signal[sel].mean()) if sel.any() else None,
                "good_rate": float(good[sel].mean()) if sel.any() else None,
            }
        )
    return out


def choose_threshold(
    values: Sequence[float] | np.ndarray,
    bad: np.ndarray,
    target: float = CATCH,
    step: float = THRESHOLD_STEP,
) -> float | None:
    """The lowest threshold t on a ``step`` grid in [0, 1] for which ``values < t`` flags at
    least ``target`` of the bad detections (the service flags MC below its threshold).

    None when there is no bad detection or no t <= 1 reaches the target.
    """
    values = np.asarray(values, dtype=np.float64)
    bad_values = values[np.asarray(bad, dtype=bool)]
    if len(bad_values) == 0:
        return None
    for t in np.round(np.arange(0.0, 1.0 + step / 2, step), 6):
        if float((bad_values < t).mean()) >= target - 1e-12:
            return float(t)
    return None


def flag_stats(values: np.ndarray, bad: np.ndarray, threshold: float | None) -> FlagStats:
    """Share of bad detections caught and of good ones lost when flagging ``values < t``."""
    values = np.asarray(values, dtype=np.float64)
    bad = np.asarray(bad, dtype=bool)
    if threshold is None:
        return {"threshold": None, "bad_caught": None, "good_lost": None, "flagged": None}
    flagged = values < threshold
    return {
        "threshold": threshold,
        "bad": int(bad.sum()),
        "good": int((~bad).sum()),
        "bad_caught": float(flagged[bad].mean()) if bad.any() else None,
        "good_lost": float(flagged[~bad].mean()) if (~bad).any() else None,
        "flagged": float(flagged.mean()) if len(flagged) else None,
    }


def _thin(curve: Curve, points: int = 300) -> Curve:
    n = len(curve["coverage"])
    if n <= points:
        return curve
    idx = np.unique(np.linspace(0, n - 1, points).round().astype(int))
    return {k: [v[i] for i in idx] for k, v in curve.items()}


def reliability(records: list[DetectionRecord]) -> SplitReliability:
    """AUROC, risk-coverage and reliability bins of MC and confidence on fused detections."""
    mc = np.array([r.mc_mask for r in records], np.float64)
    mc_box = np.array([r.mc_box for r in records], np.float64)
    conf = np.array([r.score for r in records], np.float64)
    bad = np.array([r.bad for r in records], bool)
    curves = {"mc_mask": risk_coverage(mc, bad), "confidence": risk_coverage(conf, bad)}
    return SplitReliability(
        detections=len(records),
        bad=int(bad.sum()),
        auroc={
            "mc_mask": auroc(1 - mc, bad),
            "mc_box": auroc(1 - mc_box, bad),
            "confidence": auroc(1 - conf, bad),
        },
        auroc_diff_ci=bootstrap_auroc_diff(1 - mc, 1 - conf, bad) if len(bad) > 1 else None,
        risk_coverage={k: _thin(c) for k, c in curves.items()},
        aurc={k: area_under_risk_coverage(c) for k, c in curves.items()},
        bins={"mc_mask": reliability_bins(mc, ~bad), "confidence": reliability_bins(conf, ~bad)},
    )
