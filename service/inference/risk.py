"""Loading the pick-risk model that was fitted with the served ONNX model."""

from __future__ import annotations

import hashlib
import logging

from service.inference.session import ModelLoadError
from service.perception.risk import RiskModel
from service.settings import Settings

log = logging.getLogger("mmrnet.inference")


def load_risk_model(settings: Settings) -> RiskModel | None:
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
    actual = hashlib.sha256(settings.model_path.read_bytes()).hexdigest()
    if fitted_on != actual:
        raise ModelLoadError(
            f"risk model {path} was fitted on a model with sha256 {fitted_on}, not on "
            f"{settings.model_path} ({actual}): refit it with `mmrnet fit-risk`"
        )
    log.info("pick risk from %s: unsafe at risk >= %.3f", path, risk.threshold)
    return risk
