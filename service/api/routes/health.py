"""Liveness and readiness (never behind the API key: orchestrators probe them)."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import StateDep, require_model
from service.api.schemas import ErrorResponse

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """The process is alive and answering."""
    return {"status": "ok"}


@router.get(
    "/readyz",
    responses={
        503: {"model": ErrorResponse, "description": "`model_not_ready`: loading or warming"}
    },
)
async def readyz(state: StateDep) -> dict[str, str]:
    """Ready when the model is loaded and warmed; 503 ``model_not_ready`` otherwise."""
    model = require_model(state)
    return {"status": "ready", "model": model.info.name, "version": model.info.version}
