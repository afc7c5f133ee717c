"""What ships beside the ONNX model, checked against it: its model card and its risk model;
and the settings that restate the model's preprocessing.

Card and risk model name the model file they describe by sha256. A card or risk model of
another file would make the service report figures, or apply an operating point, that were
measured on a different model; a preprocessing setting that contradicts the model's metadata
would feed it inputs it was not trained on. Each refuses the model: at start-up the service
stays live and not ready; on a reload the model serving keeps serving (service/api/reload.py).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path
from typing import Any

from service.inference.session import ModelLoadError
from service.perception.preprocess import PreprocessParams
from service.perception.risk import RiskModel
from service.settings import Settings

log = logging.getLogger("mmrnet.inference")


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def model_sha256(path: Path) -> str:
    """``file_sha256`` of the model file to serve; ``ModelLoadError`` when it cannot be read."""
    try:
        return file_sha256(path)
    except OSError as exc:
        raise ModelLoadError(f"cannot read model file {path}: {exc}") from exc


def check_preprocessing_settings(settings: Settings, preprocessing: PreprocessParams) -> None:
    """Refuse explicitly set settings that contradict the model's ``preprocessing``.

    The service preprocesses with the model's parameters (its ONNX metadata). The settings
    that name one of them may restate it; unset, they take no part. ``ModelLoadError`` names
    each one that differs.
    """
    model_values = {
        "depth_min_m": preprocessing.depth_range.min_m,
        "depth_max_m": preprocessing.depth_range.max_m,
        "depth_max_invalid_fraction": preprocessing.depth_max_invalid_fraction,
    }
    clashes = [
        f"MMRNET_{name.upper()}={getattr(settings, name)} (the model's: {value})"
        for name, value in model_values.items()
        if name in settings.model_fields_set
        and not math.isclose(getattr(settings, name), value, rel_tol=1e-9)
    ]
    if clashes:
        raise ModelLoadError(
            f"settings contradict the preprocessing {settings.model_path} was trained with: "
            f"{', '.join(clashes)}; unset them (the service uses the model's values) or serve "
            "a model trained with them"
        )


def load_card(model_path: Path, model_sha256: str) -> dict[str, Any] | None:
    """The model card beside the model (``<stem>.json``), or None when there is none."""
    path = model_path.with_suffix(".json")
    if not path.is_file():
        log.warning("no model card %s: /v1/model will not report its evaluation", path)
        return None
    try:
        card = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"model card {path} is unreadable: {exc}") from exc
    if card.get("sha256") != model_sha256:
        raise ModelLoadError(
            f"model card {path} describes a file with sha256 {card.get('sha256')}, not "
            f"{model_path} ({model_sha256}): re-export the model or restore its card"
        )
    return card


def load_risk_model(settings: Settings, model_sha256: str) -> RiskModel | None:
    """The pick-risk model fitted with the served model, checked against it.

    The "risk" safety policy refuses to run without one, and a risk model fitted on another
    model file (by sha256) is refused: its operating point would mean nothing.
    """
    path = settings.resolved_risk_path
    if not path.is_file():
        if settings.safety_policy == "risk":
            raise ModelLoadError(
                f"MMRNET_SAFETY_POLICY=risk needs the model's risk model {path}: fit it with "
                "`mmrnet fit-risk`, point MMRNET_RISK_PATH at it, or set MMRNET_SAFETY_POLICY=mc"
            )
        return None
    try:
        risk = RiskModel.load(path)
    except (OSError, ValueError, KeyError) as exc:
        raise ModelLoadError(f"risk model {path} is unreadable: {exc}") from exc
    fitted_on = risk.meta.get("model_sha256")
    if fitted_on != model_sha256:
        raise ModelLoadError(
            f"risk model {path} was fitted on a model with sha256 {fitted_on}, not on "
            f"{settings.model_path} ({model_sha256}): refit it with `mmrnet fit-risk`"
        )
    log.info("pick risk from %s: unsafe at risk >= %.3f", path, risk.threshold)
    return risk


def card_summary(card: dict[str, Any] | None) -> dict[str, Any] | None:
    """What /v1/model reports of the card: version, training, mask AP, pick-risk figures and,
    for a quantized model, its float source and quality gate."""
    if card is None:
        return None
    evaluation = card.get("evaluation") or {}
    splits = evaluation.get("splits", {})
    risk = card.get("pick_risk") or {}
    return {
        "version": card.get("version"),
        "training_steps": card.get("training", {}).get("steps"),
        "mask_ap": {
            split: {c: round(v["mask_ap"], 1) for c, v in r.get("ap", {}).items()}
            for split, r in splits.items()
        },
        "pick_risk": {
            split: {
                "auroc": round(r["auroc"]["risk"], 3),
                "bad_flagged": round(r["at_operating_point"]["bad_flagged"], 3),
                "good_flagged": round(r["at_operating_point"]["good_flagged"], 3),
            }
            for split, r in risk.get("splits", {}).items()
        },
        "quantization": _quantization_summary(card.get("quantization")),
    }


def _quantization_summary(q: dict[str, Any] | None) -> dict[str, Any] | None:
    """An INT8 model's source and quality gate (None for a float model)."""
    if not q:
        return None
    gate = q.get("quality_gate") or {}
    return {
        "source_sha256": q["source"]["sha256"],
        "quality_gate_passed": gate.get("passed"),
        "quality_gate_reason": gate.get("reason"),
    }
