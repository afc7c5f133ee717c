"""``POST /v1/segment`` (JSON) and ``POST /v1/segment/overlay`` (PNG)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from service.api.deps import ModelDep, RequestIdDep, StateDep
from service.api.handler import handle_segment
from service.api.schemas import ErrorResponse, SegmentResponse, timings_ms
from service.dataplane.overlay import render_result

router = APIRouter(tags=["segment"])

# The form is parsed by hand (limits, unknown fields); this documents it in /docs.
_FORM: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "rgb": {
                            "type": "string",
                            "format": "binary",
                            "description": "PNG or JPEG, 8-bit, 3 channels",
                        },
                        "depth": {
                            "type": "string",
                            "format": "binary",
                            "description": "16-bit PNG (mm), .npy float32 (m) or float TIFF (m)",
                        },
                        "score_threshold": {"type": "number", "minimum": 0, "maximum": 1},
                        "mc_threshold": {
                            "type": "number",
                            "minimum": 0,
                            "maximum": 1,
                            "description": "mask MC below this: not pick-safe",
                        },
                        "mc_box_threshold": {"type": "number", "minimum": 0, "maximum": 1},
                        "depth_scale": {
                            "type": "number",
                            "exclusiveMinimum": 0,
                            "description": "metres per stored depth unit",
                        },
                        "include_unimodal": {"type": "boolean"},
                    },
                }
            }
        },
    }
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    c: {"model": ErrorResponse} for c in (400, 401, 413, 415, 422, 503, 504)
}


@router.post("/v1/segment", response_model=SegmentResponse, openapi_extra=_FORM, responses=_ERRORS)
async def segment(
    request: Request, state: StateDep, _: ModelDep, request_id: RequestIdDep
) -> SegmentResponse:
    """Segment the uploaded RGB and/or depth; every object with MC scores and pick safety."""
    # The body is built in the pool (timed as the "encode" stage); the total comes after.
    result, body, elapsed = await handle_segment(
        request, state, request_id, "segment", SegmentResponse.from_result
    )
    body.timings_ms = timings_ms(result.timings, elapsed)
    return body


@router.post(
    "/v1/segment/overlay",
    response_class=Response,
    openapi_extra=_FORM,
    responses={200: {"content": {"image/png": {}}}, **_ERRORS},
)
async def segment_overlay(
    request: Request, state: StateDep, _: ModelDep, request_id: RequestIdDep
) -> Response:
    """The same inputs; a PNG back: fused red, RGB-only yellow, depth-only green, unsafe marked."""
    result, png, _elapsed = await handle_segment(
        request, state, request_id, "overlay", render_result
    )
    headers = {
        "X-MMRNet-Mode": result.mode.value,
        "X-MMRNet-Objects": str(len(result.objects)),
        "X-MMRNet-Unsafe": str(result.n_unsafe),
    }
    return Response(png, media_type="image/png", headers=headers)
