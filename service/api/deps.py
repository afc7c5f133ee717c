"""Dependencies of the routes, as ``Annotated`` aliases."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from service.api.errors import NotReadyError, UnauthorizedError
from service.api.state import AppState, ServedModel
from service.settings import Settings


def get_state(request: Request) -> AppState:
    return request.app.state.mmrnet


StateDep = Annotated[AppState, Depends(get_state)]


def get_settings(state: StateDep) -> Settings:
    return state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def require_model(state: StateDep) -> ServedModel:
    """The served model (loaded, checked, warmed), or 503 ``model_not_ready``: with
    ``Retry-After`` while a load runs (its expected remaining time), without it when the last
    load failed (nothing changes until a reload)."""
    served = state.served
    if served is not None and not state.stopping:
        return served
    clock = state.loading
    if clock is not None:
        retry = clock.retry_after_s()
        raise NotReadyError(
            f"model not ready: loading {state.settings.model_path}, about {retry} s left",
            headers={"Retry-After": str(retry)},
        )
    if state.stopping:
        raise NotReadyError("model not ready: shutting down")
    raise NotReadyError("model not ready: " + (state.load_error or "not loaded yet"))


ModelDep = Annotated[ServedModel, Depends(require_model)]


def require_api_key(request: Request, settings: SettingsDep) -> None:
    """401 unless the request carries the configured key (no key configured: open)."""
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    given = request.headers.get("x-api-key")
    if given is None:
        auth = request.headers.get("authorization", "")
        given = auth[7:] if auth[:7].lower() == "bearer " else None
    if given is None or not hmac.compare_digest(given.encode(), expected):
        raise UnauthorizedError(
            "missing or wrong API key: send X-API-Key or Authorization: Bearer",
            headers={"WWW-Authenticate": "Bearer"},
        )


def request_id(request: Request) -> str:
    return request.state.request_id


RequestIdDep = Annotated[str, Depends(request_id)]
