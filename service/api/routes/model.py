"""``GET /v1/model``: what is loaded and the thresholds in force."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import ModelDep, StateDep
from service.api.schemas import ModelResponse

router = APIRouter(tags=["model"])


@router.get("/v1/model", response_model=ModelResponse)
async def model_info(state: StateDep, model: ModelDep) -> dict:
    """Name, version, variant, input size, I/O signature and default thresholds."""
    s, info = state.settings, model.info
    return {
        "name": info.name,
        "version": info.version,
        "variant": info.variant,
        "path": info.path,
        "input_height": info.input_height,
        "input_width": info.input_width,
        "mask_size": info.mask_size,
        "inputs": info.inputs,
        "outputs": info.outputs,
        "thresholds": {
            "score": s.score_threshold if s.score_threshold is not None else info.score_threshold,
            "mc_mask": s.mc_mask_threshold,
            "mc_box": s.mc_box_threshold,
            "degraded_policy": s.degraded_policy,
            "depth_scale": None,
        },
        "ready": state.ready,
    }
