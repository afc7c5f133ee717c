"""``POST /v1/segment`` (JSON) and ``POST /v1/segment/overlay`` (PNG)."""

from __future__ import annotations

from functools import partial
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
                            "description": "PNG or JPEG, 8-bit, 3 channels (RGB or RGBA; "
                            "greyscale: 422 rgb_wrong_channels)",
                        },
                        "depth": {
                            "type": "string",
                            "format": "binary",
                            "description": "16-bit PNG (mm), .npy float32 [H, W] (m) or float "
                            "TIFF (m); single channel",
                        },
                        "score_threshold": {"type": "number", "minimum": 0, "maximum": 1},
                        "mc_mask_threshold": {
                            "type": "number",
                            "minimum": 0,
                            "maximum": 1,
                            "description": "mask MC below this: not pick-safe",
                        },
                        "mc_threshold": {
                            "type": "number",
                            "minimum": 0,
                            "maximum": 1,
                            "deprecated": True,
                            "description": "the old name of mc_mask_threshold (not both)",
                        },
                        "mc_box_threshold": {"type": "number", "minimum": 0, "maximum": 1},
                        "depth_scale": {
                            "type": "number",
                            "exclusiveMinimum": 0,
                            "description": "metres per stored depth unit",
                        },
                        "include_unimodal": {"type": "boolean"},
                        "intrinsics": {
                            "type": "string",
                            "description": "camera intrinsics in uploaded-image pixels: JSON "
                            '{"fx", "fy", "cx", "cy"} (optionally "width", "height": the size '
                            "they were calibrated at) or 'fx,fy,cx,cy'; default "
                            "MMRNET_INTRINSICS; enables the 3D per object",
                        },
                        "camera_to_robot": {
                            "type": "string",
                            "description": "4x4 rigid camera-to-robot-base transform (metres), "
                            "JSON rows or 16 numbers row-major; default MMRNET_CAMERA_TO_ROBOT",
                        },
                    },
                }
            }
        },
    }
}
# Every status the two endpoints answer, with the codes behind it (docs/api.md has the table):
# the schema alone cannot say that an image must have 3 channels or 16 bits.
_WHY: dict[int, str] = {
    400: "Damaged input: `rgb_corrupt`, `depth_corrupt` (truncated, undecodable, a .npy whose "
    "header declares more data than was sent), `rgb_empty`, `depth_empty`, "
    "`malformed_multipart`.",
    401: "`unauthorized`: MMRNET_API_KEY is set and the request lacks it.",
    408: "`upload_timeout` (body not received within MMRNET_UPLOAD_TIMEOUT_S) or "
    "`upload_too_slow` (below MMRNET_UPLOAD_MIN_BYTES_PER_S after the grace period).",
    413: "`upload_too_large` (MMRNET_MAX_UPLOAD_BYTES), `too_many_pixels` (from the image "
    "header, MMRNET_MAX_PIXELS).",
    415: "`expected_multipart`, `rgb_unsupported_format` (not PNG/JPEG), "
    "`depth_unsupported_format` (not 16-bit PNG, .npy or TIFF).",
    422: "Well-formed but unusable: `rgb_wrong_channels` (greyscale, e.g. a 1x1 grey PNG), "
    "`rgb_wrong_bit_depth`, `depth_wrong_bit_depth` (not 16-bit / numeric), "
    "`depth_wrong_channels` (not [H, W] or [H, W, 1]), `depth_not_finite`, `depth_negative`, "
    "`size_mismatch`, `no_modality`, `no_usable_modality`, `unknown_field`, "
    "`duplicate_field`, `not_a_file`, `invalid_field`, `invalid_intrinsics`, "
    "`invalid_camera_to_robot` (the message says what is wrong with the field).",
    503: "Retry after `Retry-After` seconds: `queue_full`, `would_time_out` (the work ahead "
    "would not let it finish in MMRNET_REQUEST_TIMEOUT_S), `uploads_busy` "
    "(MMRNET_MAX_UPLOAD_BYTES_IN_FLIGHT), `out_of_memory`, `too_many_connections`, "
    "`model_not_ready`.",
    504: "`timeout`: the pipeline ran past MMRNET_REQUEST_TIMEOUT_S.",
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    c: {"model": ErrorResponse, "description": why} for c, why in _WHY.items()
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
    """The same inputs; a PNG back: objects filled by verdict (safe green, unsafe red,
    degraded amber), the pick order numbered at the pick points, reasons in a legend (longer
    side at most MMRNET_OVERLAY_MAX_SIDE). The per-pass debug view:
    GET /v1/requests/{id}/overlay.png?view=passes."""
    render = partial(render_result, max_side=state.settings.overlay_max_side)
    result, png, _elapsed = await handle_segment(request, state, request_id, "overlay", render)
    headers = {
        # The id in the request window (the client's X-Request-Id unless another request
        # already holds it), for GET /v1/requests/{id}.
        "X-MMRNet-Request-Id": result.request_id,
        "X-MMRNet-Model-Version": result.model.version,  # of the model that answered
        "X-MMRNet-Mode": result.mode.value,
        "X-MMRNet-Objects": str(len(result.objects)),
        "X-MMRNet-Unsafe": str(result.n_unsafe),
    }
    return Response(png, media_type="image/png", headers=headers)
