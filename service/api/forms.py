"""Reading the multipart ``/v1/segment`` form with hard limits, and validating its fields."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.formparsers import MultiPartException
from starlette.requests import Request

from service.api.errors import (
    BadInputError,
    PayloadTooLargeError,
    RequestTimeoutError,
    UnprocessableInputError,
    UnsupportedMediaError,
)
from service.contract import MODALITIES, Modality
from service.dataplane.result import SegmentParams
from service.settings import Settings

FILE_FIELDS: tuple[str, ...] = tuple(m.value for m in MODALITIES)  # "rgb", "depth"
VALUE_FIELDS = (
    "score_threshold",
    "mc_threshold",
    "mc_box_threshold",
    "depth_scale",
    "include_unimodal",
)
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off", ""}


@dataclass(frozen=True)
class SegmentForm:
    rgb: bytes | None
    depth: bytes | None
    params: SegmentParams


async def read_body(request: Request, limit: int, deadline: float) -> bytes:
    """The whole body, refusing more than ``limit`` bytes as soon as it is exceeded."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLargeError(
            f"upload of {declared} bytes exceeds the limit of {limit} bytes",
            code="upload_too_large",
        )
    body = bytearray()
    try:
        async with asyncio.timeout_at(deadline):
            async for chunk in request.stream():
                body += chunk
                if len(body) > limit:
                    raise PayloadTooLargeError(
                        f"upload exceeds the limit of {limit} bytes", code="upload_too_large"
                    )
    except TimeoutError:
        raise RequestTimeoutError("upload not received within the per-request time limit") from None
    return bytes(body)


def _float(name: str, raw: str, lo: float, hi: float, lo_open: bool = False) -> float:
    try:
        value = float(raw)
    except ValueError:
        raise UnprocessableInputError(
            f"{name}: {raw!r} is not a number", code="invalid_field"
        ) from None
    if not math.isfinite(value) or value > hi or value < lo or (lo_open and value == lo):
        bound = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
        raise UnprocessableInputError(f"{name}: {value} is outside {bound}", code="invalid_field")
    return value


async def parse_segment_form(
    request: Request, settings: Settings, model_threshold: float, deadline: float
) -> SegmentForm:
    """Validate the form: known fields only, each at most once, files as files."""
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise UnsupportedMediaError(
            f"expected multipart/form-data with parts rgb and/or depth, got {ctype or 'none'!r}",
            code="expected_multipart",
        )
    body = await read_body(request, settings.max_upload_bytes, deadline)

    async def receive() -> dict:
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, receive).form(
            max_files=len(FILE_FIELDS) + 1, max_fields=len(VALUE_FIELDS) + 1
        )
    except (StarletteHTTPException, MultiPartException) as exc:
        detail = getattr(exc, "detail", None) or getattr(exc, "message", str(exc))
        raise BadInputError(
            f"malformed multipart body: {detail}", code="malformed_multipart"
        ) from None
    try:
        items = form.multi_items()
        names = [k for k, _ in items]
        unknown = sorted(set(names) - set(FILE_FIELDS) - set(VALUE_FIELDS))
        if unknown:
            raise UnprocessableInputError(
                f"unknown form field(s) {unknown}; allowed: {[*FILE_FIELDS, *VALUE_FIELDS]}",
                code="unknown_field",
            )
        repeated = sorted({k for k in names if names.count(k) > 1})
        if repeated:
            raise UnprocessableInputError(
                f"form field(s) {repeated} given more than once", code="duplicate_field"
            )
        values = dict(items)
        files: dict[str, bytes | None] = {}
        for name in FILE_FIELDS:
            part = values.get(name)
            if part is None:
                files[name] = None
                continue
            if not isinstance(part, UploadFile):
                raise UnprocessableInputError(
                    f"{name} must be a file part (curl -F {name}=@file.png)", code="not_a_file"
                )
            data = await part.read()
            if not data:
                raise BadInputError(f"{name}: the uploaded file is empty", code=f"{name}_empty")
            files[name] = data
        if all(files[name] is None for name in FILE_FIELDS):
            raise UnprocessableInputError(
                "neither rgb nor depth was uploaded; send at least one", code="no_modality"
            )
        text = {}
        for name in VALUE_FIELDS:
            v = values.get(name)
            if isinstance(v, UploadFile):
                raise UnprocessableInputError(f"{name} must be a plain field", code="invalid_field")
            text[name] = v.strip() if v is not None else None
    finally:
        await form.close()

    mc_mask = (
        _float("mc_threshold", text["mc_threshold"], 0, 1)
        if text["mc_threshold"] is not None
        else settings.mc_mask_threshold
    )
    flag = (text["include_unimodal"] or "").lower()
    if flag not in _TRUE | _FALSE:
        raise UnprocessableInputError(
            f"include_unimodal: {flag!r} is not true/false", code="invalid_field"
        )
    params = SegmentParams(
        score_threshold=(
            _float("score_threshold", text["score_threshold"], 0, 1)
            if text["score_threshold"] is not None
            else settings.score_threshold
            if settings.score_threshold is not None
            else model_threshold
        ),
        mc_mask_threshold=mc_mask,
        mc_box_threshold=(
            _float("mc_box_threshold", text["mc_box_threshold"], 0, 1)
            if text["mc_box_threshold"] is not None
            else settings.mc_box_threshold
        ),
        depth_scale=(
            _float("depth_scale", text["depth_scale"], 0, 1e3, lo_open=True)
            if text["depth_scale"] is not None
            else None
        ),
        include_unimodal=flag in _TRUE,
    )
    return SegmentForm(files[Modality.RGB], files[Modality.DEPTH], params)
