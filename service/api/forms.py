"""Reading the multipart ``/v1/segment`` form with hard limits, and validating its fields."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from contextlib import aclosing
from dataclasses import dataclass, replace

from python_multipart.multipart import parse_options_header
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from service.api.errors import (
    BadInputError,
    UnprocessableInputError,
    UnsupportedMediaError,
)
from service.api.uploads import BodyReader
from service.contract import MODALITIES, Modality
from service.dataplane.geometry import camera_to_robot_field, intrinsics_field
from service.dataplane.result import SegmentParams
from service.settings import Settings

FILE_FIELDS: tuple[str, ...] = tuple(m.value for m in MODALITIES)  # "rgb", "depth"
VALUE_FIELDS = (
    "score_threshold",
    "mc_mask_threshold",
    "mc_box_threshold",
    "depth_scale",
    "include_unimodal",
    "intrinsics",
    "camera_to_robot",
)
# Deprecated names still accepted for their field (docs/api.md): the mask-MC threshold was
# ``mc_threshold`` before it took the name of its setting and of ``thresholds.mc_mask``.
DEPRECATED_FIELDS = {"mc_threshold": "mc_mask_threshold"}
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off", ""}
VALUE_MAX_BYTES = 1024  # a number, a flag or a 4x4 matrix; anything longer is not our field


@dataclass(frozen=True)
class SegmentForm:
    rgb: bytes | None
    depth: bytes | None
    params: SegmentParams


class CloseDelimiter:
    """Watches a multipart body for its close delimiter (``--boundary--``). python-multipart
    drops an unfinished last part without a word, so a cut-off upload would otherwise read as
    a request that sent no file."""

    def __init__(self, content_type: str) -> None:
        boundary = parse_options_header(content_type)[1].get(b"boundary", b"")
        self.delimiter = b"--" + boundary + b"--"
        self.seen = False
        self._tail = b""  # the previous chunk's last bytes: the delimiter may straddle two

    async def watch(self, chunks: AsyncIterator[bytes]) -> AsyncIterator[bytes]:
        keep = len(self.delimiter) - 1
        async for chunk in chunks:
            if not self.seen:
                self.seen = self.delimiter in self._tail + chunk[:keep] or self.delimiter in chunk
                self._tail = (self._tail + chunk[-keep:])[-keep:]  # no copy of the chunk
            yield chunk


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
    request: Request, settings: Settings, model_threshold: float, body: BodyReader
) -> SegmentForm:
    """Read ``body`` into the form and validate it: known fields only, each at most once,
    files as files. The body streams into the parser (no copy of it is ever held whole)."""
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise UnsupportedMediaError(
            f"expected multipart/form-data with parts rgb and/or depth, got {ctype or 'none'!r}",
            code="expected_multipart",
        )
    body.check_declared()
    close = CloseDelimiter(ctype)
    try:
        async with aclosing(close.watch(body.chunks())) as chunks:
            parser = MultiPartParser(
                request.headers,
                chunks,
                max_files=len(FILE_FIELDS) + 1,
                max_fields=len(VALUE_FIELDS) + len(DEPRECATED_FIELDS) + 1,
                max_part_size=VALUE_MAX_BYTES,
            )
            form = await parser.parse()
    except MultiPartException as exc:
        raise BadInputError(
            f"malformed multipart body: {exc.message}", code="malformed_multipart"
        ) from None
    if not close.seen:
        await form.close()
        closing = close.delimiter.decode(errors="replace")
        raise BadInputError(
            f"malformed multipart body: it ends before the closing {closing!r} (cut off?)",
            code="malformed_multipart",
        )
    try:
        items = form.multi_items()
        names = [k for k, _ in items]
        unknown = sorted(set(names) - {*FILE_FIELDS, *VALUE_FIELDS, *DEPRECATED_FIELDS})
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
        for old, new in DEPRECATED_FIELDS.items():
            if old in values and new in values:
                raise UnprocessableInputError(
                    f"{old} is the deprecated name of {new}: send {new} alone",
                    code="duplicate_field",
                )
            if old in values:
                values[new] = values.pop(old)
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

    flag = (text["include_unimodal"] or "").lower()
    if flag not in _TRUE | _FALSE:
        raise UnprocessableInputError(
            f"include_unimodal: {flag!r} is not true/false", code="invalid_field"
        )
    defaults = SegmentParams.defaults(settings, model_threshold)

    def share(name: str, default: float) -> float:
        """A threshold in [0, 1] from the form, or ``default`` when not sent."""
        return default if text[name] is None else _float(name, text[name], 0, 1)

    depth_scale = text["depth_scale"]
    params = replace(
        defaults,
        score_threshold=share("score_threshold", defaults.score_threshold),
        mc_mask_threshold=share("mc_mask_threshold", defaults.mc_mask_threshold),
        mc_box_threshold=share("mc_box_threshold", defaults.mc_box_threshold),
        depth_scale=(
            None if depth_scale is None else _float("depth_scale", depth_scale, 0, 1e3, True)
        ),
        include_unimodal=flag in _TRUE,
        # Calibration (docs/api.md, "3D per object"); an empty field means "not sent".
        intrinsics=intrinsics_field(text["intrinsics"]) if text["intrinsics"] else None,
        camera_to_robot=(
            camera_to_robot_field(text["camera_to_robot"]) if text["camera_to_robot"] else None
        ),
    )
    return SegmentForm(files[Modality.RGB], files[Modality.DEPTH], params)
