"""The INT8 quality gate: a quantized model ships only if it stays this close to its float
source on the test split (issue 15). Pure: the card renders it without onnxruntime or torch."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

GATE_SPLIT = "test"
GATE_MASK_AP = 1.0
GATE_IMAGE_MC = 0.01


@dataclass(frozen=True)
class GateResult:
    """The quantized model against its float source on one split."""

    split: str
    mask_ap_drop: dict[str, float]  # condition -> float AP - quantized AP
    image_mc_change: float | None  # quantized image mask MC - float (None: not measured)
    passed: bool
    reason: str


def quality_gate(
    float_eval: dict[str, Any], quantized_eval: dict[str, Any], split: str = GATE_SPLIT
) -> GateResult | None:
    """The gate on ``split`` (the test split's name; a cell's release gates on its held-out
    frames): every condition's mask AP within ``GATE_MASK_AP`` of the float model's and the
    image mask MC within ``GATE_IMAGE_MC``. None until both are measured.

    A condition or an image MC the quantized model has no figure for (it detected nothing)
    fails the gate.
    """
    try:
        f = float_eval["splits"][split]
        q = quantized_eval["splits"][split]
    except KeyError:
        return None
    failures: list[str] = []
    drops: dict[str, float] = {}
    for condition, float_ap in f["ap"].items():
        quantized_ap = q["ap"].get(condition, {}).get("mask_ap")
        if quantized_ap is None:
            failures.append(f"{condition} mask AP not measured")
            continue
        drops[condition] = round(float_ap["mask_ap"] - quantized_ap, 2)
        if drops[condition] > GATE_MASK_AP:
            failures.append(f"{condition} mask AP -{drops[condition]:.1f}")
    float_mc, quantized_mc = f["mc"].get("image_mask"), q["mc"].get("image_mask")
    mc_change: float | None
    if float_mc is None or quantized_mc is None:
        mc_change = None
        failures.append("image MC not measured (no detections)")
    else:
        mc_change = round(quantized_mc - float_mc, 4)
        if abs(mc_change) > GATE_IMAGE_MC:
            failures.append(f"image MC {mc_change:+.3f}")
    reason = (
        "; ".join(failures) + f" (limits: mask AP -{GATE_MASK_AP}, image MC ±{GATE_IMAGE_MC})"
        if failures
        else f"every condition within {GATE_MASK_AP} mask AP, image MC within {GATE_IMAGE_MC}"
    )
    return GateResult(split, drops, mc_change, not failures, reason)


def gate_record(card: dict[str, Any]) -> dict[str, Any] | None:
    """A quantized model card's gate, JSON-ready; None until its gate split is evaluated."""
    q = card["quantization"]
    gate = quality_gate(
        q["float_evaluation"], card.get("evaluation") or {}, q.get("gate_split", GATE_SPLIT)
    )
    return asdict(gate) if gate else None
