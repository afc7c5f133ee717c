"""``/openapi.json``, ``/docs`` and ``/redoc``, served as routes so that with ``MMRNET_API_KEY``
set they sit behind the key like every other endpoint (FastAPI's built-in ones are open).

Without a key they are open, as before. With one, ``curl -H "X-API-Key: ..." /openapi.json``
fetches the schema; the two HTML pages fetch it from the browser without the header, so they
are for use without a key or through a proxy that adds it.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse

router = APIRouter(include_in_schema=False)
OPENAPI_URL = "/openapi.json"


@router.get(OPENAPI_URL)
async def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(openapi_url=OPENAPI_URL, title=f"{request.app.title} - docs")


@router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    return get_redoc_html(openapi_url=OPENAPI_URL, title=f"{request.app.title} - ReDoc")
