"""The reliability dashboard: ``dashboard/index.html`` and ``dashboard/static/*``."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.api.deps import SettingsDep
from service.api.errors import NotFoundError

router = APIRouter(tags=["dashboard"])


@router.get("/dashboard", response_class=FileResponse, include_in_schema=False)
@router.get("/dashboard/", response_class=FileResponse, include_in_schema=False)
async def dashboard(settings: SettingsDep) -> FileResponse:
    index = settings.dashboard_dir / "index.html"
    if not index.is_file():
        raise NotFoundError(f"no dashboard installed at {index}", code="dashboard_not_found")
    return FileResponse(index, media_type="text/html")


@router.get("/dashboard/static/{path:path}", response_class=FileResponse, include_in_schema=False)
async def dashboard_static(settings: SettingsDep, path: str) -> FileResponse:
    root = (settings.dashboard_dir / "static").resolve()
    target = (root / path).resolve()
    # Resolved path must stay inside static/: no ../ escapes.
    if not target.is_relative_to(root) or not target.is_file():
        raise NotFoundError(f"no dashboard file {path!r}", code="not_found")
    return FileResponse(target)
