"""Pick safety: why an object is not safe to pick.

With both modalities, one of two policies: ``risk`` (the default) compares the object's
calibrated pick risk with the model's operating point, behind a frame guard: a frame whose image
mask MC falls below the risk file's ``image_mc_threshold`` is treated as silently faulty, and
none of its objects is safe; ``mc`` (the paper's rule) compares its mask and box MC with
thresholds.
With one modality there is no MC and no risk: the degraded-mode policy decides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from service.contract import Condition
from service.dataplane.postprocess import ObjectMC

DegradedPolicy = Literal["unsafe", "score"]
SafetyPolicy = Literal["risk", "mc"]

# Order of severity: the first reason of an object is its primary reason (metrics label).
REASON_ORDER: tuple[str, ...] = (
    "degraded_mode",
    "degraded_low_score",
    "image_mc_below_threshold",
    "risk_above_threshold",
    "mc_mask_below_threshold",
    "mc_box_below_threshold",
)


@dataclass(frozen=True)
class PickPolicy:
    """The thresholds one request is judged by."""

    mc_mask_threshold: float  # mask MC below this: unsafe
    mc_box_threshold: float  # box MC below this: unsafe
    # One modality (no MC): "unsafe" marks every object unsafe; "score" keeps objects whose
    # detection score reaches degraded_score_threshold.
    degraded_policy: DegradedPolicy
    degraded_score_threshold: float
    safety_policy: SafetyPolicy = "mc"
    risk_threshold: float | None = None  # risk at or above this: unsafe (the "risk" policy)
    image_mc_threshold: float | None = None  # the risk policy's frame guard (None: none)


def risk_reasons(
    risk: float, image_mc: float | None, threshold: float, image_mc_threshold: float | None
) -> list[str]:
    """The risk policy's reasons: the frame guard, then the object's own risk."""
    reasons = []
    if image_mc_threshold is not None and image_mc is not None and image_mc < image_mc_threshold:
        reasons.append("image_mc_below_threshold")
    if risk >= threshold:
        reasons.append("risk_above_threshold")
    return reasons


def decide_safety(
    condition: Condition,
    score: float,
    mc: ObjectMC | None,
    policy: PickPolicy,
    risk: float | None = None,
    image_mc: float | None = None,
) -> list[str]:
    """Reasons an object is not pick-safe (empty: safe). ``image_mc``: its frame's mask MC."""
    if condition is not Condition.FUSED or mc is None:
        if policy.degraded_policy == "score":
            return [] if score >= policy.degraded_score_threshold else ["degraded_low_score"]
        return ["degraded_mode"]
    if policy.safety_policy == "risk":
        if risk is None or policy.risk_threshold is None:
            raise ValueError("the risk policy needs a risk model")
        return risk_reasons(risk, image_mc, policy.risk_threshold, policy.image_mc_threshold)
    reasons = []
    if mc.mask < policy.mc_mask_threshold:
        reasons.append("mc_mask_below_threshold")
    if mc.box < policy.mc_box_threshold:
        reasons.append("mc_box_below_threshold")
    return reasons


def primary_reason(reasons: Sequence[str]) -> str:
    """The most severe of an unsafe object's reasons (``REASON_ORDER``)."""
    return min(reasons, key=REASON_ORDER.index)
