"""The dashboard's window of recent requests (shapes in docs/api.md)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Query, Response

from service.api.deps import StateDep
from service.api.errors import NotFoundError
from service.api.schemas import RequestDetail, RequestList, RequestSummary
from service.dataplane.overlay import render_result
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


@router.get("/v1/requests/{request_id}", response_model=RequestDetail)
async def get_request(state: StateDep, request_id: str) -> RequestDetail:
    """One request in full: objects with MC per modality and reasons, gate weights."""
    return RequestDetail.from_entry(_entry(state, request_id))


@router.get(
    "/v1/requests/{request_id}/overlay.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
async def request_overlay(state: StateDep, request_id: str) -> Response:
    """The overlay PNG of a request in the window."""
    entry = _entry(state, request_id)
    # Off the event loop: decoding masks and drawing take a few ms.
    png = await asyncio.to_thread(render_result, entry.result)
    return Response(png, media_type="image/png")
