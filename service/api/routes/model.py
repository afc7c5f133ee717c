"""``GET /v1/model``: what is loaded and the thresholds in force; ``POST /v1/model/reload``."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import ModelDep, StateDep
from service.api.reload import reload_model
from service.api.schemas import ErrorResponse, ModelResponse, ReloadResponse

router = APIRouter(tags=["model"])


@router.get("/v1/model", response_model=ModelResponse)
async def model_info(state: StateDep, served: ModelDep) -> ModelResponse:
    """Name, version, variant, sha256, input size, I/O signature and default thresholds."""
    return ModelResponse.of(served, state.settings, state.ready)


@router.post(
    "/v1/model/reload",
    response_model=ReloadResponse,
    responses={
        409: {
            "model": ErrorResponse,
            "description": "`model_reload_in_progress`: another reload is loading (Retry-After)",
        },
        422: {
            "model": ErrorResponse,
            "description": "`model_reload_failed`: the new model cannot serve (the message says "
            "why); the old one serves on",
        },
    },
)
async def reload(state: StateDep) -> ReloadResponse:
    """Re-read MMRNET_MODEL_PATH and the card and risk model beside it, load, check and warm
    the model beside the one serving, then switch to it; requests in flight finish on the old
    one. Also after a failed start: a good file makes the service ready."""
    old, new = await reload_model(state)
    return ReloadResponse.of(new, old)
