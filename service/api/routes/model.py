"""``GET /v1/model``: what is loaded and the thresholds in force."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import ModelDep, StateDep
from service.api.schemas import ModelResponse
from service.inference.provenance import card_summary

router = APIRouter(tags=["model"])


@router.get("/v1/model", response_model=ModelResponse)
async def model_info(state: StateDep, model: ModelDep) -> ModelResponse:
    """Name, version, variant, input size, I/O signature and default thresholds."""
    return ModelResponse.of(
        model.info, state.settings, state.ready, state.risk, card_summary(state.card)
    )
