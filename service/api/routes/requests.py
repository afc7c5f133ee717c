"""The dashboard's window of recent requests (shapes in docs/api.md)."""

from __future__ import annotations

import asyncio
from functools import partial
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response

from service.api.deps import StateDep
from service.api.errors import NotFoundError, OverloadedError
from service.api.overlays import key_of
from service.api.schemas import ErrorResponse, RequestDetail, RequestList, RequestSummary
from service.dataplane import overlay
from service.dataplane.window import WindowEntry

router = APIRouter(tags=["requests"])


def _entry(state: StateDep, request_id: str) -> WindowEntry:
    entry = state.window.get(request_id)
    if entry is None:
        raise NotFoundError(
            f"request {request_id!r} is not in the window of the last {state.window.size} requests",
            code="request_not_found",
        )
    return entry


@router.get("/v1/requests", response_model=RequestList)
async def list_requests(
    state: StateDep, limit: Annotated[int | None, Query(ge=1)] = None
) -> RequestList:
    """Summaries of the most recent requests, newest first."""
    entries = state.window.latest(limit)
    return RequestList(
        window_size=state.window.size,
        count=len(entries),
        requests=[RequestSummary.from_entry(e) for e in entries],
    )


_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorResponse, "description": "`request_not_found`: not in the window"}
}


@router.get("/v1/requests/{request_id}", response_model=RequestDetail, responses=_NOT_FOUND)
async def get_request(state: StateDep, request_id: str) -> RequestDetail:
    """One request in full: objects with MC per modality and reasons, gate weights."""
    return RequestDetail.from_entry(_entry(state, request_id))


@router.get(
    "/v1/requests/{request_id}/overlay.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}},
        **_NOT_FOUND,
        503: {"model": ErrorResponse, "description": "`queue_full`, `would_time_out`"},
        504: {"model": ErrorResponse, "description": "`timeout`"},
    },
)
async def request_overlay(
    state: StateDep,
    request_id: str,
    view: Annotated[Literal["verdict", "passes"], Query()] = "verdict",
) -> Response:
    """The overlay PNG of a request in the window (rendered once, then cached): ``verdict``
    (objects by verdict, pick order, pick points) or ``passes`` (the debug view: the fused,
    RGB-only and depth-only masks)."""
    entry = _entry(state, request_id)
    settings = state.settings

    async def render() -> bytes:
        # Like a segment request: admitted by the limiter, run in its pool, under the time
        # limit (four parallel renders of 4096x3072 overlays once took 20-30 s and 800 MB).
        try:
            state.limiter.admit()
        except OverloadedError as exc:
            state.metrics.rejected.labels(exc.code).inc()
            raise
        deadline = asyncio.get_running_loop().time() + settings.request_timeout_s
        job = partial(overlay.render_result, entry.result, settings.overlay_max_side)
        if view != "verdict":
            job = partial(job, view=view)
        return await state.limiter.run(job, deadline, measure=False)

    key = key_of(entry)
    if view != "verdict":  # each view is cached on its own
        key = (f"{key[0]}?view={view}", key[1])
    png = await state.overlays.get_or_render(key, render)
    return Response(png, media_type="image/png")
